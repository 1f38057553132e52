#!/usr/bin/env bash
# DEM step convergence study on a levee preset: the same scenario at several fractions of the
# stability limit, and at the automatic fraction with several seeds (a granular bed under a
# structure is chaotic, so the spread between seeds is the yardstick for the step's effect).
# Prints one line per run with the outcome; results go to BENCHMARKS.md / REPRODUCTION.md by
# hand.
#
#   bash tests/bench/dt_study.sh                       # quick-levee, 1 thread
#   PRESET=quick-levee FRACTIONS="0.075 0.15 0.3" SEEDS="1 2 3" bash tests/bench/dt_study.sh
#
# Knobs: PRESET (quick-levee), FRACTIONS of the limit ("0.075 0.15 0.3"; 0.15 is levee's
# automatic step), SEEDS run at 0.15 ("1 2 3"), THREADS (1), OUTDIR (/tmp/levee-dt),
# LEVEE (target/release/levee).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
PRESET="${PRESET:-quick-levee}"
FRACTIONS="${FRACTIONS:-0.075 0.15 0.3}"
SEEDS="${SEEDS:-1 2 3}"
THREADS="${THREADS:-1}"
OUTDIR="${OUTDIR:-/tmp/levee-dt}"
LEVEE="${LEVEE:-$ROOT/target/release/levee}"
mkdir -p "$OUTDIR"
"$LEVEE" preset "$PRESET" > "$OUTDIR/base.json"
limit=$("$LEVEE" validate "$OUTDIR/base.json" | sed -n 's/.*stability limit \([0-9.e+-]*\) s.*/\1/p')
echo "preset $PRESET, stability limit $limit s (model)"

# scenario with seed $1 and, unless $2 is empty, a DEM step of $2 × the limit
variant() {
  python3 - "$OUTDIR/base.json" "$1" "$2" "$limit" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
s["seed"] = int(sys.argv[2])
if sys.argv[3]:
    s.setdefault("dem", {})["dt_s"] = float(sys.argv[3]) * float(sys.argv[4])
print(json.dumps(s))
PY
}

run() {
  local name=$1 seed=$2 frac=$3
  variant "$seed" "$frac" > "$OUTDIR/$name.json"
  rm -rf "${OUTDIR:?}/$name"
  "$LEVEE" run "$OUTDIR/$name.json" --out "$OUTDIR/$name" --threads "$THREADS" >/dev/null 2>&1
  python3 - "$OUTDIR/$name/summary.json" "$name" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
f = lambda k: "–" if s.get(k) is None else f"{s[k]:.3g}"
print(f"{sys.argv[2]:14s} dt={s['dem_dt_s']:.3e} first_settlement_head_m={f('first_settlement_head_m')} "
      f"failure_head_m={f('failure_head_m')} initial_critical_gradient_toe={f('initial_critical_gradient_toe')} "
      f"safety_factor_at_first_settlement={f('safety_factor_at_first_settlement')} "
      f"min_safety_factor={f('min_safety_factor')} final_settlement_m={f('final_settlement_m')} "
      f"final_tilt_deg={f('final_tilt_deg')} wall_s={s['wall_time_s']:.1f}")
PY
}

for f in $FRACTIONS; do
  if [ "$f" = 0.15 ]; then run "dt$f" 1 ""; else run "dt$f" 1 "$f"; fi   # 0.15: the automatic step itself
done
for s in $SEEDS; do
  [ "$s" = 1 ] && continue   # seed 1 at 0.15 is the automatic step's run above
  run "seed$s" "$s" ""
done
