#!/usr/bin/env python3
"""R11 on one cohort's pairs under the maps of several settings files, the figures themselves
unchanged: CASES.csv is what `calibrate --write-cases` wrote for the cohort (its `before`
columns, the figures under the settings given to that calibrate, before any map), and each
SETTINGS.json is a file `calibrate` wrote whose `risk.recalibration` is applied to them (the
spread of every file should be the one those figures were made under). Used to set maps
trained two ways against each other on the same fresh cohort (docs/calibration/README.md).

Usage: apply_maps.py CASES.csv SETTINGS.json [SETTINGS.json ...]   (pure Python)
"""
import csv
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import map_candidates as mc  # noqa: E402


def shown(m, p):
    if m is None:
        return p
    if p >= 1:
        return 1.0
    x = mc.logit(p)
    vaa, vab, vbb = m["covariance"]
    return mc.sigmoid(m["intercept"] + m["slope"] * x + mc.Z * math.sqrt(max(0, vaa + 2 * x * vab + x * x * vbb)))


def main(cases_path, settings_paths):
    rows = list(csv.DictReader(open(cases_path)))
    for path in [None] + settings_paths:
        maps = json.loads(Path(path).read_text())["risk"].get("recalibration") or {} if path else {}
        cells = []
        for limit in ("70", "80"):
            m = maps.get(f"below_{limit}")
            cases = [(shown(m, float(r[f"p{limit}_before"])), r[f"below_{limit}"] == "1") for r in rows]
            ok, d = mc.r11(cases)
            under = not all(o <= hi + 1e-12 for n, _, o, hi in d if n >= 30)
            cells.append(
                f"P(BG < {limit}) {'meets' if ok else 'misses'}{' (under-states)' if under else ''}, "
                f"top decile {d[-1][1]:.4f} / {d[-1][2]:.4f}"
            )
        print(f"{path or 'no map'}: " + "; ".join(cells))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
