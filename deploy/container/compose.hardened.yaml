# The compose pipeline on the hardened router: TLS with one certificate per service, and the access
# control of deploy/zenoh/hardened (only pose_consumer may command the arm, only the operator may
# re-arm it). Only with this file does compose publish the router beyond this host.
#
#   deploy/zenoh/hardened/make-certs.sh ./pki router harvester-box 192.168.10.1   # "router": its compose name
#   sudo chown -R 10001:10001 ./pki && chmod 600 ./pki/*.key    # the image's pomona user reads the keys
#   cd deploy/container
#   POMONA_TLS_DIR=$PWD/../../pki docker compose -f compose.yaml -f compose.hardened.yaml up -d
#
# Keep ca.key off the box. The shipped client configs connect to tls/localhost:7447; in compose the
# router is the `router` container, so the one-shot `zenoh-configs` service writes copies of them
# that connect to tls/router:7447 (a shared volume), and each service uses its own. This file runs one
# camera/arm pair, cam0: its pose consumer and arm controller use pose_consumer.cam0.json5 and
# arm_controller.cam0.json5 (certificates pose_consumer.cam0, arm_controller.cam0; docs/arm-safety.md).
# Needs Compose 2.24.4 or later (`!override`).
name: pomona

x-tls: &tls "${POMONA_TLS_DIR:?set POMONA_TLS_DIR to the folder make-certs.sh wrote}:/etc/pomona/tls:ro"

x-hardened: &hardened
  depends_on:
    router:
      condition: service_started
    zenoh-configs:
      condition: service_completed_successfully
  volumes:
    - *tls
    - zenoh-configs:/etc/pomona/zenoh/compose:ro

services:
  zenoh-configs:
    image: pomona:latest
    build:
      context: ../..
      dockerfile: deploy/container/Dockerfile
    user: "0"  # writes the fresh volume
    restart: "no"
    entrypoint: ["sh", "-c"]
    command:
      - >-
        for f in /etc/pomona/zenoh/hardened/*.json5; do
        sed 's#tls/localhost:7447#tls/router:7447#' "$$f" > "/out/$${f##*/}" || exit 1; done
    volumes:
      - zenoh-configs:/out

  router:
    command: ["services.cli", "router", "--config", "/etc/pomona/zenoh/hardened/router.json5"]
    ports: !override
      # Mutual TLS and access control: other boxes' routers (router-remote.json5) connect here.
      - "7447:7447"
    volumes:
      - *tls

  camera_ingest:
    <<: *hardened
    command:
      - services.camera_ingest
      - --config=/etc/pomona/camera_ingest.toml
      - --set=common.bus.config_file="/etc/pomona/zenoh/compose/camera_ingest.json5"
      - --set=common.metrics.host="0.0.0.0"
      - --set=common.metrics.port=9101

  recognition:
    <<: *hardened
    command:
      - services.recognition
      - --config=/etc/pomona/recognition.toml
      - --set=common.bus.config_file="/etc/pomona/zenoh/compose/recognition.json5"
      - --set=common.metrics.host="0.0.0.0"
      - --set=common.metrics.port=9102

  cloud_processing:
    <<: *hardened
    command:
      - services.cloud_processing
      - --config=/etc/pomona/cloud_processing.toml
      - --set=common.bus.config_file="/etc/pomona/zenoh/compose/cloud_processing.json5"
      - --set=common.metrics.host="0.0.0.0"
      - --set=common.metrics.port=9103

  grasp_estimation:
    <<: *hardened
    command:
      - services.grasp_estimation
      - --config=/etc/pomona/grasp_estimation.toml
      - --set=common.bus.config_file="/etc/pomona/zenoh/compose/grasp_estimation.json5"
      - --set=common.metrics.host="0.0.0.0"
      - --set=common.metrics.port=9104

  pose_consumer:
    <<: *hardened
    command:
      - services.pose_consumer
      - --config=/etc/pomona/pose_consumer.toml
      - --set=common.bus.config_file="/etc/pomona/zenoh/compose/pose_consumer.cam0.json5"
      - --set=common.metrics.host="0.0.0.0"
      - --set=common.metrics.port=9105

  arm_controller:
    <<: *hardened
    command:
      - services.arm_controller
      - --config=/etc/pomona/arm_controller.toml
      - --set=common.bus.config_file="/etc/pomona/zenoh/compose/arm_controller.cam0.json5"
      - --set=common.metrics.host="0.0.0.0"
      - --set=common.metrics.port=9106
      - --set=state_dir="/var/lib/pomona/arm_controller"  # the base file's arm-state volume

  monitor:
    <<: *hardened
    command:
      - services.cli
      - monitor
      - --zenoh-config=/etc/pomona/zenoh/compose/operator.json5
      - --host=0.0.0.0
      - --port=8080

volumes:
  zenoh-configs:
