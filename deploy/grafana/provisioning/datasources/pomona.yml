# Grafana data source for the Pomona dashboard: the box's Prometheus (deploy/prometheus).
# Install: copy to /etc/grafana/provisioning/datasources/ and restart grafana-server.
# The dashboard finds it by uid (pomona-prometheus); change url if Prometheus runs elsewhere.
apiVersion: 1
datasources:
  - name: Pomona Prometheus
    uid: pomona-prometheus
    type: prometheus
    access: proxy
    url: http://127.0.0.1:9090
    isDefault: true
    editable: false
    jsonData:
      # Prometheus' scrape_interval: $__rate_interval is derived from it.
      timeInterval: 5s
