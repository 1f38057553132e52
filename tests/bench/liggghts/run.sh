#!/usr/bin/env bash
# The settle benchmark in LIGGGHTS 3.8 (Debian's `liggghts`, installed when missing), for the
# side-by-side runs of tests/bench/dem_settle.sh.
#
#   G=981 NP=2 REPEATS=3 bash tests/bench/liggghts/run.sh
#
# Knobs: G (9.81), NSTEPS (20000), NP MPI ranks (1: no mpirun), REPEATS (3), SKIN (0.001),
# OUTDIR (/tmp/levee-bench/liggghts). One line per repetition, then
# `particle_steps_per_s=<median>`: particles x steps over LIGGGHTS' "Loop time" (set-up and
# reading excluded, as levee's rate).
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
G="${G:-9.81}"
NSTEPS="${NSTEPS:-20000}"
NP="${NP:-1}"
REPEATS="${REPEATS:-3}"
SKIN="${SKIN:-0.001}"
OUTDIR="${OUTDIR:-/tmp/levee-bench/liggghts}"

missing=()
command -v liggghts >/dev/null 2>&1 || missing+=(liggghts)
[ -x /usr/bin/time ] || missing+=(time)
if [ "$NP" -gt 1 ] && ! command -v mpirun >/dev/null 2>&1; then missing+=(openmpi-bin); fi
if [ "${#missing[@]}" -gt 0 ]; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  # the package only recommends ParaView (about 1.4 GB)
  apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

mkdir -p "$OUTDIR"
python3 "$HERE/../gen_settle_init.py" "$OUTDIR" >/dev/null
launch=()
[ "$NP" -gt 1 ] && launch=(mpirun -np "$NP" --allow-run-as-root --oversubscribe --bind-to core)

echo "config: G=$G NSTEPS=$NSTEPS NP=$NP REPEATS=$REPEATS SKIN=$SKIN"
rates=()
for r in $(seq 1 "$REPEATS"); do
  log="$OUTDIR/g${G}_np${NP}_s${NSTEPS}_r$r.log"
  ( cd "$OUTDIR" && /usr/bin/time -v "${launch[@]}" liggghts -in "$HERE/in.settle" \
      -var g "$G" -var nsteps "$NSTEPS" -var skin "$SKIN" -var data "$OUTDIR/settle_init.data" \
      -log none -nocite ) >"$log" 2>"$log.time"
  # "Loop time of T on P procs for S steps with N atoms"
  read -r loop atoms < <(sed -n 's/^Loop time of \([0-9.eE+-]*\) on .* steps with \([0-9]*\) atoms.*/\1 \2/p' "$log" | tail -1)
  last=$(awk '/^ *Step/ {getline; while ($1 ~ /^[0-9]+$/) {l=$0; if ((getline) <= 0) break}} END {print l}' "$log")
  rate=$(python3 -c "print(f'{$atoms * $NSTEPS / $loop:.1f}')")
  rates+=("$rate")
  echo "run $r: N=$atoms loop_s=$loop pps=$rate last_thermo[step atoms ke contacts top cpu]=$last"
done
python3 - "${rates[@]}" <<'PY'
import statistics, sys
v = [float(x) for x in sys.argv[1:]]
print(f"summary: n={len(v)} median={statistics.median(v):.1f} min={min(v):.1f} max={max(v):.1f}")
print(f"particle_steps_per_s={statistics.median(v):.1f}")
PY
