# Grafana's data source: the stack's Prometheus, under the uid clients/dashboard.py names
apiVersion: 1
datasources:
  - name: Prometheus
    uid: skeptic-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
