# Example Ray cluster for forgetful on your own machines (`ray up`), in the forgetful image.
#
#   ray up deploy/ray/cluster.yaml            # start (or update) the cluster
#   ray dashboard deploy/ray/cluster.yaml     # forward the dashboard/job API to 127.0.0.1:8265
#   ray job submit --address http://127.0.0.1:8265 --working-dir . -- forgetful run ...
#   ray down deploy/ray/cluster.yaml
#
# Replace the IPs and the SSH user. The head's dashboard binds to 127.0.0.1 only: reach it through
# `ray dashboard` (an SSH tunnel), never by opening port 8265 to a network. `ray up` ships your
# Ray auth token (RAY_AUTH_TOKEN, or ~/.ray/auth_token; `ray get-auth-token --generate` makes one)
# to every node; clients need the same token.
cluster_name: forgetful

auth_mode: token

provider:
  type: local
  head_ip: 10.0.0.10
  worker_ips: [10.0.0.11, 10.0.0.12]

auth:
  ssh_user: ubuntu

# Every node runs the same image, so the job's `forgetful` and its dependencies match everywhere.
# Build and push it first:  docker build -f deploy/Dockerfile -t REGISTRY/forgetful:0.1.0 .
docker:
  image: registry.example.com/forgetful:0.1.0
  container_name: forgetful_ray
  pull_before_run: true
  run_options:
    # Ray's object store lives in /dev/shm; docker's 64 MB default would make it spill to disk.
    - --shm-size=8g
    - --ulimit nofile=65536:65536

max_workers: 2
idle_timeout_minutes: 10

file_mounts: {}

# The store of record: an external Redis with AOF and maxmemory-policy noeviction (see
# deploy/redis/redis.conf). Put its URL, with the password, into the nodes' environment once,
# so no job command line has to carry it:
setup_commands:
  - test -f ~/.forgetful.env || { echo "create ~/.forgetful.env with FORGETFUL_REDIS_URL=..." >&2; exit 1; }

head_start_ray_commands:
  - ray stop
  - >-
    set -a && . ~/.forgetful.env && set +a &&
    ray start --head --port=6379 --dashboard-host=127.0.0.1 --dashboard-port=8265
    --metrics-export-port=8080 --autoscaling-config=~/ray_bootstrap_config.yaml
    --disable-usage-stats

worker_start_ray_commands:
  - ray stop
  - >-
    set -a && . ~/.forgetful.env && set +a &&
    ray start --address=$RAY_HEAD_IP:6379 --metrics-export-port=8080 --disable-usage-stats
