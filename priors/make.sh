#!/usr/bin/env bash
# Rebuilds priors/population.json, the shipped population prior (spec R9; README "The shipped
# population prior"): 400 synthetic patients of the project's own ward generator (seed 701, used
# for nothing else), the prior learned from their fits as `prior` learns a ward's, then its
# covariance multiplied by 4 (standard deviations doubled) so that a ward's own data dominate.
# Usage: priors/make.sh   (builds the release binary; the file's `created` changes, nothing else)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
bin=target/release/glycemic-cds
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
"$bin" cohort --patients 400 --seed 701 --output "$tmp/population-seed-701.csv"
"$bin" prior --cohort "$tmp/population-seed-701.csv" --widen 4 --output priors/population.json --force
