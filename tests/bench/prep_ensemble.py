#!/usr/bin/env python3
"""The packing that preparations of a levee preset leave, on an ensemble of seeds: each
preparation (fields of the scenario's `stages`: `settle_damping`, `settle_force_ratio`,
`settle_step_fraction`, ...) runs the same seeds up to the end of the structure's seating
(`--stop-after place_structure`), and its packing (`summary.json`'s `packing`: porosity, the
porosity of the bottom, middle and top layers, coordination number, fabric, unbalanced force
ratio), the structure's seating and the preparation's DEM steps and wall time are compared with
the default preparation's: medians, interquartile ranges, a two-sided Mann-Whitney test and a
bootstrap 95 % interval of the median difference (the helpers of step_ensemble.py).

    python3 tests/bench/prep_ensemble.py --seeds 1-12 \\
        --stages 'fast={"settle_damping": 0.7, "settle_force_ratio": 0.01}'

Members land in --out (default /tmp/levee-prep), one folder each; a member whose summary.json
is there already is read, not run again.
"""

import argparse
import json
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from step_ensemble import ROOT, bootstrap, fmt, mann_whitney, quartiles, seeds  # noqa: E402

KEYS = [
    ("porosity", "porosity"),
    ("bottom layer", "layer0"),
    ("middle layer", "layer4"),
    ("top layer", "layer7"),
    ("coordination", "coordination"),
    ("rattlers", "rattlers"),
    ("fabric zz", "fabric_zz"),
    ("fabric anisotropy", "fabric_deviator"),
    ("unbalanced ratio", "unbalanced"),
    ("ground (m)", "ground"),
    ("seated base (m)", "seated"),
    ("DEM steps", "steps"),
    ("wall (s)", "wall"),
]


def member(args, base, variant, seed):
    label, fields = variant
    d = Path(args.out) / f"{label}-s{seed}"
    if not (d / "summary.json").is_file():
        d.mkdir(parents=True, exist_ok=True)
        doc = json.loads(json.dumps(base))
        doc["seed"] = seed
        doc.setdefault("stages", {}).update(fields)
        (d / "scenario.json").write_text(json.dumps(doc))
        subprocess.run(
            [args.levee, "run", str(d / "scenario.json"), "--out", str(d / "run"), "--threads", "1",
             "--deposits", "off", "--stop-after", "place_structure"],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=open(d / "log.txt", "w"),
        )
        (d / "summary.json").write_bytes((d / "run" / "summary.json").read_bytes())
    s = json.loads((d / "summary.json").read_text())
    p = s["packing"]
    return {
        "label": label,
        "seed": seed,
        "porosity": p["porosity"],
        "layer0": p["layers"][0]["porosity"],
        "layer4": p["layers"][4]["porosity"],
        "layer7": p["layers"][7]["porosity"],
        "coordination": p["coordination"],
        "rattlers": p["rattler_share"],
        "fabric_zz": p["fabric_zz"],
        "fabric_deviator": p["fabric_deviator"],
        "unbalanced": p["unbalanced_ratio"],
        "ground": s["ground_level_m"],
        "seated": s["placement"][0]["base_seated_m"],
        "steps": s["dem_steps"],
        "wall": s["wall_time_s"],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="quick-levee")
    ap.add_argument("--seeds", type=seeds, default=seeds("1-12"))
    ap.add_argument("--stages", action="append", default=[], help="LABEL=JSON of stages fields; repeatable")
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--out", default="/tmp/levee-prep")
    ap.add_argument("--levee", default=str(ROOT / "target" / "release" / "levee"))
    args = ap.parse_args()
    variants = [("default", {})]
    for text in args.stages:
        label, _, fields = text.partition("=")
        variants.append((label, json.loads(fields)))
    base = json.loads(subprocess.run([args.levee, "preset", args.preset], check=True, capture_output=True, text=True).stdout)
    jobs = [(v, s) for v in variants for s in args.seeds]
    with ThreadPoolExecutor(args.parallel) as pool:
        members = list(pool.map(lambda j: member(args, base, *j), jobs))
    print(f"{args.preset}, seeds {args.seeds[0]}-{args.seeds[-1]}, one thread each, up to place_structure\n")
    for label, fields in variants:
        print(f"- {label}: {json.dumps(fields) if fields else 'the default preparation'}")
    print()
    ref = [m for m in members if m["label"] == "default"]
    print("| preparation | quantity | median (IQR) | against the default: Mann-Whitney p, 95 % CI of the median difference |")
    print("|---|---|---|---|")
    for label, _ in variants:
        mine = [m for m in members if m["label"] == label]
        for name, k in KEYS:
            v = [m[k] for m in mine]
            q1, med, q3 = quartiles(v)
            versus = "–"
            if label != "default":
                lo, hi = bootstrap([m[k] for m in ref], v)
                versus = f"p = {mann_whitney([m[k] for m in ref], v):.2f}, [{lo:+.4g}, {hi:+.4g}]"
            p = 0 if k in ("steps",) else 4
            print(f"| {label} | {name} | {fmt(med, p)} ({fmt(q1, p)}–{fmt(q3, p)}) | {versus} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
