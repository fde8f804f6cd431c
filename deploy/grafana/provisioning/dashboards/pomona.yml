# Grafana dashboard provider: loads deploy/grafana/dashboards/*.json into the "Pomona" folder.
# Install: copy to /etc/grafana/provisioning/dashboards/, and the JSON files to
# /var/lib/grafana/dashboards/pomona/ (the path below); Grafana rescans it every 30 s.
apiVersion: 1
providers:
  - name: pomona
    folder: Pomona
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/pomona
