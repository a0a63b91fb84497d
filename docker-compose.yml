# forgetful on one machine: Redis (store of record), a Ray head and workers, Prometheus, Grafana,
# and a one-shot `demo` that submits a run to the Ray head. See docs/deploy.md.
#
#   cp .env.example .env        # then fill in the three secrets (openssl rand -hex 32)
#   docker compose up --build   # add `--scale ray-worker=4` for more workers
#
# Security: no secret is in this file (each comes from the environment / .env and compose refuses
# to start without it); Redis publishes no port; only the Ray dashboard/job API, Prometheus and
# Grafana are published, and only on 127.0.0.1.

name: forgetful

x-forgetful-image: &forgetful-image
  # Every Ray container runs the same image, so the job's entrypoint finds the same Python,
  # the same `forgetful` and the same dependencies on every node.
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      # Any Python 3.11 image (deploy/offline/python.Dockerfile makes one from plain Debian).
      FORGETFUL_BASE_IMAGE: ${FORGETFUL_BASE_IMAGE:-python:3.11-slim}
      # 1: install only from the wheels in deploy/wheels/ (no index; see its README.md).
      OFFLINE: ${FORGETFUL_OFFLINE:-0}
  image: ${FORGETFUL_IMAGE:-forgetful:local}

x-ray-env: &ray-env
  # Ray 2.61 requires a shared token for its RPC, dashboard and job API.
  RAY_AUTH_MODE: token
  RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN in .env (see .env.example)}
  # Ray's metrics ports are reachable only on the compose network; let Prometheus scrape them
  # without the token (the job API and RPC stay protected).
  RAY_AUTH_SKIP_METRICS: "1"
  RAY_USAGE_STATS_ENABLED: "0"
  # The run's store. Set on the nodes, not in the job's command line, so the password does not
  # show up in `ray job list` or the dashboard's job table.
  FORGETFUL_REDIS_URL: redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD in .env (see .env.example)}@redis:6379/0

services:
  redis:
    image: ${REDIS_IMAGE:-redis:7.2}
    user: redis
    # The password goes to redis-server on stdin (`-` = read more config from stdin), so it is in
    # no file and no process argument list. `exec` with a here-document (not a pipe) makes
    # redis-server PID 1, so `docker compose stop` reaches it and it shuts down cleanly (AOF flushed).
    command:
      - sh
      - -c
      - |
        exec redis-server /usr/local/etc/redis/redis.conf --appendfsync "${REDIS_APPENDFSYNC:-everysec}" --maxmemory "${REDIS_MAXMEMORY:-2gb}" - <<EOF
        requirepass "$$REDIS_PASSWORD"
        EOF
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env (see .env.example)}
      REDISCLI_AUTH: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env (see .env.example)}
    volumes:
      - ./deploy/redis/redis.conf:/usr/local/etc/redis/redis.conf:ro
      - redis-data:/data
    # No `ports:` on purpose: only containers on this network reach Redis.
    healthcheck:
      test: ["CMD-SHELL", "redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 5s
    restart: unless-stopped

  ray-head:
    <<: *forgetful-image
    command:
      - ray
      - start
      - --head
      - --port=6379
      - --dashboard-host=0.0.0.0
      - --dashboard-port=8265
      - --metrics-export-port=8080
      - --num-cpus=${RAY_HEAD_CPUS:-2}
      - --disable-usage-stats
      - --block
    environment:
      <<: *ray-env
      # The run's driver executes on the head (`ray job submit` puts it there); it serves its
      # metrics on --metrics-port on every interface of this container for Prometheus.
      FORGETFUL_METRICS_ADDR: 0.0.0.0
      RAY_PROMETHEUS_HOST: http://prometheus:9090
      RAY_PROMETHEUS_NAME: Prometheus
      RAY_GRAFANA_HOST: http://grafana:3000
      RAY_GRAFANA_IFRAME_HOST: http://127.0.0.1:3000
    ports:
      - "127.0.0.1:8265:8265"   # Ray dashboard and job API, this machine only
    shm_size: "4gb"             # Ray's object store lives in /dev/shm (docker's default is 64 MB)
    volumes:
      - ray-tmp:/tmp/ray        # holds prom_metrics_service_discovery.json for Prometheus
      - results:/results
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "/app/deploy/ray/healthcheck.py", "http://127.0.0.1:8265/api/version"]
      interval: 5s              # how soon `up --wait` and the services that wait see it healthy
      timeout: 8s
      retries: 24
      start_period: 60s
    restart: unless-stopped

  ray-worker:
    <<: *forgetful-image
    command:
      - ray
      - start
      - --address=ray-head:6379
      - --metrics-export-port=8080
      # Without a limit every container would claim all of the host's CPUs.
      - --num-cpus=${RAY_WORKER_CPUS:-2}
      - --disable-usage-stats
      - --block
    environment:
      <<: *ray-env
    shm_size: "4gb"
    volumes:
      - results:/results
    deploy:
      replicas: 2               # or: docker compose up --scale ray-worker=N
    depends_on:
      ray-head:
        condition: service_healthy
    healthcheck:
      # The node's metrics agent answers once the node has joined the cluster.
      test: ["CMD", "python", "/app/deploy/ray/healthcheck.py", "http://127.0.0.1:8080/metrics"]
      interval: 5s              # how soon `up --wait` and the services that wait see it healthy
      timeout: 8s
      retries: 24
      start_period: 60s
    restart: unless-stopped

  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus:v2.55.1}
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      - --web.listen-address=0.0.0.0:9090
    ports:
      - "127.0.0.1:9090:9090"
    volumes:
      - ./deploy/prometheus:/etc/prometheus:ro
      - ray-tmp:/tmp/ray:ro
      - prometheus-data:/prometheus
    healthcheck:
      test: ["CMD", "wget", "-q", "--spider", "http://127.0.0.1:9090/-/ready"]
      interval: 10s
      timeout: 5s
      retries: 10
      start_period: 10s
    restart: unless-stopped

  grafana:
    # In the `grafana` profile, which .env.example turns on (COMPOSE_PROFILES=grafana): leave it
    # out of COMPOSE_PROFILES (or run without .env's value) for a stack without Grafana.
    profiles: [grafana]
    image: ${GRAFANA_IMAGE:-grafana/grafana-oss:11.4.0}
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD in .env (see .env.example)}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_AUTH_ANONYMOUS_ENABLED: "false"
      GF_ANALYTICS_REPORTING_ENABLED: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/forgetful/forgetful-rounds.json
    ports:
      - "127.0.0.1:3000:3000"
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards/forgetful:ro
      - ray-tmp:/tmp/ray:ro     # Ray's own generated dashboards (provider "ray")
      - grafana-data:/var/lib/grafana
    depends_on:
      prometheus:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "--spider", "http://127.0.0.1:3000/api/health"]
      interval: 10s
      timeout: 5s
      retries: 10
      start_period: 20s
    restart: unless-stopped

  demo:
    <<: *forgetful-image
    # One shot: submit the demo run to the head, follow its logs, exit with the job's outcome
    # (`ray job submit` exits non-zero when the job FAILED). The Redis URL comes from the
    # nodes' FORGETFUL_REDIS_URL; the metrics from the head's port 9400 (scraped by Prometheus).
    command:
      - ray
      - job
      - submit
      - --address=http://ray-head:8265
      - --working-dir=/app
      - --
      - forgetful
      - run
      - --env=pendulum
      - --features=g
      - --estimator=mlp-narrow
      - --deletion=random
      - --alpha=0.8
      - --rounds=6
      - --samples-per-round=20000
      - --seed=0
      - --metrics-port=9400
      - --out=/results/demo
    environment:
      RAY_AUTH_MODE: token
      RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN in .env (see .env.example)}
      RAY_USAGE_STATS_ENABLED: "0"
    depends_on:
      ray-head:
        condition: service_healthy
      ray-worker:
        condition: service_healthy
      redis:
        condition: service_healthy
      prometheus:
        condition: service_healthy
    restart: "no"

volumes:
  redis-data:
  ray-tmp:
  results:
  prometheus-data:
  grafana-data:
