#!/usr/bin/env python3
"""Summarises a docs/calibration/run.sh output folder as the README's table: for each cohort,
the trained (omega, kappa; under the whole fit's spread, omega and its covariance share), and on the held-out cohort under them the PIT's KS test and the
at-check reliability (top decile, and how many deciles of at least 30 cases fall outside their
95% binomial interval), then R11's aim and R12's means on the held-out cohorts. Usage: docs/calibration/summarise.py OUT_DIR"""
import json, re, sys
from pathlib import Path

out = Path(sys.argv[1] if len(sys.argv) > 1 else "out/calibration")
print("| cohort (drift, meter CV) | trained omega | trained kappa (beta-only) or covariance share (whole fit) | held-out pairs | KS statistic (p) | PIT histogram, tenths | P(BG < 70) top decile: predicted / observed [95%] | P(BG < 80) top decile | deciles outside (70; 80) |")
print("|---|---|---|---|---|---|---|---|---|")
for meter in ("0", "0.05"):
    for drift in ("0", "0.15", "0.3"):
        name = f"drift-{drift}-meter-{meter}"
        risk = json.loads((out / f"{name}.json").read_text())["risk"]
        text = (out / f"{name}-held-out.md").read_text()
        pairs = re.search(r"(\d+) pair\(s\)", text).group(1)
        lines = text.splitlines()
        header = next(l for l in lines if l.startswith("| | omega")).split("|")
        before = next(l for l in lines if l.startswith("| before |")).split("|")
        column = lambda name: before[next(k for k, h in enumerate(header) if h.strip().startswith(name))].strip()
        ks, p, hist = column("KS statistic"), column("KS p-value"), column("PIT histogram")
        share = risk["se_scale"] if risk.get("spread") == "beta_only" else f"share {risk.get('covariance_scale', 1.0)}"
        cells = []
        outside = []
        for limit in ("70", "80"):
            block = re.search(r"Reliability of P\(BG < %s\) at the next reading, before.*?\n\n(.*?)(\n\n|$)" % limit, text, re.S).group(1)
            rows = [r.split("|") for r in block.splitlines()[2:]]
            top = rows[-1]
            cells.append(f"{top[3].strip()} / {top[4].strip()} [{top[5].strip()}]")
            outside.append(str(sum(1 for r in rows if int(r[2]) >= 30 and r[6].strip() == "no")))
        print(f"| {drift}, {meter} | {risk['omega_per_sqrt_h']} | {share} | {pairs} | {ks} ({p}) | {hist} | {cells[0]} | {cells[1]} | {'; '.join(outside)} of 10 |")

# R11 and R12 on the held-out cohorts: the trained settings (their recalibration included) are
# the held-out run's "before"; the trained file names the maps it learned.
print()
print("| cohort (drift, meter CV) | recalibration trained (70; 80) | held-out R11, P(BG < 70) | R11, P(BG < 80) | P(BG < 70): mean shown / observed | P(BG < 80): mean shown / observed |")
print("|---|---|---|---|---|---|")
for meter in ("0", "0.05"):
    for drift in ("0", "0.15", "0.3"):
        name = f"drift-{drift}-meter-{meter}"
        risk = json.loads((out / f"{name}.json").read_text())["risk"]
        maps = risk.get("recalibration") or {}
        def describe(key):
            m = maps.get(key)
            return "none" if m is None else f"a {m['intercept']:.2f}, b {m['slope']:.2f} ({m['events']} below)"
        text = (out / f"{name}-held-out.md").read_text()
        block = re.search(r"\nR11 \(.*?\n\n(.*?)(\n\n|$)", text, re.S)
        if not block:
            continue
        row = next(l for l in block.group(1).splitlines() if l.startswith("| before |"))
        c = [x.strip() for x in row.split("|")[1:-1]]
        print(f"| {drift}, {meter} | {describe('below_70')}; {describe('below_80')} | {c[1]} | {c[2]} | {c[3]} | {c[4]} |")

# The candidate mean corrections (`calibrate --candidates`), when the held-out runs measured them.
rows = []
for meter in ("0", "0.05"):
    for drift in ("0", "0.15", "0.3"):
        text = (out / f"drift-{drift}-meter-{meter}-held-out.md").read_text()
        block = re.search(r"Candidate mean corrections.*?\n\n(.*?)(\n\n|$)", text, re.S)
        if not block:
            continue
        for line in block.group(1).splitlines()[2:]:
            c = [x.strip() for x in line.split("|")[1:-1]]
            rows.append(f"| {drift}, {meter} | {c[0]} | {c[1]} | {c[4]} | {c[5]} | {c[6]} | {c[7]} | {c[9]} | {c[10]} |")
if rows:
    print()
    print("| cohort (drift, meter CV) | correction | parameter | mean log-likelihood | KS statistic | PIT top tenth | P(BG < 70) top decile | P(BG < 80) top decile | deciles outside (70 / 80) |")
    print("|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
