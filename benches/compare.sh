#!/usr/bin/env bash
# Measures two revisions in one run on the same machine: the criterion engine benchmarks, the
# batch throughput of `recommend` (interleaved runs in alternating order, best of 4) and the REST
# load (oha against each revision's `serve` on a fresh SQLite log, durable as in production;
# alternating order, best of 3).
# Usage: benches/compare.sh BASE [HEAD [N [REQUESTS]]]   (HEAD defaults to HEAD; N windows for
# recommend, default 10000; REQUESTS for the REST load, default 20000; GCDS_COMPARE_SKIP=criterion
# leaves the criterion part out)
# GCDS_COMPARE_SERVE_BASE / GCDS_COMPARE_SERVE_HEAD add options to each side's `serve` (one
# revision against itself with a setting on one side: `GCDS_COMPARE_SERVE_HEAD=--compress-content
# benches/compare.sh HEAD HEAD`); the REST part also prints the log's bytes per record.
# Each revision is checked out as a git worktree under target/compare/ and built there, so the
# working tree's uncommitted edits do not enter the comparison.
set -uo pipefail
cd "$(dirname "$0")/.."
base_rev="${1:?usage: benches/compare.sh BASE [HEAD [N]]}"
head_rev="${2:-HEAD}"
n="${3:-10000}"
requests="${4:-20000}"
checkout() { # rev -> directory
  local dir
  dir="$(pwd)/target/compare/$(git rev-parse --short "$1")"
  [ -d "$dir" ] || git worktree add --detach "$dir" "$1" >/dev/null 2>&1 || exit 1
  echo "$dir"
}
base="$(checkout "$base_rev")"
# HEAD of a clean working tree is this tree itself: its build is reused rather than made twice.
if [ "$head_rev" = HEAD ] && [ -z "$(git status --porcelain --untracked-files=no)" ]; then
  head="$(pwd)"
else
  head="$(checkout "$head_rev")"
fi
# The same revision on both sides (settings compared): one build.
if [ "$(git rev-parse "$base_rev")" = "$(git rev-parse "$head_rev")" ]; then base="$head"; fi
echo "== building $base_rev and $head_rev (release)"
(cd "$base" && cargo build --release --quiet) || exit 1
(cd "$head" && cargo build --release --quiet) || exit 1
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
python3 benches/make_windows.py --count "$n" --out "$tmp/windows.jsonl"
time_one() { # binary -> ms
  local start end
  start=$(date +%s%N)
  "$1" recommend -i "$tmp/windows.jsonl" -o "$tmp/out.jsonl" 2>/dev/null
  end=$(date +%s%N)
  echo $(( (end - start) / 1000000 ))
}
best_base=""; best_head=""
# Alternating order (base first on odd runs, head first on even ones): on a machine that slows
# down or speeds up during a run, the side that always went second would be penalised.
for run in 1 2 3 4; do
  if [ $((run % 2)) -eq 1 ]; then
    b=$(time_one "$base/target/release/glycemic-cds"); h=$(time_one "$head/target/release/glycemic-cds")
  else
    h=$(time_one "$head/target/release/glycemic-cds"); b=$(time_one "$base/target/release/glycemic-cds")
  fi
  echo "run $run: $base_rev ${b} ms, $head_rev ${h} ms"
  if [ -z "$best_base" ] || [ "$b" -lt "$best_base" ]; then best_base=$b; fi
  if [ -z "$best_head" ] || [ "$h" -lt "$best_head" ]; then best_head=$h; fi
done
echo "== recommend, $n windows, best of 4, $(nproc) cores"
echo "$base_rev: ${best_base} ms, $(( n * 1000 / best_base )) windows/s"
echo "$head_rev: ${best_head} ms, $(( n * 1000 / best_head )) windows/s"
oha="$(command -v oha || echo target/tools/bin/oha)"
if [ ! -x "$oha" ]; then
  echo "installing oha 1.16.0 into target/tools (a few minutes, once)"
  cargo install oha --locked --version 1.16.0 --root target/tools --quiet || exit 1
fi
python3 benches/make_windows.py --count 500 --seed 7 --out "$tmp/load-windows.jsonl"
rest_load() { # binary side -> recommendations/s (every 201 durable in the log); bytes/record to $tmp/bytes-side
  local work port pid key extra
  work="$(mktemp -d)"
  port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  if [ "$2" = base ]; then extra="${GCDS_COMPARE_SERVE_BASE:-}"; else extra="${GCDS_COMPARE_SERVE_HEAD:-}"; fi
  # shellcheck disable=SC2086 # the extra options are words
  GLYCEMIC_CDS_LOG=warn "$1" serve --bind "127.0.0.1:$port" --database "sqlite://$work/audit.db" $extra >"$work/out.txt" 2>"$work/err.txt" &
  pid=$!
  for _ in $(seq 1 100); do grep -q '^listening on' "$work/out.txt" 2>/dev/null && break; sleep 0.1; done
  key=$(grep '^integration key: ' "$work/out.txt" | awk '{print $3}')
  "$oha" -n "$requests" -c 32 -m POST -T application/json -H "Authorization: Bearer $key" \
    -Z "$tmp/load-windows.jsonl" --no-tui --output-format json "http://127.0.0.1:$port/v1/recommendations" >"$work/oha.json"
  kill "$pid"; wait "$pid" 2>/dev/null
  # After the clean stop the WAL is folded into the file: its size is the log's.
  python3 -c 'import os,sys; print(round(os.path.getsize(sys.argv[1]) / int(sys.argv[2])))' "$work/audit.db" "$requests" >"$tmp/bytes-$2"
  python3 -c 'import json,sys; o=json.load(open(sys.argv[1])); c=o.get("statusCodeDistribution",{}); assert int(c.get("201",0)) == int(sys.argv[2]), c; print(round(o["summary"]["requestsPerSec"]))' "$work/oha.json" "$requests"
  rm -rf "$work"
}
best_base=0; best_head=0
for run in 1 2 3; do
  if [ $((run % 2)) -eq 1 ]; then
    b=$(rest_load "$base/target/release/glycemic-cds" base); h=$(rest_load "$head/target/release/glycemic-cds" head)
  else
    h=$(rest_load "$head/target/release/glycemic-cds" head); b=$(rest_load "$base/target/release/glycemic-cds" base)
  fi
  echo "REST run $run: $base_rev ${b}/s ($(cat "$tmp/bytes-base") bytes/record), $head_rev ${h}/s ($(cat "$tmp/bytes-head") bytes/record)"
  [ "$b" -gt "$best_base" ] && best_base=$b
  [ "$h" -gt "$best_head" ] && best_head=$h
done
echo "== REST load, $requests posts over 32 connections, best of 3, $(nproc) cores"
echo "$base_rev ${GCDS_COMPARE_SERVE_BASE:-}: ${best_base} recommendations/s"
echo "$head_rev ${GCDS_COMPARE_SERVE_HEAD:-}: ${best_head} recommendations/s ($(python3 -c "print(f'{100 * ($best_head - $best_base) / $best_base:+.1f}%')"))"
if [ "${GCDS_COMPARE_SKIP:-}" = criterion ]; then exit 0; fi
echo "== criterion (cargo bench --bench engine), median of each benchmark"
for side in base head; do
  dir=$([ $side = base ] && echo "$base" || echo "$head")
  (cd "$dir" && cargo bench --quiet --bench engine -- --noplot 2>/dev/null) > "$tmp/$side.txt"
done
extract() { # file -> "name median unit" lines
  awk '/^[a-z_]+\/[a-z0-9_-]+/ { name = $1 } /time:/ { for (i = 1; i <= NF; i++) if ($i ~ /^\[/) { print name, $(i+2), $(i+3); break } }' "$1"
}
printf '%-22s %14s %14s\n' benchmark "$base_rev" "$head_rev"
# Joined by name: a benchmark only one revision has shows "-" for the other.
join -a1 -a2 -e '-' -o 0,1.2,1.3,2.2,2.3 <(extract "$tmp/base.txt" | sort) <(extract "$tmp/head.txt" | sort) |
  awk '{ printf "%-22s %10s %-3s %10s %-3s\n", $1, $2, $3, $4, $5 }'
