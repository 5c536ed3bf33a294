# Prometheus of docker/compose.yaml: scrapes the lkalert service every 5 s (the dashboard's
# rate windows are 1 m, so each holds a dozen samples).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: lkalert
    scrape_interval: 5s
    metrics_path: /metrics
    static_configs:
      - targets: ["lkalert:8080"]
