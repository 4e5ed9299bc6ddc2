#!/usr/bin/env bash
# Create a private CA and the TLS certificates of one mmwave-cosim deployment.
#
#   deploy/make_certs.sh DIR [ORCHESTRATOR_HOST ...]
#
# DIR receives (created if missing, mode 700):
#   ca.pem, ca.key                      the certificate authority (keep ca.key offline)
#   orchestrator.pem, orchestrator.key  the router's certificate (CN orchestrator); its
#                                       subjectAltName lists every ORCHESTRATOR_HOST
#                                       (default: localhost 127.0.0.1), which is what the
#                                       services check when they connect
#   world|channel|planner|safety.pem/.key
#                                       one client certificate per service; the common name
#                                       (CN) is the service name, which is what the ACL in
#                                       deploy/orchestrator.json5 matches
#
# Keys are EC P-256, written with umask 077. Certificates are valid for CERT_DAYS days
# (default 365). Nothing is overwritten: an existing DIR/ca.key is reused to sign, existing
# certificates are kept (delete them to re-issue).
#
# Never commit the output: DIR must not be inside a git work tree unless git ignores it.
set -euo pipefail

usage() { sed -n '2,21p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
[[ $# -ge 1 && "$1" != -h && "$1" != --help ]] || usage
command -v openssl >/dev/null || { echo "make_certs.sh: openssl not found" >&2; exit 1; }

DIR=$1; shift
HOSTS=("$@")
[[ ${#HOSTS[@]} -gt 0 ]] || HOSTS=(localhost 127.0.0.1)
DAYS=${CERT_DAYS:-365}
SERVICES=(world channel planner safety)

# Refuse to put private keys where `git add .` would pick them up (checked before anything
# is created).
existing=$DIR
while [[ ! -d $existing ]]; do existing=$(dirname "$existing"); done
if command -v git >/dev/null && top=$(git -C "$existing" rev-parse --show-toplevel 2>/dev/null); then
    abs=$(cd "$existing" && pwd)/${DIR#"$existing"}
    abs=${abs//\/\//\/}
    if ! git -C "$existing" check-ignore -q --no-index "${abs%/}/ca.key"; then
        echo "make_certs.sh: $DIR is inside the git work tree $top and not ignored;" >&2
        echo "  write the certificates outside the repository (e.g. ~/.config/cosim/certs)." >&2
        exit 1
    fi
fi

umask 077
mkdir -p "$DIR"
chmod 700 "$DIR"

san=""
for h in "${HOSTS[@]}"; do
    if [[ $h =~ ^[0-9.]+$ || $h == *:* ]]; then san+="IP:$h,"; else san+="DNS:$h,"; fi
done
san=${san%,}

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [[ ! -f "$DIR/ca.key" ]]; then
    newkey "$DIR/ca.key"
    openssl req -x509 -new -key "$DIR/ca.key" -sha256 -days "$DAYS" \
        -subj "/CN=mmwave-cosim CA" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" \
        -out "$DIR/ca.pem"
    echo "created $DIR/ca.pem (CA key $DIR/ca.key)"
fi

# issue NAME EXTENDED_KEY_USAGE [SUBJECT_ALT_NAMES]
issue() {
    local name=$1 eku=$2 alt=${3:-} ext
    if [[ -f "$DIR/$name.pem" ]]; then
        echo "kept    $DIR/$name.pem (delete it to re-issue)"
        return
    fi
    newkey "$DIR/$name.key"
    ext=$(mktemp)
    {
        echo "basicConstraints=critical,CA:FALSE"
        echo "keyUsage=critical,digitalSignature"
        echo "extendedKeyUsage=$eku"
        echo "subjectKeyIdentifier=hash"
        echo "authorityKeyIdentifier=keyid"
        [[ -z $alt ]] || echo "subjectAltName=$alt"
    } >"$ext"
    openssl req -new -key "$DIR/$name.key" -subj "/CN=$name" -out "$DIR/$name.csr"
    openssl x509 -req -in "$DIR/$name.csr" -CA "$DIR/ca.pem" -CAkey "$DIR/ca.key" \
        -CAcreateserial -days "$DAYS" -sha256 -extfile "$ext" -out "$DIR/$name.pem" 2>/dev/null
    rm -f "$ext" "$DIR/$name.csr"
    echo "created $DIR/$name.pem ($eku${alt:+; $alt})"
}

# The orchestrator's certificate also allows client use, for a deployment in which the
# orchestrator connects to a standalone zenohd (deploy/README.md).
issue orchestrator "serverAuth,clientAuth" "$san"
for svc in "${SERVICES[@]}"; do
    issue "$svc" "clientAuth"
done
chmod 600 "$DIR"/*.key
chmod 644 "$DIR"/*.pem
rm -f "$DIR/ca.srl"
