# Every Pomona service instance on this box: one group per service, labelled service=<name> (the alert
# rules and dashboard group `up` by it). Ports: deploy/pipeline.toml (metrics_port), worker k
# of a stage at base + 10 k; the systemd units use the same ports.
#
# Scaling a stage: after `systemctl enable --now pomona-recognition@1`, add "127.0.0.1:9112" to the
# recognition group; Prometheus picks the change up within refresh_interval (30 s), no restart.
# A second box: add its targets (its services then need common.metrics.host = "0.0.0.0").
- targets: ["127.0.0.1:9101"]
  labels:
    service: camera_ingest
- targets: ["127.0.0.1:9102"]
  labels:
    service: recognition
- targets: ["127.0.0.1:9103"]
  labels:
    service: cloud_processing
- targets: ["127.0.0.1:9104"]
  labels:
    service: grasp_estimation
- targets: ["127.0.0.1:9105"]
  labels:
    service: pose_consumer
- targets: ["127.0.0.1:9106"]
  labels:
    service: arm_controller
