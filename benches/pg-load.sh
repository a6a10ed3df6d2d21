#!/usr/bin/env bash
# Durable advices on PostgreSQL with one and with two replicas (oha, like benches/load.sh for
# SQLite): a fresh PostgreSQL from Debian's binaries in target/pg-bench (run as the postgres user
# when we are root), `glycemic-cds migrate`, keys made with `keys create`, then N POSTs over C
# connections to one replica, and N POSTs split over two replicas (two oha runs at once, C/2
# connections each). After each run the audit rows must equal the 201 answers and the chain
# must verify. Usage: benches/pg-load.sh [N] [C]   (defaults 40000, 32)
set -euo pipefail
cd "$(dirname "$0")/.."
n="${1:-40000}"
c="${2:-32}"
oha="$(command -v oha || echo target/tools/bin/oha)"
if [ ! -x "$oha" ]; then cargo install oha --locked --version 1.16.0 --root target/tools --quiet; fi
cargo build --release --locked --quiet
bin=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n 1)
work="$PWD/target/pg-bench"
rm -rf "$work" && mkdir -p "$work"
as_pg() { if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi; }
[ "$(id -u)" = 0 ] && chown postgres "$work"
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
pgport=$(free_port)
as_pg "$bin/initdb" -D "$work/data" -U gcds --auth=trust -E UTF8 >/dev/null
as_pg "$bin/pg_ctl" -D "$work/data" -o "-p $pgport -k $work -c listen_addresses=127.0.0.1" -l "$work/pg.log" -w start >/dev/null
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  as_pg "$bin/pg_ctl" -D "$work/data" -m fast stop >/dev/null 2>&1 || true
}
trap cleanup EXIT
db="postgres://gcds@127.0.0.1:$pgport/postgres"
target/release/glycemic-cds migrate --database "$db" >/dev/null
key=$(target/release/glycemic-cds keys create --role integration --database "$db" | tail -n 1)
auditor=$(target/release/glycemic-cds keys create --role auditor --database "$db" | tail -n 1)
python3 benches/make_windows.py --count 500 --seed 7 --out "$work/windows.jsonl"
start_replica() {
  local port; port=$(free_port)
  GLYCEMIC_CDS_LOG=warn target/release/glycemic-cds serve --bind "127.0.0.1:$port" --database "$db" \
    >"$work/out-$port.txt" 2>"$work/err-$port.txt" &
  pids+=($!)
  for _ in $(seq 1 100); do grep -q '^listening on' "$work/out-$port.txt" 2>/dev/null && break; sleep 0.1; done
  echo "$port"
}
load() { # port requests connections output
  "$oha" -n "$2" -c "$3" -m POST -T application/json -H "Authorization: Bearer $key" \
    -Z "$work/windows.jsonl" --no-tui --output-format json "http://127.0.0.1:$1/v1/recommendations" >"$4"
}
report() { # label port files...
  local label=$1 port=$2; shift 2
  local verify; verify=$(curl -s -H "Authorization: Bearer $auditor" "http://127.0.0.1:$port/v1/audit/verify")
  python3 - "$label" "$verify" "$@" <<'PY'
import json, sys
label, v, files = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3:]
runs = [json.load(open(f)) for f in files]
created = sum(int(o.get("statusCodeDistribution", {}).get("201", 0)) for o in runs)
errors = sum(sum(o.get("errorDistribution", {}).values()) for o in runs)
wall = max(o["summary"]["total"] for o in runs)
p99 = max(o["latencyPercentiles"]["p99"] for o in runs)
p50 = max(o["latencyPercentiles"]["p50"] for o in runs)
print(f"{label}: {created} created in {wall:.1f} s = {created / wall:.0f} durable advices/s; "
      f"p50 {p50 * 1e3:.1f} ms, p99 {p99 * 1e3:.1f} ms (worst replica); errors {errors}; "
      f"audit ok={v['ok']} records={v['records']}")
PY
}
a=$(start_replica)
load "$a" "$n" "$c" "$work/one.json"
report "1 replica, $c connections" "$a" "$work/one.json"
b=$(start_replica)
load "$a" "$((n / 2))" "$((c / 2))" "$work/two-a.json" &
la=$!
load "$b" "$((n / 2))" "$((c / 2))" "$work/two-b.json"
wait "$la"
report "2 replicas, $((c / 2)) connections each (the log now also holds the first run)" "$a" "$work/two-a.json" "$work/two-b.json"
