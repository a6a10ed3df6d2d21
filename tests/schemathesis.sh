#!/usr/bin/env bash
# Property-based API testing with schemathesis (PyPI) against the running service: one pass per
# role's key (the integration pass is the one CI requires), every check except
# positive_data_acceptance, which takes "valid against the schema" to mean "must be accepted"
# although the schema cannot say that times must be sorted or that a protocol must be loaded;
# such windows get their documented 422. Fails on any failure, on any 5xx in the server's log,
# or if a pass generated fewer than 1,000 requests.
set -euo pipefail
cd "$(dirname "$0")/.."
version=4.32.5
venv="${SCHEMATHESIS_VENV:-target/schemathesis-venv}"
if [ ! -x "$venv/bin/schemathesis" ] || ! "$venv/bin/schemathesis" --version 2>/dev/null | grep -q "$version"; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet "schemathesis==$version"
fi
cargo build --release --locked --quiet
work="$(mktemp -d)"
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
target/release/glycemic-cds serve --bind "127.0.0.1:$port" --database "sqlite://$work/audit.db" >"$work/out.txt" 2>"$work/err.txt" &
pid=$!
trap 'kill $pid 2>/dev/null || true; wait $pid 2>/dev/null || true; rm -rf "$work"' EXIT
for _ in $(seq 1 100); do grep -q '^listening on' "$work/out.txt" 2>/dev/null && break; sleep 0.1; done
status=0
for role in integration clinician auditor; do
  key=$(grep "^$role key: " "$work/out.txt" | awk '{print $3}')
  echo "== schemathesis as $role"
  if ! "$venv/bin/schemathesis" run openapi.yaml --url "http://127.0.0.1:$port" -H "Authorization: Bearer $key" \
      --checks all --exclude-checks positive_data_acceptance --max-examples 100 --seed 1 >"$work/st-$role.log" 2>&1; then
    status=1
  fi
  tail -n 25 "$work/st-$role.log"
  generated=$(grep -oE '[0-9]+ generated' "$work/st-$role.log" | tail -n 1 | awk '{print $1}')
  echo "$role: ${generated:-0} requests generated"
  if [ "${generated:-0}" -lt 1000 ]; then echo "fewer than 1000 requests generated as $role"; status=1; fi
done
server_errors=$(grep -c '"status":5[0-9][0-9]' "$work/err.txt" || true)
echo "server log: ${server_errors} responses with a 5xx status"
[ "$server_errors" -eq 0 ] || status=1
exit $status
