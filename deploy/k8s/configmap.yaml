# Settings of the lkalert pods: the same knobs and values as docker/lkalert.env (a test keeps
# them in step). API keys belong in a Secret (see deployment.yaml), not here.
apiVersion: v1
kind: ConfigMap
metadata:
  name: lkalert-config
  labels:
    app.kubernetes.io/name: lkalert
data:
  LKALERT_MODEL_PACK: /models/lkalert-qwen2.5-vl-3b
  LKALERT_BIND: 0.0.0.0:8080
  LKALERT_WORKERS: "1"
  LKALERT_THREADS_PER_WORKER: "4"
  LKALERT_MAX_BATCH_SIZE: "8"
  LKALERT_MAX_WAIT_MS: "5"
  LKALERT_QUEUE_CAPACITY: "64"
  LKALERT_QUEUE_HIGH_WATER: "48"
  LKALERT_DEFAULT_DEADLINE_MS: "2000"
  LKALERT_MAX_DEADLINE_MS: "30000"
  LKALERT_MAX_BODY_BYTES: "16777216"
  LKALERT_MAX_INFLIGHT_BODY_BYTES: "268435456"
  LKALERT_MAX_IMAGE_BYTES: "8388608"
  LKALERT_MAX_IMAGE_WIDTH: "4096"
  LKALERT_MAX_IMAGE_HEIGHT: "4096"
  LKALERT_MAX_IMAGE_PIXELS: "8847360"
  LKALERT_MAX_BATCH_ITEMS: "32"
  LKALERT_DEFAULT_MAX_NEW_TOKENS: "48"
  LKALERT_AUTH_EXEMPT_PROBES: "true"
  LKALERT_GRACE_PERIOD_S: "30"
  LKALERT_RETRY_AFTER_S: "1"
  LKALERT_LOG_JSON: "true"
