#!/bin/sh
# Issue the TLS certificates of a hardened Pomona deployment (deploy/zenoh/hardened/*.json5).
#
#   make-certs.sh OUT_DIR [ROUTER_NAME ...]
#
# OUT_DIR gets ca.crt, and for each router and each service a <name>.crt / <name>.key pair whose
# certificate common name is the name the router's access control matches (camera_ingest,
# recognition, ..., pose_consumer, arm_controller, ros2_bridge; "operator" for the tools: subscribe, and re-arm). The
# harvester box's router certificate (router.crt, common name pomona-router) is valid for localhost,
# 127.0.0.1 and every ROUTER_NAME (DNS names or IPv4 addresses under which the other box reaches it);
# a second box's router gets its own (router-remote.crt, common name pomona-router-remote).
#
# The CA key (ca.key) is created in OUT_DIR on the first run and reused after: issue the second box's
# certificates from the same CA, then move ca.key OFF the boxes. Keys are written mode 0600.
# Certificates are valid for 825 days (DAYS=... to change). Needs the openssl command.
set -eu
case ${1:-} in
  ''|-h|--help) sed -n '2,15p' "$0"; [ $# -ge 1 ] && exit 0; exit 2 ;;
esac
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
for svc in camera_ingest recognition cloud_processing grasp_estimation pose_consumer arm_controller ros2_bridge operator; do
  issue "$svc" "$svc" "DNS:$(echo "$svc" | tr _ -).pomona"
done
chmod 644 ./*.crt
echo "certificates in $out: ca.crt, router, router-remote, camera_ingest ... arm_controller, ros2_bridge, operator"
