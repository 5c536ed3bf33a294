# Scales on the queue each pod holds: lkalert_queue_depth, served to the HPA as a pods metric by
# the Prometheus adapter (rule in prometheus-adapter-rules.yaml). Queued work is what turns
# into missed 1–3 s alert deadlines, so it leads CPU as a signal.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: lkalert
  labels:
    app.kubernetes.io/name: lkalert
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: lkalert
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Pods
      pods:
        metric:
          name: lkalert_queue_depth
        target:
          type: AverageValue
          # One batch (LKALERT_MAX_BATCH_SIZE) waiting per pod on average.
          averageValue: "8"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # Model packs take a while to load: do not shed replicas on a short lull.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
