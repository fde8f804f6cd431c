# Grafana data source inside compose.yaml (Prometheus is reached by its compose service name).
apiVersion: 1
datasources:
  - name: Pomona Prometheus
    uid: pomona-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s
