#!/usr/bin/env bash
# Makes a private CA and certificates for a first run of pvfleet with TLS (openssl only):
#   ca.pem / ca.key          the CA (keep ca.key offline once the certificates are made)
#   server.pem / server.key  one server certificate for the HTTPS listener and Mosquitto's
#                            TLS listener, for every --host given (DNS names or IPs)
#   client-NAME.pem / .key   a client certificate per --client NAME (a UAV, or the service
#                            itself towards a broker that requires one)
# Usage: deploy/make-certs.sh OUT_DIR [--days N] [--host NAME]... [--client NAME]...
# Defaults: --days 365, --host localhost --host 127.0.0.1 (plus the compose service names
# pvfleet and mqtt). An existing CA in OUT_DIR is reused, so new certificates (a renewal,
# another UAV) keep the trust the devices already have. Renew the server certificate by
# running this again and sending SIGHUP to `pvfleet serve` (Mosquitto: restart it).
set -euo pipefail
if [ $# -lt 1 ] || [ "${1#-}" != "$1" ]; then
  echo "usage: $0 OUT_DIR [--days N] [--host NAME]... [--client NAME]..." >&2
  exit 2
fi
out=$1
shift
days=365
hosts=()
clients=()
while [ $# -gt 0 ]; do
  case "$1" in
    --days) days=${2:?--days needs a number}; shift 2 ;;
    --host) hosts+=("${2:?--host needs a name}"); shift 2 ;;
    --client) clients+=("${2:?--client needs a name}"); shift 2 ;;
    *) echo "$0: unknown argument $1" >&2; exit 2 ;;
  esac
done
[ ${#hosts[@]} -gt 0 ] || hosts=(localhost 127.0.0.1 pvfleet mqtt)
command -v openssl >/dev/null || { echo "$0: needs openssl (apt-get install openssl)" >&2; exit 1; }
mkdir -p "$out"
cd "$out"
umask 077
key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }
if [ ! -f ca.pem ] || [ ! -f ca.key ]; then
  key ca.key
  openssl req -x509 -new -key ca.key -sha256 -days "$((days * 3))" -subj "/CN=pvfleet private CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out ca.pem
fi
sign() { # name cn extfile
  key "$1.key"
  openssl req -new -key "$1.key" -subj "/CN=$2" -out "$1.csr"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -sha256 \
    -days "$days" -extfile "$3" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$3"
}
san=""
for h in "${hosts[@]}"; do
  if [[ $h =~ ^[0-9.]+$ || $h == *:* ]]; then san+="IP:$h,"; else san+="DNS:$h,"; fi
done
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n' \
  "${san%,}" > server.ext
sign server "${hosts[0]}" server.ext
for c in "${clients[@]}"; do
  printf 'basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=clientAuth\n' > "client-$c.ext"
  sign "client-$c" "$c" "client-$c.ext"
done
# Certificates are public; keys stay private (0600), except that a broker in a container
# reads server.key as its own user: see deploy/README.md.
chmod 644 ca.pem server.pem client-*.pem 2>/dev/null || true
echo "certificates in $out: ca.pem, server.pem (for ${hosts[*]}), valid $days days${clients:+; clients: ${clients[*]}}" >&2
