#!/bin/sh
# Make a lab certificate authority and the certificates of zenoh-tls-rig.json5 / zenoh-tls-author.json5.
#
#   sh make-lab-certs.sh [--out DIR] [--rig-host NAME_OR_IP]... [--user NAME]...
#
# DIR (default: certs/ next to this script) receives ca.pem (give it to every machine), ca.key (keep it
# offline), rig.pem/rig.key (the rig computer), and NAME.pem/NAME.key per user (default: author).
# The rig certificate is valid for localhost, 127.0.0.1 and every --rig-host: the name or address the
# authors put in --connect tls/RIG-HOST:7447. The user certificates' common name is the identity that
# access control sees (cert_common_names). Keys are not encrypted: keep them readable by their owner only.
set -eu
out="$(dirname "$0")/certs"
hosts="DNS:localhost,IP:127.0.0.1"
users=""
days=825
while [ $# -gt 0 ]; do
  case "$1" in
    --out) out="$2"; shift 2 ;;
    --rig-host)
      case "$2" in
        *[!0-9.]*) hosts="$hosts,DNS:$2" ;;
        *) hosts="$hosts,IP:$2" ;;
      esac
      shift 2 ;;
    --user) users="$users $2"; shift 2 ;;
    *) echo "usage: $0 [--out DIR] [--rig-host NAME_OR_IP]... [--user NAME]..." >&2; exit 2 ;;
  esac
done
[ -n "$users" ] || users="author"
mkdir -p "$out"
umask 077
cd "$out"
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days "$days" \
  -subj "/CN=shiftfeel-lab-ca" -keyout ca.key -out ca.pem 2>/dev/null
sign() {  # name, subjectAltName, extendedKeyUsage
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$1" \
    -keyout "$1.key" -out "$1.csr" 2>/dev/null
  printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=%s\n' \
    "$2" "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$days" \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
sign rig "$hosts" "serverAuth,clientAuth"
for user in $users; do
  sign "$user" "DNS:$user" "clientAuth"
done
chmod 644 ca.pem ./*.pem
echo "certificates in $out: ca.pem rig.pem$(for u in $users; do printf ' %s.pem' "$u"; done)"
