#!/usr/bin/env bash
# The new-admission trial of the README ("The ward's prior"): the ward's prior learned from a
# synthetic ward (its own seed, 501), then the trial's cohort (seed 1, 200 patients, charts A
# and B) admitted with the risk-bounded arm taking over after K = 4, 8 and 12 h of data, without
# and with the prior. Usage: docs/prior/run.sh OUT   (then docs/prior/summarise.py OUT)
set -euo pipefail
out="${1:?usage: docs/prior/run.sh OUT}"
cd "$(dirname "$0")/../.."
cargo build --release --quiet
bin=target/release/glycemic-cds
mkdir -p "$out"
"$bin" cohort --patients 300 --seed 501 --output "$out/ward.csv"
"$bin" prior --cohort "$out/ward.csv" --output "$out/prior.json" --force
for k in 4 8 12; do
  "$bin" simulate --patients 200 --seed 1 --admission-hours "$k" --controller risk-bounded \
    --output "$out/admission-$k" > /dev/null
  "$bin" simulate --patients 200 --seed 1 --admission-hours "$k" --controller risk-bounded \
    --prior "$out/prior.json" --output "$out/admission-$k-prior" > /dev/null
done
# A harder cohort for the calibration: drifting insulin sensitivity and a 5% meter (seed 3,
# 400 patients), K = 4 h.
for tag in stress stress-prior; do
  extra=()
  [ "$tag" = stress-prior ] && extra=(--prior "$out/prior.json")
  "$bin" simulate --patients 400 --seed 3 --si-drift 0.3 --meter-cv 0.05 --admission-hours 4 \
    --controller risk-bounded "${extra[@]}" --output "$out/admission-4-$tag" > /dev/null
done
