#!/usr/bin/env bash
# Times `glycemic-cds recommend` (release build, all cores) on N generated windows.
# Usage: benches/recommend-throughput.sh [N]   (default 10000)
set -euo pipefail
cd "$(dirname "$0")/.."
n="${1:-10000}"
cargo build --release --quiet
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
python3 benches/make_windows.py --count "$n" --out "$tmp/windows.jsonl"
best=""
for run in 1 2 3; do
  start=$(date +%s%N)
  target/release/glycemic-cds recommend -i "$tmp/windows.jsonl" -o "$tmp/out.jsonl"
  end=$(date +%s%N)
  ms=$(( (end - start) / 1000000 ))
  if [ -z "$best" ] || [ "$ms" -lt "$best" ]; then best=$ms; fi
done
lines=$(wc -l < "$tmp/out.jsonl")
failed=$(grep -c '"status":4' "$tmp/out.jsonl" || true)
echo "windows: $n, output lines: $lines, refused: $failed, cores: $(nproc)"
echo "best of 3: ${best} ms, $(( n * 1000 / (best > 0 ? best : 1) )) windows/s"
