#!/bin/sh
# A clinic's certificates for mutual TLS on the Zenoh router (docs/deployment.md):
#   docs/zenoh/make-certs.sh OUT_DIR SITE ROUTER_NAME [ROUTER_NAME ...]
# OUT_DIR gets:
#   ca.pem, ca-key.pem                   the clinic's CA (keep ca-key.pem offline)
#   router.pem, router-key.pem           the router; its subjectAltName lists ROUTER_NAMEs
#   <role>/ca.pem, client.pem, client-key.pem
#                                        one directory per role: what that role's host or
#                                        container mounts as /etc/kinestream/tls/
# Roles (the certificate's common name is <SITE>-<role>, or `cloud`; the router's ACL matches
# it): ingest fusion kinematics recorder reader operator archive host cloud.
set -eu
[ $# -ge 3 ] || { echo "usage: $0 OUT_DIR SITE ROUTER_NAME [ROUTER_NAME ...]" >&2; exit 2; }
out=$1 site=$2
shift 2
days=${KINESTREAM_CERT_DAYS:-825}
mkdir -p "$out"
cd "$out"
umask 077
san=""
for n in "$@"; do
  case $n in
    *[!0-9.]*) san="${san:+$san,}DNS:$n" ;;
    *) san="${san:+$san,}IP:$n" ;;
  esac
done
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -keyout ca-key.pem -out ca.pem -days "$days" \
  -subj "/CN=$site kinestream CA" -addext "basicConstraints=critical,CA:TRUE" \
  -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
sign() {  # name CN extensions
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -keyout "$1-key.pem" -out "$1.csr" -subj "/CN=$2" 2>/dev/null
  printf '%s\n' "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -out "$1.pem" \
    -days "$days" -extfile "$1.ext" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
sign router "$1" "subjectAltName=$san
extendedKeyUsage=serverAuth
basicConstraints=CA:FALSE"
for role in ingest fusion kinematics recorder reader operator archive host cloud; do
  cn="$site-$role"
  [ "$role" = cloud ] && cn=cloud
  sign "$role" "$cn" "extendedKeyUsage=clientAuth
basicConstraints=CA:FALSE"
  mkdir -p "$role"
  mv "$role.pem" "$role/client.pem"
  mv "$role-key.pem" "$role/client-key.pem"
  cp ca.pem "$role/ca.pem"
done
rm -f ca.srl
chmod 644 ca.pem router.pem ./*/ca.pem ./*/client.pem
echo "certificates for $site in $out (router names: $*)"
