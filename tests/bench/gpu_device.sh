#!/usr/bin/env bash
# The DEM on a GPU beside the CPU engine on the same machine (a GPU host with many cores):
# the adapters first (and a stop when none can run the DEM), then the settle benchmark on the
# GPU and on the CPU engine with THREADS threads, one JSON line each, side by side, the
# coupled step at el-shamy's size on both, and the CPU engine's thread scaling on that step
# (1 to 16 threads). Usage:
#   bash tests/bench/gpu_device.sh [OUT_DIR] [THREADS] [STEPS] [FLUID_STEPS]
# OUT_DIR gets adapters.json, one bench_<backend>_<n>.json per run, coupled_gpu_motion.json,
# coupled_gpu_cells.json, coupled_cpu.json, coupled_cpu_t<threads>.json, the el-shamy
# stretch's runs (es_gpu/ and es_cpu/, their summaries and logs) and ratios.txt (the GPU's
# rate over the CPU's for every pair that finished).
#
# The el-shamy stretch is the preset with its rise cut at H = 1.2 m (0.2 s of the rise's
# 4.9 s model time, as BENCHMARKS.md's stretch on two cores): run whole on the GPU with the
# exchange the coupled step found cheaper, then its seepage and stretch on the CPU engine
# from the device's prepared deposit (`--from`), so both wet stages start from the same
# grains. LEVEE_BENCH_SCENARIO runs another scenario in its place (a dry run of the script).
#
# The whole script keeps to LEVEE_BENCH_BUDGET_S seconds (600 unless set): each run gets what
# is left of it, at most 300 s, and the runs go in the order of what they answer (the 22k
# and 400k ratios, the coupled step, the el-shamy stretch, then 100k, 1.6M and the thread
# scaling), so a short lease still measures the targets first.
#
# On a lent host without a Rust toolchain, build here and send the binary stripped (its line
# tables make it too large to carry): `strip -o target/device/levee target/release/levee`,
# then run this script there with LEVEE_BIN=target/device/levee.
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
out="${1:-${OUT:-/tmp/levee-gpu}}"
threads="${2:-$(nproc)}"
steps="${3:-4000}"
fluid_steps="${4:-500}"
budget="${LEVEE_BENCH_BUDGET_S:-600}"
deadline=$((SECONDS + budget))
mkdir -p "$out"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
bin="${LEVEE_BIN:-target/release/levee}"
test -x "$bin" || cargo build --release || exit 2

# run NAME CMD...: CMD with what is left of the budget (at most 300 s), its stdout into
# NAME.json (NAME.log for a NAME ending in .log) and its stderr into NAME.err; refuses to
# start with under 10 s left
run() {
  local name="$1"
  shift
  local stdout="$out/$name.json"
  case "$name" in *.log) stdout="$out/$name"; name="${name%.log}" ;; esac
  local left=$((deadline - SECONDS))
  if [ "$left" -lt 10 ]; then
    echo "$name: skipped, the budget of $budget s is spent"
    return 1
  fi
  [ "$left" -gt 300 ] && left=300
  timeout "$left" "$@" > "$stdout" 2> "$out/$name.err"
  local rc=$?
  [ "$rc" -eq 124 ] && echo "$name: stopped after $left s"
  return "$rc"
}

show() {
  python3 - "$out/$1.json" "$2" <<'PY' 2>/dev/null || tail -2 "$out/$1.err"
import json, sys
d = json.load(open(sys.argv[1]))
print(sys.argv[2] % d)
PY
}

dem_pair() {
  local n="$1"
  for backend in gpu cpu; do
    local extra=()
    [ "$backend" = cpu ] && extra=(--threads "$threads")
    run "bench_${backend}_${n}" "$bin" bench dem --backend "$backend" --particles "$n" \
      --steps "$steps" "${extra[@]}" --json
    echo "$backend $n: $(show "bench_${backend}_${n}" '%(particle_steps_per_s).3e particle-steps/s, %(contacts_per_particle).4f contacts/grain, %(wall_s).2f s')"
  done
}

# the coupled step at el-shamy's size (22,303 grains, its 44 x 3 x 8 grid, 20 DEM steps a
# fluid step): the grains on the GPU with the fluid on the CPU, each exchange (the grains'
# motion, or the cells' sums and fields), against the CPU engine
coupled() {
  local backend="$1" exchange="$2" name="$3"
  shift 3
  run "$name" "$bin" bench coupled --backend "$backend" --exchange "$exchange" \
    --fluid-steps "$fluid_steps" "$@" --json
  echo "$name: $(show "$name" 'wall %(wall_s).2f s, DEM %(dem_s).2f s, fluid %(fluid_s).2f s, coupling %(coupling_s).2f s, hand-over %(handover_s).2f s')"
}

nvidia-smi -L > "$out/nvidia-smi.txt" 2>&1 || true
if ! "$bin" bench adapters --json > "$out/adapters.json" 2> "$out/adapters.err"; then
  echo "no adapter can run the DEM: $(cat "$out/adapters.json") $(tail -3 "$out/adapters.err")"
  exit 1
fi
cat "$out/adapters.json"
dem_pair 22303
dem_pair 400000
coupled gpu motion coupled_gpu_motion
coupled cpu motion coupled_cpu --threads "$threads"
coupled gpu cells coupled_gpu_cells

# the el-shamy stretch, on the GPU from nothing, then on the CPU from the device's deposit
es="$out/es-stretch.json"
if [ -n "${LEVEE_BENCH_SCENARIO:-}" ]; then
  cp "$LEVEE_BENCH_SCENARIO" "$es"
else
  "$bin" preset el-shamy | python3 -c '
import json, sys
d = json.load(sys.stdin)
w = d["water_levels"]
w["upstream"]["max_m"] = w["downstream"]["initial_m"] + 1.2
json.dump(d, sys.stdout, indent=1)' > "$es"
fi
exchange=$(python3 - "$out" <<'PY'
import json, os, sys
walls = {}
for ex in ("motion", "cells"):
    try:
        walls[ex] = json.load(open(os.path.join(sys.argv[1], f"coupled_gpu_{ex}.json")))["wall_s"]
    except (OSError, ValueError, KeyError):
        pass
print(min(walls, key=walls.get) if walls else "motion")
PY
)
run es_gpu.log "$bin" run "$es" --backend gpu --gpu-exchange "$exchange" --out "$out/es_gpu" \
  --threads "$threads" --deposits off
echo "es_gpu ($exchange): $(show es_gpu/summary 'wall %(wall_time_s).1f s, %(dem_steps)d DEM steps')"
if [ -f "$out/es_gpu/checkpoints/place_structure.ckpt" ]; then
  run es_cpu.log "$bin" run "$es" --from "$out/es_gpu/checkpoints/place_structure.ckpt" \
    --out "$out/es_cpu" --threads "$threads" --deposits off
  echo "es_cpu: $(show es_cpu/summary 'finished (its wet stages against the GPU in ratios.txt)')"
fi

dem_pair 100000
dem_pair 1600000
# the CPU engine's thread scaling on the same coupled step (where the serial parts bind):
# 1, 2, 4, 8 and 16 threads, or up to the machine's cores
for t in 1 2 4 8 16; do
  [ "$t" -gt "$(nproc)" ] && break
  coupled cpu motion "coupled_cpu_t${t}" --threads "$t"
done

python3 - "$out" <<'PY' | tee "$out/ratios.txt"
import json, os, sys
out = sys.argv[1]
def load(name):
    try:
        return json.load(open(os.path.join(out, name + ".json")))
    except (OSError, ValueError):
        return None
for n in (22303, 100000, 400000, 1600000):
    g, c = load(f"bench_gpu_{n}"), load(f"bench_cpu_{n}")
    if g and c:
        print(f"settle {n}: GPU / CPU ({c['threads']} threads) = "
              f"{g['particle_steps_per_s'] / c['particle_steps_per_s']:.2f}")
c = load("coupled_cpu")
for ex in ("motion", "cells"):
    g = load(f"coupled_gpu_{ex}")
    if g and c:
        print(f"coupled, {ex}: CPU wall / GPU wall = {c['wall_s'] / g['wall_s']:.2f}")
# the el-shamy stretch: every stage's wall on both, the wet stages' ratio
g, c = load("es_gpu/summary"), load("es_cpu/summary")
if g:
    walls = {s["stage"]: s["wall_s"] for s in g["stages"]}
    print("el-shamy stretch on the GPU: " + ", ".join(f"{k} {v:.1f} s" for k, v in walls.items())
          + f"; {g['dem_steps']} DEM steps, {g['wall_time_s']:.1f} s")
    if c:
        cw = {s["stage"]: s["wall_s"] for s in c["stages"]}
        wet = [k for k in cw if k in walls and k not in ("settle_1g", "settle_ng", "place_structure")]
        print("el-shamy stretch on the CPU from the same deposit: "
              + ", ".join(f"{k} {cw[k]:.1f} s" for k in wet)
              + f"; wet stages CPU / GPU = {sum(cw[k] for k in wet) / sum(walls[k] for k in wet):.2f}")
PY
