#!/usr/bin/env python3
"""Measures candidate forms of a ward's recalibration map (R11) on held-out cohorts.

For each cohort NAME it reads two files that `glycemic-cds calibrate --write-cases` writes:
NAME-train.csv (calibrate on the training windows: the `fitted` columns are the figures a map
is fitted on) and NAME-held.csv (calibrate on the held-out windows with `--risk-settings` the
trained file: the `before` columns are the held-out figures under the trained spread, before
any map). It fits each candidate on the training pairs of a threshold whose figures miss R11
or R12's mean there (as `calibrate` does), applies it to the held-out figures and prints R11's
verdict, the top decile and deciles 8-9, and the map at the floor and at alpha.

The held-out windows were made by a policy that used the map in force when they were
simulated, so this is a screen: the verdict of a chosen form is measured again by running
docs/calibration/run.sh with it.

Usage: map_candidates.py DIR NAME [NAME ...]   (pure Python, no packages)
"""
import csv
import math
import sys

Z = 1.2815515655446004  # the 90% band
FLOOR = 1e-4


def logit(p):
    p = min(max(p, FLOOR), 1 - FLOOR)
    return math.log(p / (1 - p))


def sigmoid(x):
    if x >= 0:
        return 1 / (1 + math.exp(-x))
    e = math.exp(x)
    return e / (1 + e)


def fit(cases, centre=0.0, mode="free"):
    """eta = centre + a + b (x - centre), prior a ~ N(0, 2^2), b ~ N(1, 1), MAP by Newton.
    mode: free; capped (b <= 1); one (b = 1); fewN (one below N lows, capped above)."""
    xs = [(logit(p) - centre, 1.0 if y else 0.0) for p, y in cases]
    events = sum(1 for _, y in cases if y)
    if mode.startswith("few"):
        mode = "one" if events < int(mode[3:]) else "capped"
    pa, pb = 1 / 4.0, 1.0

    def objective(a, b):
        s = 0.0
        for u, y in xs:
            eta = centre + a + b * u
            s += max(eta, 0) + math.log1p(math.exp(-abs(eta))) - y * eta
        return s + 0.5 * pa * a * a + 0.5 * pb * (b - 1) ** 2

    def derivatives(a, b):
        g, h = [pa * a, pb * (b - 1)], [pa, 0.0, pb]
        for u, y in xs:
            s = sigmoid(centre + a + b * u)
            w = s * (1 - s)
            g[0] += s - y
            g[1] += (s - y) * u
            h[0] += w
            h[1] += w * u
            h[2] += w * u * u
        return g, h

    def newton(a, b, fixed):
        f = objective(a, b)
        for _ in range(100):
            g, (haa, hab, hbb) = derivatives(a, b)
            if fixed:
                da, db = g[0] / haa, 0.0
            else:
                det = haa * hbb - hab * hab
                if det <= 0:
                    return None
                da, db = (hbb * g[0] - hab * g[1]) / det, (haa * g[1] - hab * g[0]) / det
            step, moved = 1.0, False
            while step > 1e-8:
                na, nb = a - step * da, b - step * db
                nf = objective(na, nb)
                if nf <= f:
                    a, b, f, moved = na, nb, nf, True
                    break
                step *= 0.5
            if not moved or (abs(da) + abs(db)) * step < 1e-10:
                break
        return a, b

    start = newton(0.0, 1.0, mode == "one")
    if start is None:
        return None
    a, b = start
    if mode == "capped" and b > 1.0:
        a, b = newton(a, 1.0, True)
    _, (haa, hab, hbb) = derivatives(a, b)
    det = haa * hbb - hab * hab
    cov = (1 / haa, 0.0, 0.0) if mode == "one" else (hbb / det, -hab / det, haa / det)
    # `LogisticMap::check`'s limits on what a settings file may carry.
    if abs(a) > 10 or b > 5 or len(cases) < 30:
        return None
    return dict(a=a, b=b, cov=cov, centre=centre, least=b - Z * math.sqrt(max(cov[2], 0)))


def apply(m, p):
    if p >= 1:
        return 1.0
    u = logit(p) - m["centre"]
    vaa, vab, vbb = m["cov"]
    return sigmoid(m["centre"] + m["a"] + m["b"] * u + Z * math.sqrt(max(0, vaa + 2 * u * vab + u * u * vbb)))


def binomial_quantile(n, p, q):
    if p <= 0:
        return 0
    if p >= 1:
        return n
    lp, lq, c = math.log(p), math.log1p(-p), 0.0
    for k in range(n + 1):
        c += math.exp(math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1) + k * lp + (n - k) * lq)
        if c >= q:
            return k
    return n


def deciles(cases):
    cs = sorted(cases, key=lambda c: c[0])
    n, out = len(cs), []
    for k in range(10):
        b = cs[k * n // 10:(k + 1) * n // 10]
        m = len(b)
        if m == 0:
            continue
        predicted = sum(c[0] for c in b) / m
        out.append((m, predicted, sum(1 for c in b if c[1]) / m, binomial_quantile(m, predicted, 0.975) / m))
    return out


def r11(cases):
    d = deciles(cases)
    under = all(o <= hi + 1e-12 for m, _, o, hi in d if m >= 30)
    top = d[-1]
    return under and (top[0] < 30 or top[1] <= 2 * top[2] + 0.005), d


def r12(cases):
    n = len(cases)
    m, o = sum(c[0] for c in cases) / n, sum(1 for c in cases if c[1]) / n
    return (m <= 3 / n) if o <= 0 else (0.67 <= m / o <= 1.5)


def weighted_centre(cases):
    return sum(p * logit(p) for p, _ in cases) / sum(p for p, _ in cases)


CANDIDATES = [
    ("free slope (before)", None, "free"),
    ("free slope, prior centred at the figures", "weighted", "free"),
    ("slope at most 1", None, "capped"),
    ("slope 1 (odds scaled)", None, "one"),
    ("slope 1 below 20 lows, at most 1 above (chosen)", None, "few20"),
]


def main(directory, names):
    for name in names:
        rows = {part: list(csv.DictReader(open(f"{directory}/{name}-{part}.csv"))) for part in ("train", "held")}
        for limit in ("70", "80"):
            train = [(float(r[f"p{limit}_fitted"]), r[f"below_{limit}"] == "1") for r in rows["train"]]
            held = [(float(r[f"p{limit}_before"]), r[f"below_{limit}"] == "1") for r in rows["held"]]
            lows = sum(1 for c in train if c[1])
            if r11(train)[0] and r12(train):
                print(f"{name} P(BG < {limit}): no map trained ({lows} lows)")
                continue
            print(f"{name} P(BG < {limit}): trained on {len(train)} pairs, {lows} lows")
            for label, centre, mode in CANDIDATES:
                m = fit(train, weighted_centre(train) if centre else 0.0, mode)
                if m is None or m["least"] <= 0:
                    print(f"  {label}: refused")
                    continue
                ok, d = r11([(apply(m, p), y) for p, y in held])
                show = lambda k: f"{d[k][1]:.4f} / {d[k][2]:.4f}"
                print(
                    f"  {label}: slope {m['b']:.2f}; held-out R11 {'meets' if ok else 'misses'}; "
                    f"top decile {show(9)}, decile 9 {show(8)}, decile 8 {show(7)}; "
                    f"floor -> {apply(m, FLOOR):.5f}, 0.05 -> {apply(m, 0.05):.4f}"
                )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
