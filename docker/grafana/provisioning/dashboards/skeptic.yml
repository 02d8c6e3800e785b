# Grafana loads the dashboards in this folder (skeptic.json: python -m clients.dashboard --out)
apiVersion: 1
providers:
  - name: skeptic
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
