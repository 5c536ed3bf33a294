# lkalert with Prometheus and Grafana. From the repository root:
#   docker compose -f docker/compose.yaml up --build
# Service :8080, Prometheus :9090, Grafana :3000 (dashboard "lkalert", anonymous viewer).
name: lkalert

services:
  lkalert:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: lkalert:0.1.0
    env_file:
      - lkalert.env
    ports:
      - "8080:8080"
    volumes:
      # Model packs (read-only); point LKALERT_MODEL_PACK in lkalert.env at one of them.
      - ${LKALERT_MODELS_DIR:-./models}:/models:ro
    healthcheck:
      test: ["CMD", "lkalert", "healthcheck", "--url", "http://127.0.0.1:8080/healthz"]
      interval: 10s
      timeout: 3s
      start_period: 120s
      retries: 3
    stop_signal: SIGTERM
    # Above LKALERT_GRACE_PERIOD_S (the whole shutdown) so the service, not the engine's
    # SIGKILL, ends the process.
    stop_grace_period: 40s
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v3.1.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "9090:9090"
    depends_on:
      lkalert:
        condition: service_healthy

  grafana:
    image: grafana/grafana:11.4.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/lkalert.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
