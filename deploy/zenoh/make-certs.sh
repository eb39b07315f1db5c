#!/bin/sh
# Certificates for zenoh over mutual TLS (deploy/zenoh/vessel-tls.json5, shore-tls.json5).
#
#   make-certs.sh DIR ca                       the fleet's CA: DIR/ca.pem, DIR/ca.key (once)
#   make-certs.sh DIR vessel SYSID NAME...     DIR/vessel-SYSID.pem/.key, common name
#                                              vessel-SYSID, valid for the host NAMEs and IP
#                                              addresses shore dials (and localhost)
#   make-certs.sh DIR client [CN]              DIR/CN.pem/.key, common name CN (default shore)
#
# Needs openssl (1.1.1 or later). Keys are EC P-256, unencrypted (zenoh reads them as they are):
# keep them readable by their user only. ca.key signs everything: keep it off the vessel and the
# shore stations, and copy only ca.pem and each host's own pair to it.
set -eu

usage() {
    sed -n '4,8p' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
}

[ $# -ge 2 ] || usage
dir=$1
what=$2
shift 2
days=825
mkdir -p "$dir"
umask 077

sign() { # name subject extensions
    [ -f "$dir/ca.key" ] || { echo "$dir/ca.key not found: make the CA first ($0 $dir ca)" >&2; exit 1; }
    ext="$dir/$1.ext"
    printf '%s\n' "$3" >"$ext"
    openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "$2" \
        -keyout "$dir/$1.key" -out "$dir/$1.csr" 2>/dev/null
    openssl x509 -req -in "$dir/$1.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
        -CAcreateserial -days "$days" -extfile "$ext" -out "$dir/$1.pem" 2>/dev/null
    rm -f "$dir/$1.csr" "$ext"
    chmod 644 "$dir/$1.pem"
    echo "$dir/$1.pem, $dir/$1.key: $2"
}

case $what in
ca)
    [ $# -eq 0 ] || usage
    [ ! -e "$dir/ca.key" ] || { echo "$dir/ca.key exists: not overwritten" >&2; exit 1; }
    openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 3650 \
        -subj "/CN=marine-guidance fleet CA" -keyout "$dir/ca.key" -out "$dir/ca.pem" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
    chmod 644 "$dir/ca.pem"
    echo "$dir/ca.pem, $dir/ca.key: the fleet's CA"
    ;;
vessel)
    [ $# -ge 2 ] || usage
    sysid=$1
    shift
    case $sysid in '' | *[!0-9]*) echo "SYSID must be a number, got $sysid" >&2; exit 2 ;; esac
    san="DNS:localhost,IP:127.0.0.1"
    for name in "$@"; do
        case $name in
        *[!0-9.]* | '') case $name in *:*) san="$san,IP:$name" ;; *) san="$san,DNS:$name" ;; esac ;;
        *) san="$san,IP:$name" ;;
        esac
    done
    sign "vessel-$sysid" "/CN=vessel-$sysid" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san"
    ;;
client)
    [ $# -le 1 ] || usage
    cn=${1:-shore}
    case $cn in *[!A-Za-z0-9._-]*) echo "CN must be letters, digits, '.', '_' or '-', got $cn" >&2; exit 2 ;; esac
    sign "$cn" "/CN=$cn" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
subjectAltName=DNS:$cn"
    ;;
*)
    usage
    ;;
esac
