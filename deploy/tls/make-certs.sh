#!/usr/bin/env bash
# A CA, a router certificate and a client certificate (for mutual TLS), with openssl, for tests
# and first deployments. Usage: deploy/tls/make-certs.sh OUTDIR [ROUTER_NAME ...]
# The router certificate names localhost, 127.0.0.1, the compose service `router` and any extra
# ROUTER_NAME (a DNS name or an IP address). Keys are ECDSA P-256; certificates last 825 days.
set -euo pipefail
out=${1:?usage: make-certs.sh OUTDIR [ROUTER_NAME ...]}
shift
mkdir -p "$out"
cd "$out"

san="DNS:localhost,DNS:router,IP:127.0.0.1"
for name in "$@"; do
  if [[ $name =~ ^[0-9.]+$ || $name == *:* ]]; then san+=",IP:$name"; else san+=",DNS:$name"; fi
done

key() { openssl ecparam -name prime256v1 -genkey -noout -out "$1"; }

key ca-key.pem
openssl req -x509 -new -key ca-key.pem -sha256 -days 825 -subj "/CN=errxfer test CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -out ca.pem

issue() {  # issue NAME CN EXTFILE-LINES
  local name=$1 cn=$2 ext=$3
  key "$name-key.pem"
  openssl req -new -key "$name-key.pem" -subj "/CN=$cn" -out "$name.csr"
  printf '%b\n' "$ext" > "$name.ext"
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -sha256 \
    -days 825 -extfile "$name.ext" -out "$name.pem" 2>/dev/null
  rm -f "$name.csr" "$name.ext"
}

issue router router "subjectAltName=$san\nextendedKeyUsage=serverAuth\nkeyUsage=critical,digitalSignature"
issue client client "subjectAltName=DNS:client\nextendedKeyUsage=clientAuth\nkeyUsage=critical,digitalSignature"
rm -f ca.srl
chmod 600 ./*-key.pem
echo "wrote $(pwd): ca.pem, router.pem, router-key.pem, client.pem, client-key.pem"
