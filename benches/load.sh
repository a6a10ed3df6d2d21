#!/usr/bin/env bash
# Load benchmark: oha (crates.io, a real HTTP load generator) against the release binary on
# loopback: N requests over C connections, bodies cycling through 500 generated typical windows,
# every recommendation durably audited (SQLite WAL, synchronous=FULL, on the project's disk).
# oha waits for every answer, so afterwards the audit row count must equal the number of 201
# responses exactly, and the chain must verify.
# Usage: benches/load.sh [requests] [connections]   (defaults 100000, 32)
set -euo pipefail
cd "$(dirname "$0")/.."
requests="${1:-100000}"
connections="${2:-32}"
oha="$(command -v oha || echo target/tools/bin/oha)"
if [ ! -x "$oha" ]; then
  echo "installing oha 1.16.0 into target/tools (a few minutes, once)"
  cargo install oha --locked --version 1.16.0 --root target/tools --quiet
fi
cargo build --release --locked --quiet
work="target/load-bench"
rm -rf "$work" && mkdir -p "$work"
python3 benches/make_windows.py --count 500 --seed 7 --out "$work/windows.jsonl"
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
GLYCEMIC_CDS_LOG=warn target/release/glycemic-cds serve --bind "127.0.0.1:$port" --database "sqlite://$work/audit.db" >"$work/out.txt" 2>"$work/err.txt" &
pid=$!
trap 'kill $pid 2>/dev/null || true; wait $pid 2>/dev/null || true' EXIT
for _ in $(seq 1 100); do grep -q '^listening on' "$work/out.txt" 2>/dev/null && break; sleep 0.1; done
key=$(grep '^integration key: ' "$work/out.txt" | awk '{print $3}')
auditor=$(grep '^auditor key: ' "$work/out.txt" | awk '{print $3}')
"$oha" -n "$requests" -c "$connections" -m POST -T application/json -H "Authorization: Bearer $key" \
  -Z "$work/windows.jsonl" --no-tui --output-format json "http://127.0.0.1:$port/v1/recommendations" >"$work/oha.json"
verify=$(curl -s -H "Authorization: Bearer $auditor" "http://127.0.0.1:$port/v1/audit/verify")
python3 - "$work/oha.json" "$verify" "$requests" <<'PY'
import json, sys
o, v, n = json.load(open(sys.argv[1])), json.loads(sys.argv[2]), int(sys.argv[3])
s, codes = o["summary"], o.get("statusCodeDistribution", {})
created = int(codes.get("201", 0))
errors = sum(o.get("errorDistribution", {}).values())
p = o["latencyPercentiles"]
print(f"requests {n}: status codes {codes}, errors {errors}")
print(f"throughput {s['requestsPerSec']:.0f} recommendations/s over {s['total']:.1f} s; "
      f"latency p50 {p['p50'] * 1e3:.2f} ms, p99 {p['p99'] * 1e3:.2f} ms, max {s['slowest'] * 1e3:.2f} ms")
print(f"audit: ok={v['ok']} records={v['records']}, 201 responses {created}")
ok = (v["ok"] and v["records"] == created == n and errors == 0
      and s["requestsPerSec"] >= 2500 and p["p99"] < 0.025)
print("PASS" if ok else "FAIL: targets are >= 2500/s, p99 < 25 ms, no errors, audit rows == 201 responses")
sys.exit(0 if ok else 1)
PY
