# Prometheus for forgetful (mounted at /etc/prometheus by docker-compose.yml; relative paths below
# resolve against this file's folder, so `promtool check config` works from the repository too).
global:
  scrape_interval: 5s        # rounds last seconds to minutes; 5 s keeps every round visible
  scrape_timeout: 4s
  evaluation_interval: 15s
  external_labels:
    deployment: forgetful

rule_files:
  - rules/*.yml

scrape_configs:
  # The run's own endpoint (`forgetful run --metrics-port 9400`). `ray job submit` places the
  # driver, and so the endpoint, on the Ray head.
  - job_name: forgetful
    static_configs:
      - targets: ["ray-head:9400"]
    # More runs (a sweep, a run on another host): drop file_sd JSON files into targets/;
    # Prometheus re-reads them without a restart.
    file_sd_configs:
      - files: ["targets/*.json"]
        refresh_interval: 30s

  # Ray's own metrics (ray_*): the head writes every node's metrics-export address into this
  # service-discovery file under its temp dir (/tmp/ray), shared with this container read-only.
  - job_name: ray
    file_sd_configs:
      - files: ["/tmp/ray/prom_metrics_service_discovery.json"]
        refresh_interval: 15s

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
