# The rule the Prometheus adapter (kubernetes-sigs/prometheus-adapter) needs for hpa.yaml: merge
# it into the adapter's config (its Helm chart: `rules.custom`). It assumes the Prometheus
# scraping the pods attaches `namespace` and `pod` labels (the usual pod relabelling).
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus-adapter-lkalert
  labels:
    app.kubernetes.io/name: lkalert
data:
  config.yaml: |
    rules:
      - seriesQuery: 'lkalert_queue_depth{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: "namespace"}
            pod: {resource: "pod"}
        name:
          matches: "^lkalert_queue_depth$"
          as: "lkalert_queue_depth"
        metricsQuery: 'sum(avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)'
