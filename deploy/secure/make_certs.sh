#!/usr/bin/env bash
# Make the secure profile's certificates: a cell CA, the router's certificate, and one client
# certificate per service (common name cellguard-<name>: the router's access control keys on it).
#
#   deploy/secure/make_certs.sh OUT_DIR [NAME ...]
#
# NAMEs default to every service plus "monitor" (read-only dashboards) and "operator"
# (cellguard reset). Environment:
#   ROUTER_SAN   subjectAltName of the router's certificate: every name or address clients
#                put in their tls/ endpoint (default DNS:localhost,IP:127.0.0.1; e.g.
#                "DNS:router.cell1.local,IP:10.10.1.1")
#   DAYS         validity in days (default 825)
#   CA_DIR       sign with the CA in this directory (ca.pem, ca.key) instead of making one
#                (a plant of cells: one CA for the plant, so that every cell router and the
#                plant router trust each other; see deploy/README.md, the plant link)
#   PLANT_ROUTER_SAN  also make the plant router's certificate (plant-router.{pem,key}, common
#                name cellguard-plant-router: the one peer a cell router admits on its plant
#                interface): its subjectAltName, every name or address the cell routers put
#                in their tls/ endpoint to it (e.g. "IP:10.10.0.5")
# Writes OUT_DIR/{ca.pem,ca.key,router.pem,router.key,<name>.pem,<name>.key} and, per name,
# OUT_DIR/<name>.zenoh.json5: the Zenoh TLS settings of that client (point ZENOH_CONFIG at it).
# Keys are ECDSA P-256 (PKCS#8), readable by their owner only. Keep ca.key off the cell's PCs.
set -euo pipefail
out="${1:?usage: make_certs.sh OUT_DIR [NAME ...]}"
shift
names=("$@")
if [ ${#names[@]} -eq 0 ]; then
    names=(mocap joints distance governor recorder abb-gateway monitor operator)
fi
san="${ROUTER_SAN:-DNS:localhost,IP:127.0.0.1}"
days="${DAYS:-825}"
mkdir -p "$out"
umask 077
cd "$out"
abs="$(pwd)"

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [ -n "${CA_DIR:-}" ]; then
    cp "$CA_DIR/ca.pem" "$CA_DIR/ca.key" .
elif [ ! -f ca.pem ]; then
    key ca.key
    openssl req -x509 -new -key ca.key -sha256 -days "$days" -subj "/CN=cellguard cell CA" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out ca.pem
fi

leaf() {   # leaf NAME CN EXTFILE
    key "$1.key"
    openssl req -new -key "$1.key" -subj "/CN=$2" -out "$1.csr"
    openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$days" -sha256 \
        -extfile "$3" -out "$1.pem" 2>/dev/null
    rm -f "$1.csr"
}

cat > router.ext <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san
EXT
leaf router cellguard-router router.ext

if [ -n "${PLANT_ROUTER_SAN:-}" ]; then
    cat > plant-router.ext <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$PLANT_ROUTER_SAN
EXT
    leaf plant-router cellguard-plant-router plant-router.ext
fi

cat > client.ext <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
EXT
for name in "${names[@]}"; do
    leaf "$name" "cellguard-$name" client.ext
    cat > "$name.zenoh.json5" <<JSON
// Zenoh TLS settings of cellguard-$name (made by deploy/secure/make_certs.sh).
// ZENOH_CONFIG=$abs/$name.zenoh.json5 cellguard-... -e tls/<router>:7447
{
  transport: {
    unicast: { lowlatency: false, qos: { enabled: true } },   // as cellguard.runtime.bus.TRANSPORT_DEFAULTS
    link: {
      protocols: ["tls"],
      tx: { queue: { size: { real_time: 16 } } },   // as cellguard.runtime.bus.TRANSPORT_DEFAULTS
      tls: {
        root_ca_certificate: "$abs/ca.pem",
        connect_certificate: "$abs/$name.pem",
        connect_private_key: "$abs/$name.key",
        enable_mtls: true,            // on the connecting side too: present the certificate
        verify_name_on_connect: true, // the router's certificate must name the endpoint's host
      },
    },
  },
}
JSON
done
rm -f router.ext plant-router.ext client.ext ca.srl
chmod 644 ./*.pem ./*.json5
plant="${PLANT_ROUTER_SAN:+, plant router ($PLANT_ROUTER_SAN)}"
echo "make_certs: CA, router ($san)$plant and ${#names[@]} client certificates in $abs"
