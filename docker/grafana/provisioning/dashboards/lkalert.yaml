apiVersion: 1
providers:
  - name: lkalert
    folder: lkalert
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
