#!/usr/bin/env bash
# Property-based API testing with schemathesis (PyPI) against the running service, on SQLite and
# then on PostgreSQL (a temporary server from Debian's binaries, as the Rust tests start): one
# pass per role's key (the integration pass is the one CI requires), every check except
# positive_data_acceptance, which takes "valid against the schema" to mean "must be accepted"
# although the schema cannot say that times must be sorted or that a protocol must be loaded;
# such windows get their documented 422. Fails on any failure, on any 5xx in the server's log,
# or if a pass generated fewer than 1,000 requests.
# Usage: tests/schemathesis.sh [sqlite|postgres ...]   (default: both)
set -euo pipefail
cd "$(dirname "$0")/.."
version=4.32.5
venv="${SCHEMATHESIS_VENV:-target/schemathesis-venv}"
if [ ! -x "$venv/bin/schemathesis" ] || ! "$venv/bin/schemathesis" --version 2>/dev/null | grep -q "$version"; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet "schemathesis==$version"
fi
cargo build --release --locked --quiet
bin=target/release/glycemic-cds
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }

work="$(mktemp -d)"
pids=()
pg_dirs=()
cleanup() {
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; wait "$p" 2>/dev/null || true; done
  for d in "${pg_dirs[@]}"; do as_postgres "$pg_bin/pg_ctl" -D "$d/data" -m immediate stop >/dev/null 2>&1 || true; done
  rm -rf "$work" "${pg_dirs[@]}"
}
trap cleanup EXIT

# PostgreSQL's programs run as the `postgres` user when this script runs as root.
pg_bin=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1 || true)
as_postgres() { if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi; }

# Starts a fresh PostgreSQL in a temporary folder; sets pg_url.
start_postgres() {
  if [ -z "$pg_bin" ]; then echo "no PostgreSQL: apt-get install -y postgresql (.ci/run installs it)" >&2; return 1; fi
  local dir port
  dir="$(mktemp -d)"
  pg_dirs+=("$dir")
  [ "$(id -u)" = 0 ] && chown postgres: "$dir"
  port=$(free_port)
  as_postgres "$pg_bin/initdb" -D "$dir/data" -U gcds --auth=trust -E UTF8 >/dev/null
  as_postgres "$pg_bin/pg_ctl" -D "$dir/data" -l "$dir/log" -w \
    -o "-p $port -k $dir -c listen_addresses=127.0.0.1" start >/dev/null
  pg_url="postgres://gcds@127.0.0.1:$port/postgres"
}

status=0
run_backend() {
  local backend=$1 db port out err
  out="$work/$backend-out.txt"
  err="$work/$backend-err.txt"
  : >"$out"
  if [ "$backend" = postgres ]; then
    start_postgres
    db=$pg_url
    "$bin" migrate --database "$db" >/dev/null
    # No first-start keys on PostgreSQL: an operator makes them.
    for role in integration clinician auditor; do
      echo "$role key: $("$bin" keys create --role "$role" --database "$db" | sed -n 2p | tr -d ' ')" >>"$work/$backend-keys.txt"
    done
  else
    db="sqlite://$work/audit.db"
  fi
  port=$(free_port)
  "$bin" serve --bind "127.0.0.1:$port" --database "$db" >>"$out" 2>"$err" &
  pids+=($!)
  for _ in $(seq 1 100); do grep -q '^listening on' "$out" 2>/dev/null && break; sleep 0.1; done
  [ -f "$work/$backend-keys.txt" ] && cat "$work/$backend-keys.txt" >>"$out"
  for role in integration clinician auditor; do
    key=$(grep "^$role key: " "$out" | awk '{print $3}')
    echo "== schemathesis on $backend as $role"
    if ! "$venv/bin/schemathesis" run openapi.yaml --url "http://127.0.0.1:$port" -H "Authorization: Bearer $key" \
        --checks all --exclude-checks positive_data_acceptance --max-examples 100 --seed 1 >"$work/st-$backend-$role.log" 2>&1; then
      status=1
    fi
    tail -n 25 "$work/st-$backend-$role.log"
    generated=$(grep -oE '[0-9]+ generated' "$work/st-$backend-$role.log" | tail -n 1 | awk '{print $1}')
    echo "$backend, $role: ${generated:-0} requests generated"
    if [ "${generated:-0}" -lt 1000 ]; then echo "fewer than 1000 requests generated on $backend as $role"; status=1; fi
  done
  server_errors=$(grep -c '"status":5[0-9][0-9]' "$err" || true)
  echo "$backend server log: ${server_errors} responses with a 5xx status"
  [ "$server_errors" -eq 0 ] || status=1
}

backends=("$@")
[ ${#backends[@]} -gt 0 ] || backends=(sqlite postgres)
for b in "${backends[@]}"; do
  case "$b" in
    sqlite | postgres) run_backend "$b" ;;
    *) echo "unknown backend $b (sqlite or postgres)"; exit 2 ;;
  esac
done
exit $status
