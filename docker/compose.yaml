# lkalert: three replicas behind HAProxy, with Prometheus and Grafana. From the repository root:
#   docker compose -f docker/compose.yaml up --build
# Balancer :8080 (POST /v1/predict with X-Vehicle-Id), HAProxy stats :8404, Prometheus :9090,
# Grafana :3000 (dashboard "lkalert", anonymous viewer).
#
# A vehicle's stream lives in one replica's memory, so HAProxy places each request by the hash
# of its X-Vehicle-Id header (haproxy/haproxy.cfg). More replicas: copy a lkalert-N service
# (its name, hostname and LKALERT_REPLICA_ID), and add it to haproxy/haproxy.cfg and
# prometheus/prometheus.yml.
name: lkalert

# One replica; each service below takes it and names itself.
x-lkalert: &lkalert
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: lkalert:0.1.0
  env_file:
    - lkalert.env
  volumes:
    # Model packs (read-only); point LKALERT_MODEL_PACK in lkalert.env at one of them.
    - ${LKALERT_MODELS_DIR:-./models}:/models:ro
  healthcheck:
    test: ["CMD", "lkalert", "healthcheck", "--url", "http://127.0.0.1:8080/healthz"]
    interval: 10s
    timeout: 3s
    # A 3B bf16 pack is ready in 10-54 s from a local disk (copied first, the default; under
    # a second served from its mapping); 180 s covers reading its 7.5 GB from a slow volume
    # (BENCHMARKS.md, "A real-size pack on the CPU").
    start_period: 180s
    retries: 3
  stop_signal: SIGTERM
  # Above LKALERT_GRACE_PERIOD_S (the whole shutdown) so the service, not the engine's
  # SIGKILL, ends the process.
  stop_grace_period: 40s
  restart: unless-stopped

services:
  lkalert-1:
    <<: *lkalert
    hostname: lkalert-1
    environment:
      LKALERT_REPLICA_ID: lkalert-1

  lkalert-2:
    <<: *lkalert
    hostname: lkalert-2
    environment:
      LKALERT_REPLICA_ID: lkalert-2

  lkalert-3:
    <<: *lkalert
    hostname: lkalert-3
    environment:
      LKALERT_REPLICA_ID: lkalert-3

  haproxy:
    image: haproxy:2.6
    volumes:
      - ./haproxy/haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    ports:
      - "8080:8080"
      - "8404:8404"
    depends_on:
      - lkalert-1
      - lkalert-2
      - lkalert-3
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v3.1.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/lkalert.rules.yml:/etc/prometheus/lkalert.rules.yml:ro
    ports:
      - "9090:9090"
    depends_on:
      - haproxy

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
