# Grafana dashboard provider for docker-compose.yml: the JSON dashboards under deploy/grafana/dashboards.
apiVersion: 1
providers:
  - name: vts-forecast
    folder: VTS
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /etc/grafana/dashboards
