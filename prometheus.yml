# Prometheus configuration for the docker compose stack (docker-compose.yml mounts this file).
# It scrapes the estimator daemon's metrics endpoint (`dse-stream run --metrics HOST:PORT`).
# Outside compose, point the target at wherever the daemon listens, e.g. 127.0.0.1:9108.
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: dse-stream
    metrics_path: /metrics
    static_configs:
      - targets: ["estimator:9108"]
        labels:
          service: estimator
