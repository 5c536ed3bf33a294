# Model packs, shared read-only by every replica. Fill it once (e.g. a Job that copies a pack
# folder in); the pods mount it at /models.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: lkalert-model-packs
  labels:
    app.kubernetes.io/name: lkalert
spec:
  accessModes:
    - ReadOnlyMany
  resources:
    requests:
      storage: 40Gi
