#!/usr/bin/env python3
"""An ensemble of seeds at several DEM step settings of a levee preset (step fractions,
`dem.step_fraction`, and inertia scalings, `dem.inertia_scaling`), and the comparison of each
setting's outcomes with the default's.

A granular bed under a structure is chaotic: one run against one run says nothing, so each
fraction runs the same seeds and the spread between seeds is the yardstick. Per member: the
first-settlement and failure head differences H, the settlement and tilt at fixed H, the wall
time and the DEM steps. Per fraction: medians and interquartile ranges, the failures, and
against the default a two-sided Mann-Whitney test (normal approximation with ties) and a
bootstrap 95 % interval of the difference of the medians (fixed seed); the failure heads, with
the members that stood censored at the rise's top, by Gehan's test. Standard library only.

    python3 tests/bench/step_ensemble.py --seeds 1-12 --fractions 0.15,0.3 --parallel 2
    python3 tests/bench/step_ensemble.py --seeds 1-12 --inertia 0.0044,0.0048 --parallel 2
    python3 tests/bench/step_ensemble.py --stages 'fast={"settle_damping": 0.7}'

A fraction is labelled by its value, an inertia scaling `i<diameter in m>`, a preparation
(`--stages LABEL=JSON`, fields of the scenario's `stages`) by its label; the default (0.15, no
scaling, the default preparation) is always run and is the reference.

Runs land in --out (default /tmp/levee-steps), one folder per member; a member whose
summary.json is there already is read, not run again.
"""

import argparse
import csv
import json
import math
import random
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = 0.15


def seeds(text):
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def at_head(rows, key, h):
    """The value of `key` at the first rise sample whose head difference reaches `h`."""
    for r in rows:
        if r["stage"] == "rise" and r["head_difference_m"] and float(r["head_difference_m"]) >= h:
            return float(r[key])
    return None


def member(args, base, variant, seed):
    label, patch = variant
    d = Path(args.out) / f"f{label}-s{seed}"
    if not (d / "summary.json").is_file():
        d.mkdir(parents=True, exist_ok=True)
        doc = json.loads(json.dumps(base))
        doc["seed"] = seed
        doc.setdefault("dem", {}).pop("dt_s", None)
        for section, fields in patch.items():
            doc.setdefault(section, {}).update(fields)
        (d / "scenario.json").write_text(json.dumps(doc))
        subprocess.run(
            [args.levee, "run", str(d / "scenario.json"), "--out", str(d / "run"), "--threads", "1", "--deposits", "off"],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=open(d / "log.txt", "w"),
        )
        (d / "summary.json").write_bytes((d / "run" / "summary.json").read_bytes())
        (d / "probes.csv").write_bytes((d / "run" / "probes.csv").read_bytes())
    s = json.loads((d / "summary.json").read_text())
    rows = list(csv.DictReader(open(d / "probes.csv")))
    out = {
        "fraction": label,
        "seed": seed,
        "first": s.get("first_settlement_head_difference_m"),
        "failure": s.get("failure_head_difference_m"),
        "wall": s["wall_time_s"],
        "steps": s["dem_steps"],
    }
    for h in args.heads:
        out[f"settle@{h}"] = at_head(rows, "settlement_m", h)
        out[f"tilt@{h}"] = at_head(rows, "tilt_deg", h)
    return out


def quartiles(v):
    v = sorted(v)
    if len(v) < 2:
        return (v[0], v[0], v[0]) if v else (None, None, None)
    q = statistics.quantiles(v, n=4, method="inclusive")
    return q[0], q[1], q[2]


def mann_whitney(a, b):
    """Two-sided p of the Mann-Whitney U test, normal approximation with the tie correction."""
    pooled = sorted([(x, 0) for x in a] + [(x, 1) for x in b])
    ranks = [0.0] * len(pooled)
    i = 0
    ties = 0.0
    while i < len(pooled):
        j = i
        while j + 1 < len(pooled) and pooled[j + 1][0] == pooled[i][0]:
            j += 1
        for k in range(i, j + 1):
            ranks[k] = (i + j) / 2 + 1
        t = j - i + 1
        ties += t**3 - t
        i = j + 1
    n1, n2 = len(a), len(b)
    r1 = sum(r for r, (_, g) in zip(ranks, pooled) if g == 0)
    u = r1 - n1 * (n1 + 1) / 2
    mu = n1 * n2 / 2
    n = n1 + n2
    var = n1 * n2 / 12 * ((n + 1) - ties / (n * (n - 1)))
    if var <= 0:
        return 1.0
    z = (abs(u - mu) - 0.5) / math.sqrt(var)
    return math.erfc(max(z, 0.0) / math.sqrt(2))


def gehan(a, b):
    """Two-sided p comparing the failure heads of two groups with the members that did not fail
    by the rise's top censored there: every censoring is at the same head, so Gehan's
    generalised Wilcoxon test is the Mann-Whitney test with those members tied above every
    failure."""
    def heads(group):
        return [float("inf") if m["failure"] is None else m["failure"] for m in group]

    return mann_whitney(heads(a), heads(b))


def bootstrap(a, b, n=10000, seed=20261222):
    """A 95 % interval of median(b) - median(a), resampling each group."""
    rng = random.Random(seed)
    d = sorted(
        statistics.median(rng.choices(b, k=len(b))) - statistics.median(rng.choices(a, k=len(a)))
        for _ in range(n)
    )
    return d[int(0.025 * n)], d[int(0.975 * n)]


def fmt(x, p=2):
    return "–" if x is None else f"{x:.{p}f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="quick-levee")
    ap.add_argument("--seeds", type=seeds, default=seeds("1-12"))
    ap.add_argument("--fractions", default="0.15")
    ap.add_argument("--inertia", default="", help="inertia scaling diameters (model m), comma-separated")
    ap.add_argument(
        "--stages",
        action="append",
        default=[],
        help='a preparation, LABEL={"settle_damping": 0.7, ...} (stages fields); repeatable',
    )
    ap.add_argument("--heads", type=lambda t: [float(x) for x in t.split(",")], default=[2.0, 4.0])
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--out", default="/tmp/levee-steps")
    ap.add_argument("--levee", default=str(ROOT / "target" / "release" / "levee"))
    ap.add_argument("--csv", help="also write one row per member to this file")
    args = ap.parse_args()
    variants = [(DEFAULT, {})]
    for f in args.fractions.split(","):
        if f and float(f) != DEFAULT:
            variants.append((float(f), {"dem": {"step_fraction": float(f)}}))
    for d in args.inertia.split(","):
        if d:
            variants.append((f"i{d}", {"dem": {"inertia_scaling": {"min_diameter_m": float(d)}}}))
    for text in args.stages:
        label, _, fields = text.partition("=")
        variants.append((label, {"stages": json.loads(fields)}))
    fractions = [v[0] for v in variants]
    base = json.loads(subprocess.run([args.levee, "preset", args.preset], check=True, capture_output=True, text=True).stdout)
    jobs = [(v, s) for v in variants for s in args.seeds]
    with ThreadPoolExecutor(args.parallel) as pool:
        members = list(pool.map(lambda j: member(args, base, *j), jobs))
    print(f"{args.preset}, seeds {args.seeds[0]}-{args.seeds[-1]}, one thread each; H in m\n")
    print("| setting | seed | first settlement H | failure H | " + " | ".join(f"settlement, tilt at H = {h}" for h in args.heads) + " | DEM steps | wall (s) |")
    print("|---" * (6 + len(args.heads)) + "|")
    for m in members:
        at = " | ".join(f"{fmt(m[f'settle@{h}'], 3)} m, {fmt(m[f'tilt@{h}'], 2)}°" for h in args.heads)
        print(f"| {m['fraction']} | {m['seed']} | {fmt(m['first'])} | {fmt(m['failure'])} | {at} | {m['steps']} | {m['wall']:.1f} |")
    print()
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(members[0]), lineterminator="\n")
            w.writeheader()
            w.writerows(members)
    keys = ["first"] + [f"settle@{h}" for h in args.heads] + [f"tilt@{h}" for h in args.heads]
    ref = [m for m in members if m["fraction"] == DEFAULT] or [m for m in members if m["fraction"] == fractions[0]]
    print("| setting | quantity | median (IQR) | against the default: Mann-Whitney p, 95 % CI of the median difference |")
    print("|---|---|---|---|")
    for f in fractions:
        mine = [m for m in members if m["fraction"] == f]
        for k in keys:
            v = [m[k] for m in mine if m[k] is not None]
            r = [m[k] for m in ref if m[k] is not None]
            if not v:
                continue
            q1, med, q3 = quartiles(v)
            versus = "–"
            if f != ref[0]["fraction"] and r:
                lo, hi = bootstrap(r, v)
                versus = f"p = {mann_whitney(r, v):.2f}, [{lo:+.3f}, {hi:+.3f}]"
            print(f"| {f} | {k} | {med:.3f} ({q1:.3f}–{q3:.3f}) | {versus} |")
        fails = [m["failure"] for m in mine if m["failure"] is not None]
        steps = statistics.median(m["steps"] for m in mine)
        wall = statistics.median(m["wall"] for m in mine)
        versus = f"median {steps:.0f} DEM steps, {wall:.1f} s"
        if f != ref[0]["fraction"]:
            versus = f"Gehan p = {gehan(ref, mine):.2f}; " + versus
        print(f"| {f} | failures | {len(fails)} of {len(mine)}" + (f", median H {statistics.median(fails):.2f}" if fails else "") + f" | {versus} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
