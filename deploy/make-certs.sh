#!/usr/bin/env bash
# A private CA and TLS certificates for the robot's Zenoh router and one laptop.
#
#   deploy/make-certs.sh OUTDIR [ROBOT_NAME [LAPTOP_NAME]]   (defaults: saturn, laptop)
#
# OUTDIR/ca.pem, ca.key               the CA (keep ca.key off the robot)
# OUTDIR/robot.pem, robot.key         the router's server certificate (CN and SAN: ROBOT_NAME, localhost,
#                                     127.0.0.1; add the robot's LAN address with ROBOT_IPS=a,b)
# OUTDIR/laptop.pem, laptop.key       the laptop's client certificate (mTLS, CN=LAPTOP_NAME)
# Copy ca.pem + robot.* to /etc/tileloc/tls/ on the robot, ca.pem + laptop.* to the laptop's
# /etc/tileloc/tls/ (or edit the paths in laptop.json5). An existing CA is reused; the robot and
# laptop certificates are issued anew on each run.
set -euo pipefail

out="${1:?usage: make-certs.sh OUTDIR [ROBOT_NAME [LAPTOP_NAME]]}"
robot="${2:-saturn}"
laptop="${3:-laptop}"
days="${DAYS:-825}"
mkdir -p "$out"
umask 077

if [[ ! -f "$out/ca.pem" ]]; then
    openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -sha256 -days 3650 \
        -subj "/CN=tileloc private CA" -keyout "$out/ca.key" -out "$out/ca.pem" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        2>/dev/null
fi

issue() { # file-name common-name san extended-key-usage
    local name="$1" cn="$2" san="$3" eku="$4" ext
    ext="$(mktemp)"
    printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=%s\nsubjectAltName=%s\n' \
        "$eku" "$san" > "$ext"
    openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -sha256 \
        -subj "/CN=$cn" -keyout "$out/$name.key" -out "$out/$name.csr" 2>/dev/null
    openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
        -days "$days" -sha256 -extfile "$ext" -out "$out/$name.pem" 2>/dev/null
    rm -f "$out/$name.csr" "$ext"
}

san="DNS:$robot,DNS:localhost,IP:127.0.0.1"
IFS=',' read -r -a ips <<< "${ROBOT_IPS:-}"
for ip in "${ips[@]}"; do [[ -n "$ip" ]] && san+=",IP:$ip"; done
issue robot "$robot" "$san" "serverAuth,clientAuth"
issue laptop "$laptop" "DNS:$laptop" "clientAuth"
chmod 0644 "$out/ca.pem" "$out/robot.pem" "$out/laptop.pem"
openssl verify -CAfile "$out/ca.pem" "$out/robot.pem" "$out/laptop.pem" >/dev/null
echo "certificates in $out: ca.pem, robot.pem/.key (router, CN=$robot), laptop.pem/.key (client, CN=$laptop)"
