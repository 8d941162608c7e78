#!/usr/bin/env bash
# The lockstep soak: plant and controller hovering in lockstep on a `local:` bus for MINUTES of
# wall time (default 10) at full speed, two passive recorders (`amb-can dump`) attached, one of
# them SIGKILLed half-way. Passes when
#   - the surviving recorder saw no gap (--fail-on-loss) and holds every frame the plant says
#     it sent (plant.json bus.tx_frames, counted by the DBC's transmitter of each id),
#   - the killed recorder's bell and ring are gone from the bus directory while the run goes on,
#   - plant and controller ran to the end, and no process or bus directory is left.
# Prints the figures (simulated time, real-time factor, frames, memory of both processes at
# the start and the end). Needs the workspace built (`cargo build --workspace --all-targets`).
#
#   tests/soak.sh [MINUTES] [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${1:-10}
out=${2:-/tmp/amb-soak}
bin=${CARGO_TARGET_DIR:-target}/debug
for b in plant-emulator controller amb-can; do
  [[ -x $bin/$b ]] || { echo "soak: $bin/$b is not built (cargo build --workspace --all-targets)"; exit 2; }
done
python3 -c 'import cantools' 2>/dev/null || { echo "soak: needs cantools (pip install cantools)"; exit 2; }
rm -rf "$out"; mkdir -p "$out"
export XDG_RUNTIME_DIR=$out/xdg
mkdir -p "$XDG_RUNTIME_DIR"; chmod 700 "$XDG_RUNTIME_DIR"
name=soak
busdir=$XDG_RUNTIME_DIR/amb-hil/$name
bus=local:$name
pids=()
cleanup() { for p in "${pids[@]}"; do kill -9 "$p" 2>/dev/null || true; done; }
trap cleanup EXIT
rss() { awk '/VmRSS/ {print $2 / 1024 " MB"}' "/proc/$1/status" 2>/dev/null || echo gone; }
nodes() { ls "$busdir" 2>/dev/null | grep -c '\.bell$' || true; }

"$bin/amb-can" dump "$bus" --fail-on-loss --ready-file "$out/a.ready" > "$out/a.log" 2> "$out/a.err" &
a=$!; pids+=("$a")
"$bin/amb-can" dump "$bus" --ready-file "$out/b.ready" > "$out/b.log" 2> "$out/b.err" &
b=$!; pids+=("$b")
while [[ ! -e $out/a.ready || ! -e $out/b.ready ]]; do sleep 0.05; done
"$bin/controller" --bus "$bus" --bus-spin-us 200 --report "$out/controller.json" > "$out/controller.out" 2> "$out/controller.err" &
c=$!; pids+=("$c")
"$bin/plant-emulator" --bus "$bus" --clock lockstep --report "$out/plant.json" \
  > "$out/plant.out" 2> "$out/plant.err" &
p=$!; pids+=("$p")
sleep 1
"$bin/amb-can" signal "$bus" HOST_MODE Command=1 >/dev/null   # levitate
sleep 1
echo "soak: start   controller $(rss $c), plant $(rss $p), $(nodes) nodes on the bus"
t0=$(date +%s)
half=$(( minutes * 30 ))
sleep "$half"
kill -9 "$b"; wait "$b" 2>/dev/null || true
# The nodes that stay sweep the killed recorder's files (within a few polls).
for _ in $(seq 50); do [[ $(nodes) -le 3 ]] && break; sleep 0.1; done
left=$(nodes)
echo "soak: recorder B SIGKILLed at $half s; nodes on the bus after it: $left (want 3)"
sleep $(( minutes * 60 - half ))
echo "soak: end     controller $(rss $c), plant $(rss $p)"
alive=0; kill -0 "$p" 2>/dev/null && kill -0 "$c" 2>/dev/null && alive=1
kill -INT "$p"; wait "$p" || true
kill -INT "$c"; wait "$c" || true
sleep 0.5
kill -INT "$a"; rc_a=0; wait "$a" || rc_a=$?
wall=$(( $(date +%s) - t0 ))
trap - EXIT
python3 - "$out" "$left" "$alive" "$rc_a" "$wall" "$busdir" <<'EOF'
import json, os, sys, cantools
out, left, alive, rc_a, wall, busdir = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
db = cantools.database.load_file("can-protocol/amb.dbc", strict=False)
sender = {m.frame_id: (m.senders or ["?"])[0] for m in db.messages}
plant_ids = {i for i, s in sender.items() if s.lower().startswith("plant")}
n = {"plant": 0, "other": 0, "comments": 0}
with open(f"{out}/a.log") as f:
    for line in f:
        if line.startswith("#"):
            n["comments"] += 1
            continue
        fid = int(line.split()[2].split("#")[0], 16)
        n["plant" if fid in plant_ids else "other"] += 1
rep = json.load(open(f"{out}/plant.json"))
ctl = json.load(open(f"{out}/controller.json"))
print("soak: controller: " + ", ".join(f"{k} {ctl.get(k)}" for k in
      ["state", "cycles", "sensor_timeouts", "bad_sets", "latency_p99_s", "latency_max_s"]))
sent = rep["bus"]["tx_frames"]
print(f"soak: {rep['sim_time_s']:.1f} s simulated in {rep['wall_time_s']:.1f} s: "
      f"{rep['real_time_factor']:.2f}x real time, {rep['cycles']} periods, end: {rep['end']}")
print(f"soak: recorder A: {n['plant']} plant frames of {sent} sent, {n['other']} others, "
      f"{n['comments']} bus-event lines, exit {rc_a}; plant touchdowns {rep['touchdowns']}")
ok = True
def check(c, what):
    global ok
    print(("  ok   " if c else "  FAIL ") + what)
    ok &= c
check(rc_a == 0 and n["comments"] == 0, "recorder A saw no gap (--fail-on-loss)")
check(n["plant"] == sent, "recorder A holds every frame the plant sent")
check(left == 3, "the killed recorder's files were removed while the run went on")
check(alive == 1, "plant and controller ran to the end")
check(not os.path.exists(busdir), "no bus directory left")
sys.exit(0 if ok else 1)
EOF
