# Grafana datasource for docker-compose.yml: the Prometheus service that scrapes every API replica.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: vts-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
