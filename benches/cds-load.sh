#!/usr/bin/env bash
# CDS Hooks latency benchmark: the release binary with a generated client key on loopback, N
# patient-view calls with a full 24 h prefetch over C connections (benches/cds_load.rs, a
# single-threaded client, so that it takes as little of the 2 cores as it can).
# Usage: benches/cds-load.sh [N] [C]   (defaults 2000, 8)
set -euo pipefail
cd "$(dirname "$0")/.."
n="${1:-2000}"
c="${2:-8}"
cargo build --release --locked --quiet
cargo bench --locked --quiet --bench cds_load --no-run 2>/dev/null
loader=$(ls -t target/release/deps/cds_load-* | grep -v '\.d$' | head -n 1)
work="target/cds-bench"
rm -rf "$work" && mkdir -p "$work"
openssl ecparam -name secp384r1 -genkey -noout | openssl pkcs8 -topk8 -nocrypt -out "$work/key.pem"
python3 scripts/cds-jwt.py client-file --key "$work/key.pem" --kid bench --iss https://ehr.bench > "$work/clients.json"
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
GLYCEMIC_CDS_LOG=warn target/release/glycemic-cds serve --bind "127.0.0.1:$port" --database "sqlite://$work/audit.db" \
  --cds-clients "$work/clients.json" --public-url "http://127.0.0.1:$port" >"$work/out.txt" 2>"$work/err.txt" &
pid=$!
trap 'kill $pid 2>/dev/null || true; wait $pid 2>/dev/null || true' EXIT
for _ in $(seq 1 100); do grep -q '^listening on' "$work/out.txt" 2>/dev/null && break; sleep 0.1; done
python3 scripts/cds-jwt.py hook-call > "$work/body.json"
"$loader" "http://127.0.0.1:$port" "$work/key.pem" bench https://ehr.bench "$work/body.json" "$n" "$c"
