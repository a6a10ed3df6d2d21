#!/usr/bin/env python3
"""Writes N varied, valid patient windows as JSON Lines (default 10,000) for throughput runs.

Each window is a plausible 24 h of ICU records: about 20 BG values at 30-180 min intervals,
about 6 insulin rate changes and 3 feed changes, a random protocol and weight. Deterministic for
a given --seed. Synthetic data only.
"""
import argparse
import datetime as dt
import json
import math
import random

p = argparse.ArgumentParser()
p.add_argument("--count", type=int, default=10_000)
p.add_argument("--seed", type=int, default=1)
p.add_argument("--out", default="-")
args = p.parse_args()
rng = random.Random(args.seed)
decision = dt.datetime(2026, 3, 2, 14, 0, tzinfo=dt.timezone.utc)


def ts(h):
    return (decision + dt.timedelta(hours=h)).strftime("%Y-%m-%dT%H:%M:%SZ")


def window(k):
    times, t = [], -23.8
    while t < -0.05:
        times.append(t)
        t += rng.uniform(0.5, 3.0) if rng.random() > 0.1 else 0.25
    base, amp, phase = rng.uniform(120, 230), rng.uniform(10, 50), rng.uniform(0, 6.28)
    glucose = [
        {"time": ts(h), "value": round(max(40, base + amp * math.sin(h / 4 + phase) + rng.gauss(0, 8)), 1), "unit": "mg/dL"}
        for h in times
    ]
    insulin = [{"time": ts(-25), "rate_u_per_h": round(rng.uniform(0.5, 4), 1)}]
    for h in sorted(rng.sample(range(-23, 0), 6)):
        insulin.append({"time": ts(h + 0.5), "rate_u_per_h": round(rng.uniform(0, 8), 1)})
    nutrition = [{"time": ts(-30), "rate_ml_per_h": rng.choice([40, 50, 60, 70]), "carbs_g_per_l": rng.choice([140, 169, 203])}]
    for h in sorted(rng.sample(range(-22, -1), 2)):
        nutrition.append({"time": ts(h + 0.25), "rate_ml_per_h": rng.choice([0, 30, 50, 60, 80]), "carbs_g_per_l": 140})
    return {
        "patient_id": f"synthetic-{k:06d}",
        "decision_time": ts(0),
        "protocol": rng.choice(["A", "B"]),
        "weight_kg": round(rng.uniform(50, 120), 1),
        "glucose": glucose,
        "insulin": insulin,
        "nutrition": nutrition,
    }


out = open(args.out, "w") if args.out != "-" else None
for k in range(args.count):
    line = json.dumps(window(k), separators=(",", ":"))
    print(line, file=out) if out else print(line)
