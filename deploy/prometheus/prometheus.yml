# Prometheus for one harvester box: scrapes every Pomona service instance and evaluates the alert rules.
#
# Install (Debian's `prometheus` package): copy this file, rules/ and targets/ to /etc/prometheus/
# (paths below are relative to this file), then `systemctl restart prometheus`. Check with
#   promtool check config /etc/prometheus/prometheus.yml
#
# Targets live in targets/*.yml (file-based discovery, re-read without a restart): scaling a stage
# means adding its new worker's /metrics port there (worker k of a stage: base port + 10 k).
global:
  # Dashboards and alerts use rate windows of 1-5 minutes; 5 s keeps fps and latency panels lively.
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 5s

rule_files:
  - rules/pomona.rules.yml

# Alertmanager, if you run one (Debian: prometheus-alertmanager):
# alerting:
#   alertmanagers:
#     - static_configs:
#         - targets: ["127.0.0.1:9093"]

scrape_configs:
  - job_name: pomona
    # The services label their metrics service= and instance= themselves (instance: the service
    # instance, e.g. recognition-box1-0); keep those rather than renaming them exported_*. Series
    # without their own instance label (up, the pose consumer's pipeline metrics) keep host:port.
    honor_labels: true
    file_sd_configs:
      - files:
          - targets/*.yml
        refresh_interval: 30s

  - job_name: prometheus
    static_configs:
      - targets: ["127.0.0.1:9090"]
