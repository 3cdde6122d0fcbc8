# Prometheus for the compose `monitoring` profile (docker compose --profile monitoring up -d).
#
# lens-api: the API's /metrics needs an API key (`lens admin create-key --name prometheus`); compose writes
# PROMETHEUS_API_KEY from .env to /etc/prometheus/lens-api-key. Without it the target shows up=0 (401).
# lens-workers: every worker serves its own metrics on LENS_METRICS_PORT (9808); DNS finds each container of a
# service, so `--scale cpu-worker=3` gives three targets, and gpu-worker-1 (profile multi-gpu) none until it runs.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: lens-api
    metrics_path: /metrics
    authorization:
      type: Bearer
      credentials_file: /etc/prometheus/lens-api-key
    static_configs:
      - targets: ["api:8000"]

  - job_name: lens-workers
    metrics_path: /metrics
    dns_sd_configs:
      - names: ["gpu-worker-0", "gpu-worker-1", "cpu-worker", "trainer"]
        type: A
        port: 9808
        refresh_interval: 30s
