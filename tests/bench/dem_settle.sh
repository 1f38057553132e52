#!/usr/bin/env bash
# Side-by-side DEM settle benchmark: levee against LIGGGHTS (and optionally LAMMPS), same
# initial state, same machine, one run. Results go to BENCHMARKS.md by hand.
#
#   bash tests/bench/dem_settle.sh                 # levee + LIGGGHTS, 1 g and 100 g, 1 and 2 threads
#   REPEATS=1 bash tests/bench/dem_settle.sh
#   SCALING=1 GRAVITIES= bash tests/bench/dem_settle.sh   # only levee at 22k, 100k, 400k particles
#                                                         # (alone, then each in turn with 22k)
#
# Knobs: NSTEPS (20000), REPEATS (3), GRAVITIES ("9.81 981"), THREADS ("1 2"), PEERS
# ("liggghts", the peers under tests/bench/), OUTDIR (/tmp/levee-bench), LEVEE (target/release/levee), SCALING (0),
# SCALING_STEPS (5000), SCALING_GRAVITY (981).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
NSTEPS="${NSTEPS:-20000}"
REPEATS="${REPEATS:-3}"
GRAVITIES="${GRAVITIES-9.81 981}"
THREADS="${THREADS-1 2}"
PEERS="${PEERS-liggghts}"
OUTDIR="${OUTDIR:-/tmp/levee-bench}"
LEVEE="${LEVEE:-$ROOT/target/release/levee}"
SCALING="${SCALING:-0}"
SCALING_STEPS="${SCALING_STEPS:-5000}"
# 100 g: the lattice lands within ~1000 steps, so most of the run is a dense, moving bed
SCALING_GRAVITY="${SCALING_GRAVITY:-981}"

mkdir -p "$OUTDIR"
python3 "$ROOT/tests/bench/gen_settle_init.py" "$OUTDIR" >/dev/null
[ -x "$LEVEE" ] || (cd "$ROOT" && cargo build --release)
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
echo "levee: $("$LEVEE" --version)"

median() { python3 -c "import statistics,sys; print(statistics.median(float(x) for x in sys.argv[1:]))" "$@"; }

for g in $GRAVITIES; do
  for t in $THREADS; do
    rates=()
    for r in $(seq 1 "$REPEATS"); do
      line=$("$LEVEE" bench dem --init "$OUTDIR/settle_init.csv" --steps "$NSTEPS" --threads "$t" --gravity "$g" --json)
      echo "levee g=$g threads=$t run=$r $line"
      rates+=("$(python3 -c "import json,sys; print(json.loads(sys.argv[1])['particle_steps_per_s'])" "$line")")
    done
    echo "SUMMARY levee g=$g threads=$t median_particle_steps_per_s=$(median "${rates[@]}")"
    for peer in $PEERS; do
      out=$(G="$g" NP="$t" NSTEPS="$NSTEPS" REPEATS="$REPEATS" OUTDIR="$OUTDIR/$peer" bash "$ROOT/tests/bench/$peer/run.sh" 2>&1)
      echo "$out" | sed "s/^/$peer g=$g np=$t | /"
      echo "SUMMARY $peer g=$g np=$t $(echo "$out" | grep '^particle_steps_per_s=' | tail -1)"
    done
  done
done

if [ "$SCALING" = 1 ]; then
  for n in 22303 100000 400000; do
    line=$("$LEVEE" bench dem --particles "$n" --steps "$SCALING_STEPS" --gravity "$SCALING_GRAVITY" --threads 1 --json)
    echo "SCALING n=$n $line"
  done
  # the same sizes stepped in turn with 22k in one process, for ratios a drifting host cannot skew
  for n in 100000 400000; do
    line=$("$LEVEE" bench dem --particles 22303 --against "$n" --steps "$SCALING_STEPS" --gravity "$SCALING_GRAVITY" --threads 1 --json)
    echo "SCALING-PAIR n=$n $line"
  done
fi
