#!/usr/bin/env bash
# A CA, a router certificate and a client certificate (for mutual TLS), with openssl, for a
# deployment and for tests. Usage: deploy/tls/make-certs.sh OUTDIR [ROUTER_NAME ...]
# (the compose deployment: deploy/tls/make-certs.sh deploy/secrets/tls; deploy/secrets/ is
# git-ignored). It writes, apart so that each reader gets only its own:
#   OUTDIR/ca.pem                                the CA certificate, for every client
#   OUTDIR/router/{router.pem,router-key.pem,ca.pem}   what the router mounts, nothing else
#   OUTDIR/client/{client.pem,client-key.pem}    a client's, for mutual TLS
#   OUTDIR/ca/ca-key.pem                         the CA's private key: keep it offline
# The router certificate names localhost, 127.0.0.1, the compose service `router` and any extra
# ROUTER_NAME (a DNS name or an IP address). Keys are ECDSA P-256; certificates last 825 days.
set -euo pipefail
out=${1:?usage: make-certs.sh OUTDIR [ROUTER_NAME ...]}
shift
umask 077
mkdir -p "$out/ca" "$out/router" "$out/client"
cd "$out"

san="DNS:localhost,DNS:router,IP:127.0.0.1"
for name in "$@"; do
  if [[ $name =~ ^[0-9.]+$ || $name == *:* ]]; then san+=",IP:$name"; else san+=",DNS:$name"; fi
done

key() { openssl ecparam -name prime256v1 -genkey -noout -out "$1"; }

key ca/ca-key.pem
openssl req -x509 -new -key ca/ca-key.pem -sha256 -days 825 -subj "/CN=errxfer CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -out ca.pem

issue() {  # issue DIR NAME CN EXTFILE-LINES
  local dir=$1 name=$2 cn=$3 ext=$4
  key "$dir/$name-key.pem"
  openssl req -new -key "$dir/$name-key.pem" -subj "/CN=$cn" -out "$dir/$name.csr"
  printf '%b\n' "$ext" > "$dir/$name.ext"
  openssl x509 -req -in "$dir/$name.csr" -CA ca.pem -CAkey ca/ca-key.pem -CAcreateserial \
    -sha256 -days 825 -extfile "$dir/$name.ext" -out "$dir/$name.pem" 2>/dev/null
  rm -f "$dir/$name.csr" "$dir/$name.ext"
}

issue router router router "subjectAltName=$san\nextendedKeyUsage=serverAuth\nkeyUsage=critical,digitalSignature"
issue client client client "subjectAltName=DNS:client\nextendedKeyUsage=clientAuth\nkeyUsage=critical,digitalSignature"
cp ca.pem router/ca.pem
rm -f ca.srl
chmod 644 ca.pem router/ca.pem router/router.pem client/client.pem
echo "wrote $(pwd): ca.pem, router/ (router.pem, router-key.pem, ca.pem), client/, ca/ca-key.pem"
