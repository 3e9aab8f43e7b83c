#!/usr/bin/env bash
# Makes a test certificate authority and one certificate per identity of a
# multi-host deployment, for TLS with client certificates (mutual TLS):
#
#   router      the router's server certificate (SAN: the names and IPs below)
#   robot-r1    the robot's services (may write robot/r1/** and toponet/r1/**)
#   compute     place-worker and template workers
#   aggregator  the aggregator (the only writer of semantic/r1/**)
#   viewer      a client that may only get and subscribe to semantic/**
#
# The common name of each certificate is the identity Zenoh's access control
# matches (deploy/zenoh/router-tls.json5). For tests only: the keys are
# unencrypted and the CA signs whatever it is given.
#
#   deploy/tls/make-test-certs.sh [DIR] [ROUTER_IP_OR_NAME ...]
# DIR defaults to deploy/tls/test (ignored by git); the router certificate
# covers localhost, 127.0.0.1, toponet-router and the extra names given.
set -euo pipefail

dir=${1:-$(dirname "$0")/test}
shift || true
mkdir -p "$dir"
cd "$dir"

sans="DNS:localhost,DNS:toponet-router,IP:127.0.0.1,IP:10.77.0.1"
for n in "$@"; do
    if [[ $n =~ ^[0-9.]+$ ]]; then sans="$sans,IP:$n"; else sans="$sans,DNS:$n"; fi
done

openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 365 \
    -subj "/CN=toponet-test-ca" -keyout ca.key -out ca.pem 2>/dev/null

cert() { # name, extensions
    local name=$1 ext=$2
    openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
        -subj "/CN=$name" -keyout "$name.key" -out "$name.csr" 2>/dev/null
    openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days 365 \
        -extfile <(printf '%s\n' "$ext") -out "$name.pem" 2>/dev/null
    rm -f "$name.csr"
}
cert router "subjectAltName=$sans
extendedKeyUsage=serverAuth,clientAuth"
for id in robot-r1 compute aggregator viewer; do
    cert "$id" "subjectAltName=DNS:$id
extendedKeyUsage=clientAuth"
done
chmod 600 ./*.key
echo "wrote the CA and certificates of router, robot-r1, compute, aggregator, viewer to $(pwd)"
