#!/bin/sh
# Issue the TLS certificates of a hardened Pomona deployment (deploy/zenoh/hardened/*.json5).
#
#   [CAMERAS="cam0 cam1"] make-certs.sh OUT_DIR [ROUTER_NAME ...]
#
# OUT_DIR gets ca.crt, and for each router and each service a <name>.crt / <name>.key pair whose
# certificate common name is the name the router's access control matches (camera_ingest,
# recognition, cloud_processing, grasp_estimation, ros2_bridge; "operator" for the tools: subscribe,
# and re-arm). Each camera/arm pair of CAMERAS (default cam0) gets its own pose_consumer.<camera> and
# arm_controller.<camera> pair: only those may put that camera's arm keys (`pomona hardened-acl
# --cameras ...` writes the router's rules and the session configs for the same cameras). The
# harvester box's router certificate (router.crt, common name pomona-router) is valid for localhost,
# 127.0.0.1 and every ROUTER_NAME (DNS names or IPv4 addresses under which the other box reaches it);
# a second box's router gets its own (router-remote.crt, common name pomona-router-remote).
#
# The CA key (ca.key) is created in OUT_DIR on the first run and reused after: issue the second box's
# certificates from the same CA, then move ca.key OFF the boxes. Keys are written mode 0600.
# Certificates are valid for 825 days (DAYS=... to change). Needs the openssl command.
set -eu
case ${1:-} in
  ''|-h|--help) sed -n '2,18p' "$0"; [ $# -ge 1 ] && exit 0; exit 2 ;;
esac
cameras=${CAMERAS:-cam0}
for cam in $cameras; do
  # A camera name is a key chunk ([A-Za-z0-9_-]{1,64}); the dot in <service>.<camera> cannot be in one.
  case $cam in
    *[!A-Za-z0-9_-]*) echo "make-certs.sh: camera name '$cam': expected [A-Za-z0-9_-]{1,64}" >&2; exit 2 ;;
  esac
  [ ${#cam} -le 64 ] || { echo "make-certs.sh: camera name '$cam' is longer than 64" >&2; exit 2; }
done
out=$1; shift
days=${DAYS:-825}
mkdir -p "$out"
umask 077
cd "$out"
if [ ! -f ca.key ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -sha256 \
    -keyout ca.key -out ca.crt -days "$days" -subj "/CN=pomona-ca" 2>/dev/null
fi
issue() {  # issue FILE_NAME COMMON_NAME SUBJECT_ALT_NAMES
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -sha256 \
    -keyout "$1.key" -out "$1.csr" -subj "/CN=$2" 2>/dev/null
  {
    echo "basicConstraints=CA:FALSE"
    echo "keyUsage=digitalSignature,keyEncipherment"
    echo "extendedKeyUsage=serverAuth,clientAuth"
    echo "subjectAltName=$3"
  } > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.crt -CAkey ca.key -CAcreateserial -sha256 \
    -days "$days" -out "$1.crt" -extfile "$1.ext" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
sans="DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
  case $name in
    *[!0-9.]*) sans="$sans,DNS:$name" ;;
    *) sans="$sans,IP:$name" ;;
  esac
done
issue router pomona-router "$sans"
# A second box's router (router-remote.json5) has its own key: its services reach it on localhost.
issue router-remote pomona-router-remote "DNS:localhost,IP:127.0.0.1"
# Client certificates still carry a SAN: rustls rejects certificates without one.
for svc in camera_ingest recognition cloud_processing grasp_estimation ros2_bridge operator; do
  issue "$svc" "$svc" "DNS:$(echo "$svc" | tr _ -).pomona"
done
for cam in $cameras; do
  for svc in pose_consumer arm_controller; do
    issue "$svc.$cam" "$svc.$cam" "DNS:$(echo "$svc.$cam" | tr _ -).pomona"
  done
done
chmod 644 ./*.crt
echo "certificates in $out: ca.crt, router, router-remote, camera_ingest ... ros2_bridge, operator;" \
  "pose_consumer.<camera> and arm_controller.<camera> for $cameras"
