# The Pomona pipeline as containers, with Prometheus and Grafana.
#
#   cd deploy/container
#   docker compose up -d --build                      # router, six services, monitor, Prometheus, Grafana
#   docker compose up -d --scale recognition=2        # a second recognition worker
#   open http://127.0.0.1:3000  (Grafana, admin/admin the first time) -> Pomona -> Pomona pipeline
#
# Every port is published on this host's 127.0.0.1 only. With TLS and access control, and the router
# reachable from other boxes: add compose.hardened.yaml (see there).
#
# Each container is one service instance; its instance name defaults to <service>-<container>-<pid>,
# unique per replica, and the workers of a scaled stage share the frames through the dispatcher.
# Prometheus finds every replica through Docker's DNS (prometheus.yml here).
name: pomona

x-pomona: &pomona
  image: pomona:latest
  build:
    context: ../..
    dockerfile: deploy/container/Dockerfile
  init: true
  restart: on-failure
  stop_grace_period: 5s
  depends_on:
    - router

services:
  router:
    <<: *pomona
    depends_on: []
    command: ["services.cli", "router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      # This host's loopback only: a plain router takes anyone's arm commands, and Docker's published
      # ports bypass the host firewall. For other boxes, use the hardened router (compose.hardened.yaml).
      - "127.0.0.1:7447:7447"

  camera_ingest:
    <<: *pomona
    # A RealSense camera: set source = "realsense" in the config and pass the USB bus, e.g.
    # devices: ["/dev/bus/usb:/dev/bus/usb"]
    command:
      - services.camera_ingest
      - --config=/etc/pomona/camera_ingest.toml
      - --set=common.bus.connect=["tcp/router:7447"]
      - --set=common.metrics.host="0.0.0.0"
      - --set=common.metrics.port=9101

  recognition:
    <<: *pomona
    command:
      - services.recognition
      - --config=/etc/pomona/recognition.toml
      - --set=common.bus.connect=["tcp/router:7447"]
      - --set=common.metrics.host="0.0.0.0"
      - --set=common.metrics.port=9102

  cloud_processing:
    <<: *pomona
    command:
      - services.cloud_processing
      - --config=/etc/pomona/cloud_processing.toml
      - --set=common.bus.connect=["tcp/router:7447"]
      - --set=common.metrics.host="0.0.0.0"
      - --set=common.metrics.port=9103

  grasp_estimation:
    <<: *pomona
    command:
      - services.grasp_estimation
      - --config=/etc/pomona/grasp_estimation.toml
      - --set=common.bus.connect=["tcp/router:7447"]
      - --set=common.metrics.host="0.0.0.0"
      - --set=common.metrics.port=9104

  pose_consumer:
    <<: *pomona
    command:
      - services.pose_consumer
      - --config=/etc/pomona/pose_consumer.toml
      - --set=common.bus.connect=["tcp/router:7447"]
      - --set=common.metrics.host="0.0.0.0"
      - --set=common.metrics.port=9105

  arm_controller:
    <<: *pomona
    command:
      - services.arm_controller
      - --config=/etc/pomona/arm_controller.toml
      - --set=common.bus.connect=["tcp/router:7447"]
      - --set=common.metrics.host="0.0.0.0"
      - --set=common.metrics.port=9106
      # The safety state survives the container (a named volume): killed mid-pick or disarmed, a new
      # container starts disarmed until `pomona arm rearm` (docs/arm-safety.md).
      - --set=state_dir="/var/lib/pomona/arm_controller"
    volumes:
      - arm-state:/var/lib/pomona/arm_controller

  monitor:
    <<: *pomona
    # The live web page (pomona monitor): listens on the bus only. Published on this host's loopback
    # only, like Grafana: from elsewhere, an SSH tunnel (docs/deploy.md).
    command:
      - services.cli
      - monitor
      - --connect=tcp/router:7447
      - --host=0.0.0.0
      - --port=8080
    ports:
      - "127.0.0.1:8080:8080"

  prometheus:
    image: prom/prometheus:v2.53.0
    restart: unless-stopped
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.retention.time=15d"]
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ../prometheus/rules:/etc/prometheus/rules:ro
    ports:
      - "127.0.0.1:9090:9090"

  grafana:
    image: grafana/grafana:11.1.0
    restart: unless-stopped
    depends_on:
      - prometheus
    volumes:
      - ./grafana-datasource.yml:/etc/grafana/provisioning/datasources/pomona.yml:ro
      - ../grafana/provisioning/dashboards:/etc/grafana/provisioning/dashboards:ro
      - ../grafana/dashboards:/var/lib/grafana/dashboards/pomona:ro
    ports:
      - "127.0.0.1:3000:3000"

volumes:
  arm-state:  # the arm controller's safety state (state_dir)
