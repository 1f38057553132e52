#!/usr/bin/env bash
# The DEM on a GPU beside the CPU engine on the same machine (a GPU host with many cores):
# the adapters first (and a stop when none can run the DEM), then the settle benchmark at
# 22k, 100k, 400k and 1.6M grains on the GPU and on the CPU engine with THREADS threads, one
# JSON line each, side by side, the coupled step at el-shamy's size on both, and the CPU
# engine's thread scaling on that step (1 to 16 threads). Usage:
#   bash tests/bench/gpu_device.sh [OUT_DIR] [THREADS] [STEPS]
# OUT_DIR gets adapters.json, one bench_<backend>_<n>.json per run, coupled_gpu_motion.json,
# coupled_gpu_cells.json, coupled_cpu.json and coupled_cpu_t<threads>.json.
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
out="${1:-${OUT:-/tmp/levee-gpu}}"
threads="${2:-$(nproc)}"
steps="${3:-4000}"
mkdir -p "$out"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
bin=target/release/levee
test -x "$bin" || cargo build --release || exit 2
nvidia-smi -L > "$out/nvidia-smi.txt" 2>&1 || true
if ! "$bin" bench adapters --json > "$out/adapters.json" 2> "$out/adapters.err"; then
  echo "no adapter can run the DEM: $(cat "$out/adapters.json") $(tail -3 "$out/adapters.err")"
  exit 1
fi
cat "$out/adapters.json"
for n in 22303 100000 400000 1600000; do
  for backend in gpu cpu; do
    extra=""
    [ "$backend" = cpu ] && extra="--threads $threads"
    timeout 300 "$bin" bench dem --backend "$backend" --particles "$n" --steps "$steps" $extra --json \
      > "$out/bench_${backend}_${n}.json" 2> "$out/bench_${backend}_${n}.err"
    echo "$backend $n: $(python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print('%.3e particle-steps/s, %.4f contacts/grain' % (d['particle_steps_per_s'], d['contacts_per_particle']))" "$out/bench_${backend}_${n}.json" 2>/dev/null || tail -2 "$out/bench_${backend}_${n}.err")"
  done
done
# the coupled step at el-shamy's size (22,303 grains, its 44 x 3 x 8 grid, 20 DEM steps a
# fluid step): the grains on the GPU with the fluid on the CPU, each exchange (the grains'
# motion, or the cells' sums and fields), against the CPU engine
for run in gpu:motion gpu:cells cpu:motion; do
  backend="${run%%:*}"
  exchange="${run##*:}"
  name="coupled_${backend}"
  [ "$backend" = gpu ] && name="coupled_gpu_${exchange}"
  extra="--exchange $exchange"
  [ "$backend" = cpu ] && extra="--threads $threads"
  timeout 300 "$bin" bench coupled --backend "$backend" --fluid-steps 500 $extra --json \
    > "$out/$name.json" 2> "$out/$name.err"
  echo "$name: $(python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print('wall %.2f s, DEM %.2f s, fluid %.2f s, coupling %.2f s, hand-over %.2f s' % (d['wall_s'], d['dem_s'], d['fluid_s'], d['coupling_s'], d['handover_s']))" "$out/$name.json" 2>/dev/null || tail -2 "$out/$name.err")"
done
# the CPU engine's thread scaling on the same coupled step (where the serial parts bind):
# 1, 2, 4, 8 and 16 threads, or up to the machine's cores
for t in 1 2 4 8 16; do
  [ "$t" -gt "$(nproc)" ] && break
  timeout 300 "$bin" bench coupled --backend cpu --fluid-steps 500 --threads "$t" --json \
    > "$out/coupled_cpu_t${t}.json" 2> "$out/coupled_cpu_t${t}.err"
  echo "coupled cpu, $t thread(s): $(python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print('wall %.2f s, DEM %.2f s, fluid %.2f s, coupling %.2f s' % (d['wall_s'], d['dem_s'], d['fluid_s'], d['coupling_s']))" "$out/coupled_cpu_t${t}.json" 2>/dev/null || tail -2 "$out/coupled_cpu_t${t}.err")"
done
