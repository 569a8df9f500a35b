#!/usr/bin/env bash
# A private CA and a router certificate for deploy/zenoh/router.json5, into deploy/zenoh/certs/.
#   deploy/zenoh/gen-certs.sh router.example.org [more host names or IPs…]
set -euo pipefail
[[ $# -ge 1 ]] || { echo "usage: $0 ROUTER_HOST [ALT_NAME…]" >&2; exit 2; }
dir=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/certs
mkdir -p "$dir"
cd "$dir"
san=""
for name in "$@"; do
  if [[ $name =~ ^[0-9.]+$ ]]; then san+="IP:$name,"; else san+="DNS:$name,"; fi
done
san=${san%,}
openssl req -x509 -newkey rsa:2048 -nodes -days 825 -subj "/CN=selective-sampling CA" -keyout ca.key -out ca.crt 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=$1" -keyout server.key -out server.csr 2>/dev/null
openssl x509 -req -in server.csr -CA ca.crt -CAkey ca.key -CAcreateserial -days 825 \
  -extfile <(printf "subjectAltName=%s\nextendedKeyUsage=serverAuth" "$san") -out server.crt 2>/dev/null
rm -f server.csr ca.srl
echo "wrote $dir/{ca.crt,ca.key,server.crt,server.key} for $san"
