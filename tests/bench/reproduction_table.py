#!/usr/bin/env python3
"""The figures REPRODUCTION.md puts beside the paper's, read from a run's outputs.

    python3 tests/bench/reproduction_table.py DIR [HEAD]

DIR is a `levee run` output folder of the el-shamy preset (summary.json and probes.csv; a
run still going is read as far as its probe table goes). Heads are H, the upstream level minus
the tailwater level (the paper's axis); summary.json's heads are upstream levels above the
ground, so this script reads H from the probe table at the same time instead.

It prints the paper's quantities, the state at the paper's heads (2.6, 4.0 and 4.1 m), and the
largest change of each probe from one sample to the next during the rise (a step of the grid
shows there as one jump far above the others). With HEAD, the same
again for the samples below that head difference only (before a failure, say), each change
with the grains' kinetic energy at its sample (a slip of the structure shows there).
"""

import csv
import json
import math
import sys
from pathlib import Path

PAPER_HEADS = [1.0, 2.6, 4.0, 4.1]
COLUMNS = [
    "uplift_kn_per_m",
    "toe_porosity",
    "critical_gradient_toe",
    "exit_gradient_toe",
    "safety_factor",
    "settlement_m",
    "horizontal_displacement_m",
    "tilt_deg",
]


def rows_of(path: Path) -> list[dict]:
    out = []
    with path.open() as f:
        reader = csv.DictReader(f)
        last = reader.fieldnames[-1] if reader.fieldnames else None
        for r in reader:
            # a run still writing may end in a partial line
            if last is None or r.get(last) is None:
                continue
            out.append(r)
    return out


def num(r: dict, k: str) -> float:
    v = r.get(k, "")
    return float(v) if v not in ("", None) else math.nan


def at_head(rise: list[dict], h: float) -> dict | None:
    for r in rise:
        if num(r, "head_difference_m") >= h:
            return r
    return None


def line(r: dict) -> str:
    return (
        f"t = {num(r, 'time_s'):.0f} s, H = {num(r, 'head_difference_m'):.3f} m: "
        f"settlement {num(r, 'settlement_m'):.3f} m, tilt {num(r, 'tilt_deg'):.2f}°, "
        f"downstream {num(r, 'horizontal_displacement_m'):.3f} m, "
        f"uplift {num(r, 'uplift_kn_per_m'):.1f} kN/m, toe porosity {num(r, 'toe_porosity'):.3f}, "
        f"i_c {num(r, 'critical_gradient_toe'):.3f}, exit gradient {num(r, 'exit_gradient_toe'):.3f}, "
        f"FS {num(r, 'safety_factor'):.2f}"
    )


def main() -> None:
    d = Path(sys.argv[1])
    rows = rows_of(d / "probes.csv")
    rise = [r for r in rows if r["stage"] == "rise"]
    if not rise:
        sys.exit(f"{d}: no rise samples yet")
    tail = num(rise[0], "upstream_level_m") - num(rise[0], "head_difference_m")
    s = json.loads((d / "summary.json").read_text()) if (d / "summary.json").exists() else {}
    print(f"rise samples: {len(rise)}, last at t = {num(rise[-1], 'time_s'):.0f} s prototype")
    print(f"tailwater level {tail:.3f} m (z above the floor)")
    ground = num(rise[0], "upstream_level_m") - num(rise[0], "head_m")
    print(f"ground {ground:.3f} m (z above the floor): the tailwater {tail - ground:.3f} m above it")
    if "highest_ground_m" in rise[0]:
        hg = max(rise, key=lambda r: num(r, "highest_ground_m"))
        print(
            f"highest ground beside the structure: {num(rise[0], 'highest_ground_m'):.3f} m at the "
            f"start of the rise, {num(hg, 'highest_ground_m'):.3f} m at most (H = "
            f"{num(hg, 'head_difference_m'):.3f} m), {num(rise[-1], 'highest_ground_m'):.3f} m at "
            f"the end; grains outside the grid at most "
            f"{max(int(num(r, 'grains_outside_grid')) for r in rise)}"
        )

    first = next((r for r in rise if num(r, "settlement_m") >= 0.05), None)
    print("first significant settlement (0.05 m):", line(first) if first else "not reached")
    fail = next(
        (r for r in rise if num(r, "settlement_m") >= 0.5 or abs(num(r, "tilt_deg")) >= 5.0),
        None,
    )
    print("complete failure (0.5 m or 5°):", line(fail) if fail else "not reached")
    print("initial critical gradient at the toe:", f"{num(rise[0], 'critical_gradient_toe'):.3f}")
    fs = [(num(r, "safety_factor"), r) for r in rise if math.isfinite(num(r, "safety_factor"))]
    low = min(fs, key=lambda x: x[0])
    print("smallest safety factor of the rise:", line(low[1]))
    before = [x for x in fs if num(x[1], "head_difference_m") <= 4.1]
    if before:
        lb = min(before, key=lambda x: x[0])
        print("smallest safety factor up to H = 4.1 m:", line(lb[1]))
    for h in PAPER_HEADS:
        r = at_head(rise, h)
        print(f"at H = {h} m:", line(r) if r else "not reached")
    print("last sample:", line(rise[-1]))
    if s:
        # its scalar fields (DESIGN §3.1 and the run's counts)
        print("summary.json:", {k: v for k, v in s.items() if not isinstance(v, (list, dict))})
        for p in s.get("placement", []):
            print("  placement:", p)
        for st in s.get("stages", []):
            print(f"  stage {st['stage']}: {st.get('wall_s', st)}")

    print("largest change from one rise sample to the next:")
    changes(rise)
    if len(sys.argv) > 2:
        h = float(sys.argv[2])
        print(f"the same below H = {h} m:")
        changes([r for r in rise if num(r, "head_difference_m") < h])


def changes(rise: list[dict]) -> None:
    for k in COLUMNS:
        steps = [
            (abs(num(b, k) - num(a, k)), b)
            for a, b in zip(rise, rise[1:])
            if math.isfinite(num(a, k)) and math.isfinite(num(b, k))
        ]
        if len(steps) < 2:
            continue
        steps.sort(key=lambda x: -x[0])
        med = sorted(x[0] for x in steps)[len(steps) // 2]
        big, r = steps[0]
        print(
            f"  {k}: {big:.4g} at H = {num(r, 'head_difference_m'):.3f} m "
            f"(kinetic energy {num(r, 'kinetic_energy_j'):.2g} J; "
            f"second {steps[1][0]:.4g}, median {med:.3g})"
        )


if __name__ == "__main__":
    main()
