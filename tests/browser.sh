#!/usr/bin/env bash
# The pages in a real browser: Debian's Chromium driven by puppeteer-core, with axe-core
# (both from npm). Starts the release build on a free port with a fresh database, makes a
# clinician key labelled with a person, runs tests/browser.js, and fails on any failed check
# or any 5xx in the server's log. Screenshots go to docs/ui/ (the README's figures).
set -euo pipefail
cd "$(dirname "$0")/.."
chrome="${CHROMIUM:-$(command -v chromium || command -v chromium-browser || true)}"
if [ -z "$chrome" ]; then echo "no chromium: apt-get install -y chromium"; exit 1; fi
dir=target/npm-browser
want='puppeteer-core@26.1.0 axe-core@4.14.1'
if [ ! -f "$dir/.installed" ] || [ "$(cat "$dir/.installed")" != "$want" ]; then
  mkdir -p "$dir"
  [ -f "$dir/package.json" ] || echo '{"name":"gcds-browser-test","private":true}' > "$dir/package.json"
  # shellcheck disable=SC2086
  npm install --prefix "$dir" --silent --no-audit --no-fund $want
  echo "$want" > "$dir/.installed"
fi
cargo build --release --locked --quiet
work="$(mktemp -d)"
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
db="sqlite://$work/audit.db"
# The ward is in Chicago; the test posts a window in +02:00: every time must read CST.
zone=America/Chicago
target/release/glycemic-cds serve --bind "127.0.0.1:$port" --database "$db" --time-zone "$zone" >"$work/out.txt" 2>"$work/err.txt" &
pid=$!
trap 'kill $pid 2>/dev/null || true; wait $pid 2>/dev/null || true; rm -rf "$work"' EXIT
for _ in $(seq 1 100); do grep -q '^listening on' "$work/out.txt" 2>/dev/null && break; sleep 0.1; done
key() { grep "^$1 key: " "$work/out.txt" | awk '{print $3}'; }
nurse=$(target/release/glycemic-cds keys create --role clinician --user "RN Test Nurse" --database "$db" | tail -n 1)
mkdir -p docs/ui target/browser
status=0
GCDS_BASE="http://127.0.0.1:$port" GCDS_INTEGRATION="$(key integration)" GCDS_CLINICIAN="$nurse" \
  GCDS_AUDITOR="$(key auditor)" GCDS_CHROMIUM="$chrome" GCDS_NODE_MODULES="$PWD/$dir/node_modules" GCDS_TIME_ZONE="$zone" \
  node tests/browser.js || status=1
server_errors=$(grep -c '"status":5[0-9][0-9]' "$work/err.txt" || true)
echo "server log: ${server_errors} responses with a 5xx status"
[ "$server_errors" -eq 0 ] || status=1
exit $status
