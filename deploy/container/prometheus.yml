# Prometheus inside compose.yaml: the same rules as deploy/prometheus, targets found through Docker's DNS
# (a compose service name resolves to every replica, so `--scale recognition=2` adds a target).
global:
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 5s

rule_files:
  - rules/pomona.rules.yml

scrape_configs:
  - job_name: pomona
    honor_labels: true
    dns_sd_configs:
      - { names: [camera_ingest], type: A, port: 9101, refresh_interval: 10s }
      - { names: [recognition], type: A, port: 9102, refresh_interval: 10s }
      - { names: [cloud_processing], type: A, port: 9103, refresh_interval: 10s }
      - { names: [grasp_estimation], type: A, port: 9104, refresh_interval: 10s }
      - { names: [pose_consumer], type: A, port: 9105, refresh_interval: 10s }
      - { names: [arm_controller], type: A, port: 9106, refresh_interval: 10s }
    relabel_configs:
      # The compose service name is the Pomona service name: label `up` with it, as targets/*.yml do.
      - source_labels: [__meta_dns_name]
        target_label: service
