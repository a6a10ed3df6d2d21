#!/usr/bin/env bash
# Page render latency: the release binary on loopback with a log of 1,000 recommendations of
# 50 patients (a tenth with feedback), one clinician and one auditor session; N GETs over C
# connections per page (benches/ui_load.rs). Every view is written to the access log (fsynced)
# before the page is answered, as in production, so the figures include that write.
# Usage: benches/ui-load.sh [N] [C]   (defaults 2000, 4)
set -euo pipefail
cd "$(dirname "$0")/.."
n="${1:-2000}"
c="${2:-4}"
cargo build --release --locked --quiet
cargo bench --locked --quiet --bench ui_load --no-run 2>/dev/null
loader=$(ls -t target/release/deps/ui_load-* | grep -v '\.d$' | head -n 1)
work="target/ui-bench"
rm -rf "$work" && mkdir -p "$work"
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
base="http://127.0.0.1:$port"
GLYCEMIC_CDS_LOG=warn target/release/glycemic-cds serve --bind "127.0.0.1:$port" --database "sqlite://$work/audit.db" \
  >"$work/out.txt" 2>"$work/err.txt" &
pid=$!
trap 'kill $pid 2>/dev/null || true; wait $pid 2>/dev/null || true' EXIT
for _ in $(seq 1 100); do grep -q '^listening on' "$work/out.txt" 2>/dev/null && break; sleep 0.1; done
key() { grep "^$1 key: " "$work/out.txt" | awk '{print $3}'; }
python3 - "$base" "$(key integration)" "$(key clinician)" > "$work/ids.txt" <<'PY'
import json, sys, urllib.request
base, integration, clinician = sys.argv[1:4]
window = json.load(open("examples/window-typical.json"))
def call(method, path, key, body):
    req = urllib.request.Request(base + path, data=json.dumps(body).encode(), method=method,
        headers={"Authorization": "Bearer " + key, "Content-Type": "application/json"})
    return json.load(urllib.request.urlopen(req))
ids = []
for k in range(1000):
    w = dict(window, patient_id=f"bench-{k % 50:02d}")
    ids.append(call("POST", "/v1/recommendations", integration, w)["id"])
for i in ids[::10]:
    call("POST", f"/v1/recommendations/{i}/feedback", clinician, {"outcome": "accepted", "arm": "protocol"})
print("\n".join(ids))
PY
session() {
  local jar="$work/jar-$1"
  curl -s -c "$jar" -b "$jar" "$base/ui/login" -o "$work/login.html"
  local csrf
  csrf=$(grep -o 'name="csrf" value="[^"]*"' "$work/login.html" | sed 's/.*value="//;s/"$//')
  curl -s -c "$jar" -b "$jar" -X POST "$base/ui/login" --data-urlencode "key=$2" --data-urlencode "csrf=$csrf" -o /dev/null
  echo "gcds_session=$(awk '$6 == "gcds_session" {print $7}' "$jar")"
}
clin=$(session clinician "$(key clinician)")
aud=$(session auditor "$(key auditor)")
mapfile -t ids < <(head -n 200 "$work/ids.txt")
recs=(); for i in "${ids[@]}"; do recs+=("/ui/recommendations/$i"); done
patients=(); for k in $(seq -w 0 49); do patients+=("/ui/patients/bench-$k"); done
echo "== a recommendation (200 different records)"; "$loader" "$base" "$clin" "$n" "$c" "${recs[@]}"
echo "== a patient's list (50 patients, 20 each)"; "$loader" "$base" "$clin" "$n" "$c" "${patients[@]}"
echo "== the start page"; "$loader" "$base" "$clin" "$n" "$c" /ui
echo "== the audit page (three filters)"; "$loader" "$base" "$aud" "$n" "$c" /ui/audit "/ui/audit?outcome=accepted" "/ui/audit?patient_id=bench-07"
echo "== verifying the 1,100-record chain"; "$loader" "$base" "$aud" 100 1 /ui/audit/verify
