#!/usr/bin/env bash
# Reproduces docs/calibration/README.md: calibrate on ICUMM cohorts with drift 0, 0.15 and 0.3
# (training seeds 921-923, exact meter and a 5% meter), then assess the fitted omega on a
# held-out cohort of the same drift (seeds 931-933) run under it, with the candidate mean
# corrections measured there (`calibrate --candidates`).
# Usage: docs/calibration/run.sh [OUT_DIR]   (needs `cargo build --release`)
set -euo pipefail
B="${GLYCEMIC_CDS_BIN:-target/release/glycemic-cds}"
OUT="${1:-out/calibration}"
mkdir -p "$OUT"
k=0
for meter in 0 0.05; do
  for drift in 0 0.15 0.3; do
    k=$((k + 1))
    train=$((920 + k)); held=$((930 + k))
    name="drift-$drift-meter-$meter"
    "$B" simulate --patients 200 --seed "$train" --si-drift "$drift" --meter-cv "$meter" \
      --controller risk-bounded --write-windows --output "$OUT/$name-train" > /dev/null 2>&1
    "$B" calibrate --input "$OUT/$name-train/windows.jsonl" --output "$OUT/$name.json" --force \
      > "$OUT/$name-train.md"
    "$B" simulate --patients 200 --seed "$held" --si-drift "$drift" --meter-cv "$meter" \
      --controller risk-bounded --risk-settings "$OUT/$name.json" --write-windows \
      --output "$OUT/$name-held-out" > /dev/null 2>&1
    # The held-out pairs assessed under the trained omega: the "before" of this run.
    "$B" calibrate --input "$OUT/$name-held-out/windows.jsonl" --risk-settings "$OUT/$name.json" \
      --output "$OUT/$name-held-out.json" --force --candidates > "$OUT/$name-held-out.md"
    echo "$name: trained $(grep -o '"omega_per_sqrt_h": [0-9.e-]*' "$OUT/$name.json" | head -1) $(grep -o '"se_scale": [0-9.e-]*' "$OUT/$name.json" | head -1) $(grep -o '"covariance_scale": [0-9.e-]*' "$OUT/$name.json" | head -1)"
  done
done
