#!/usr/bin/env bash
# Real-time jitter side by side with cyclictest: RUNS times, the paper scenario on the real-time
# clock (`hil run --clock realtime`, plant and controller under the normal policy, as `hil run`
# starts them) while `cyclictest -i 250` (the same 250 µs period, the normal policy too) runs
# beside it for as long. Both see the same machine at the same moment, so their figures compare
# where two runs an hour apart would not. Prints per run, in µs: the plant's period jitter (p99,
# max: plant.json), the controller's sensor-in to duty-out latency (p99, max: controller.json),
# cyclictest's wake-up latency (p99 from its histogram, max), and the drive watchdog trips.
# Needs the workspace built (`cargo build --workspace --all-targets`) and cyclictest (Debian:
# rt-tests).
#
#   tests/realtime_vs_cyclictest.sh [RUNS] [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-3}
out=${2:-/tmp/amb-rt-vs-cyclictest}
bin=${CARGO_TARGET_DIR:-target}/debug
[[ -x $bin/hil ]] || { echo "realtime_vs_cyclictest: $bin/hil is not built"; exit 2; }
command -v cyclictest >/dev/null || { echo "realtime_vs_cyclictest: needs cyclictest (apt-get install rt-tests)"; exit 2; }
scenario=scenarios/catalog/paper_compensated.toml
rm -rf "$out"; mkdir -p "$out"
printf '%-4s %12s %12s %12s %12s %14s %14s %9s\n' run plant_p99 plant_max ctl_p99 ctl_max cyclic_p99 cyclic_max trips
for i in $(seq 1 "$runs"); do
  # cyclictest for the scenario's length and the runner's start-up: 10 s, one thread, 250 µs,
  # a histogram to 20 ms in 1 µs bins (its p99 is read from it).
  cyclictest -q -m -i 250 -D 10 -h 20000 > "$out/cyclictest-$i.txt" 2>&1 &
  ct=$!
  "$bin/hil" run "$scenario" --clock realtime --out "$out/run-$i" > "$out/hil-$i.log" 2>&1 || true
  wait "$ct" || true
  python3 - "$out/run-$i" "$out/cyclictest-$i.txt" "$i" <<'EOF'
import json, sys
run, ct, i = sys.argv[1], sys.argv[2], sys.argv[3]
plant = json.load(open(f"{run}/plant.json"))
ctl = json.load(open(f"{run}/controller.json"))
hist, total, mx = {}, 0, None
for line in open(ct):
    if line.startswith("# Max Latencies:"):
        mx = int(line.split()[3])
    if line.startswith("#") or not line.strip():
        continue
    parts = line.split()
    if len(parts) >= 2 and parts[0].isdigit():
        n = int(parts[1])
        hist[int(parts[0])] = n
        total += n
# Overflows beyond the histogram count above its top (cyclictest's "# Histogram Overflows").
over = 0
for line in open(ct):
    if line.startswith("# Histogram Overflows:"):
        over = int(line.split()[3])
total += over
acc, p99 = 0, None
for us in sorted(hist):
    acc += hist[us]
    if p99 is None and acc >= 0.99 * total:
        p99 = us
us = lambda s: f"{s * 1e6:.0f}"
print(f"{i:<4} {us(plant['jitter_p99_s']):>12} {us(plant['jitter_max_s']):>12} "
      f"{us(ctl['latency_p99_s']):>12} {us(ctl['latency_max_s']):>12} "
      f"{p99 if p99 is not None else '>20000':>14} {mx if mx is not None else '?':>14} "
      f"{plant['watchdog_trips']:>9}")
EOF
done
