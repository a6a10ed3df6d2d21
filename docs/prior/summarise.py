#!/usr/bin/env python3
"""The README's tables of the new-admission trial, from the folders docs/prior/run.sh wrote."""
import json
import sys

out = sys.argv[1]
print("| K | chart | arm | patients with a BG < 70 | mean BG | BG in target | highest BG | fallbacks to the chart |")
print("|---|---|---|---|---|---|---|---|")
RUNS = [("4 h", "admission-4"), ("8 h", "admission-8"), ("12 h", "admission-12"),
        ("4 h, drift 0.3, meter 5%", "admission-4-stress")]
for k, name in RUNS:
    runs = {"": json.load(open(f"{out}/{name}/summary.json")),
            "prior": json.load(open(f"{out}/{name}-prior/summary.json"))}
    for p, q in zip(runs[""]["protocols"], runs["prior"]["protocols"]):
        r = p["protocol_arm"]
        print(f"| {k} | {p['protocol']} | chart | {r['patients_below_70']} | {r['mean_bg_mg_dl']:.1f} | "
              f"{100 * r['all_bg_share']['target']:.1f}% | {r['highest_mg_dl']:.1f} | — |")
        for name, s in (("risk-bounded, no prior", p), ("risk-bounded, ward's prior", q)):
            c = s["controllers"][0]
            r = c["regions"]
            print(f"| {k} | {p['protocol']} | {name} | {r['patients_below_70']} | {r['mean_bg_mg_dl']:.1f} | "
                  f"{100 * r['all_bg_share']['target']:.1f}% | {r['highest_mg_dl']:.1f} | "
                  f"{c['fallbacks']} of {r['interventions']} |")
print()
print("| K | chart | arm | decisions on windows under 20 h | next BG inside the 5-95% band | P(BG < 80 before next check), top decile: predicted / observed | top two deciles |")
print("|---|---|---|---|---|---|---|")
for k, run in RUNS:
    for tag, name in (("", "no prior"), ("-prior", "ward's prior")):
        s = json.load(open(f"{out}/{run}{tag}/summary.json"))
        for p in s["protocols"]:
            c = p["controllers"][0]["short_windows"]
            bins = c["reliability"]
            top = bins[-1] if bins else None
            two = bins[-2:] if len(bins) >= 2 else []
            n2 = sum(b["n"] for b in two)
            pred2 = sum(b["predicted"] * b["n"] for b in two) / n2 if n2 else float("nan")
            obs2 = sum(b["observed"] * b["n"] for b in two) / n2 if n2 else float("nan")
            print(f"| {k} | {p['protocol']} | {name} | {c['forecasts']} | {100 * c['inside_5_95']:.1f}% | "
                  f"{top['predicted']:.3f} / {top['observed']:.3f} (n {top['n']}) | {pred2:.3f} / {obs2:.3f} |" if top else
                  f"| {k} | {p['protocol']} | {name} | 0 | — | — | — |")
