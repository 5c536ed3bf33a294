apiVersion: apps/v1
kind: Deployment
metadata:
  name: lkalert
  labels:
    app.kubernetes.io/name: lkalert
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: lkalert
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lkalert
      annotations:
        # For a Prometheus that discovers pods by annotation (the adapter reads that Prometheus).
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Above the 5 s preStop pause plus LKALERT_GRACE_PERIOD_S (the whole shutdown), so the
      # service finishes or answers accepted work before the kubelet's SIGKILL.
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: lkalert
          image: lkalert:0.1.0
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
          envFrom:
            - configMapRef:
                name: lkalert-config
          env:
            # Optional bearer keys: create the Secret to turn authentication on.
            - name: LKALERT_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: lkalert-api-keys
                  key: keys
                  optional: true
          resources:
            # One worker with 4 compute threads and a Qwen2.5-VL-3B pack in bf16 on the CPU
            # (match LKALERT_THREADS_PER_WORKER to the CPU request). Measured on that pack
            # (BENCHMARKS.md, "A real-size pack on the CPU"): 7.6 GB resident once its weights
            # are in memory and when idle, 8.0-8.3 GB at the peak of batches of one (the page
            # cache's pages count while the weights are copied; served from the mapping, they
            # are the page cache's, charged to the pod that read them), 8.6 GB at a batch of four and
            # 9.7 GB at a batch of eight (the default max_batch_size, measured with the weights
            # in the mapping), within the limit with 1 GB to spare. This holds
            # for a pack whose manifest says `dtype = "bf16"`; one without `dtype` computes in
            # f32 and needs twice the weights' memory (about 16Gi).
            # On a CPU such a pack takes a minute or more per sample (60-160 s on 2 cores),
            # beyond every deadline LKALERT_MAX_DEADLINE_MS allows: requests are answered by
            # the CAN rule at once (`degraded`), and the model answers only on a GPU.
            requests:
              cpu: "4"
              memory: 8Gi
            limits:
              cpu: "4"
              memory: 10Gi
          volumeMounts:
            - name: model-packs
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
          # Loading a real pack can take a while: liveness only starts once this has passed.
          # The 3B pack in bf16 (LKALERT_WEIGHTS_IN_MEMORY=auto, the default) was ready in
          # 0.26-0.52 s on 2 vCPUs with the pack in the page cache on 2 MiB pages (served from
          # the checkpoint's mapping), 5.6-6.7 s where it was read again from a local disk, 10-97 s
          # where it is copied into memory instead (before-ready, or where reading again does not
          # pay); reading its 7.5 GB from a network volume at 50 MB/s takes 150 s, so the probe
          # allows 180 s.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 36
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          # Not ready while draining, while a worker is down, or at the queue high-water mark:
          # the Service then sends new vehicles to the other replicas.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 1
            successThreshold: 1
          lifecycle:
            # Give the endpoints controller time to take the pod out of the Service before
            # the SIGTERM drain starts.
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
      volumes:
        - name: model-packs
          persistentVolumeClaim:
            claimName: lkalert-model-packs
            readOnly: true
        - name: tmp
          emptyDir: {}
