#!/usr/bin/env bash
# Measures two revisions in one run on the same machine: the criterion engine benchmarks and the
# batch throughput of `recommend` (interleaved runs in alternating order, best of 4).
# Usage: benches/compare.sh BASE [HEAD [N]]   (HEAD defaults to HEAD; N windows, default 10000)
# Each revision is checked out as a git worktree under target/compare/ and built there, so the
# working tree's uncommitted edits do not enter the comparison.
set -uo pipefail
cd "$(dirname "$0")/.."
base_rev="${1:?usage: benches/compare.sh BASE [HEAD [N]]}"
head_rev="${2:-HEAD}"
n="${3:-10000}"
checkout() { # rev -> directory
  local dir
  dir="$(pwd)/target/compare/$(git rev-parse --short "$1")"
  [ -d "$dir" ] || git worktree add --detach "$dir" "$1" >/dev/null 2>&1 || exit 1
  echo "$dir"
}
base="$(checkout "$base_rev")"
head="$(checkout "$head_rev")"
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
