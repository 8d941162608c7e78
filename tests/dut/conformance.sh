#!/usr/bin/env bash
# Conformance tables of the two foreign controllers of examples/ over the whole catalog, each
# beside the built-in controller's run of it (`hil run --all --out out/catalog`, made before):
# out/dut-python/ and out/dut-c/ hold conformance.md and conformance.csv. Fails when a table
# misses a check of a scenario file (counted here with Python's own TOML reader), when a
# controller fails the lift-off, hover and fault scenarios a hover controller must pass, or
# when the run itself fails (a controller that never answered: exit 3).
#
#   tests/dut/conformance.sh [REFERENCE]     REFERENCE: the built-in run (default out/catalog)
set -euo pipefail
cd "$(dirname "$0")/../.."
ref=${1:-out/catalog}
[[ -d $ref ]] || { echo "conformance: no reference run $ref (hil run --all --out $ref)" >&2; exit 1; }
target=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
hil="$target/debug/hil"
[[ -x $hil ]] || { echo "conformance: $hil not built" >&2; exit 1; }
mkdir -p out
ctl=$(realpath out)/c-controller
gcc -O2 -Wall -Wextra -Werror -o "$ctl" examples/c-controller/controller.c -lm -ldl

run() { # NAME DUT
  local t0=$SECONDS
  "$hil" run --all --dut "$2" --reference "$ref" --out "out/dut-$1" --allow-failures > "out/dut-$1.log"
  echo "conformance: $1: $(grep -m1 'checks in' "out/dut-$1/conformance.md") ($((SECONDS - t0)) s)"
}
run python "python3 examples/python-controller/controller.py --bus {bus} --profile {profile} --clock {clock} --out {out}"
run c "$ctl --bus {bus} --profile {profile} --clock {clock} --out {out}"

python3 - "$ref" <<'PY'
import csv, sys, tomllib
from pathlib import Path
catalog = sorted(Path("scenarios/catalog").glob("*.toml"))
# Scenarios a hover controller must pass: lift-off, hover, and the faults it rides through or
# lands on (tracking, cutting and the built-in's own reports are not its part).
must = ["liftoff", "hover_load_step", "fault_loss_burst", "fault_stale", "fault_duplicate",
        "fault_corrupt_crc", "fault_loss_random", "fault_extra_latency", "fault_latency_jitter",
        "fault_sensor_stuck", "fault_sensor_dead", "fault_bridge_failure", "fault_coil_open",
        "timing_fd", "timing_classic"]
bad = 0
for dut in ["python", "c"]:
    rows = list(csv.DictReader(open(f"out/dut-{dut}/conformance.csv")))
    for f in catalog:
        doc = tomllib.load(open(f, "rb"))
        name = doc.get("name", f.stem)
        want = 1 + len(doc.get("check", []))   # the run itself and each [[check]]
        got = [r for r in rows if r["scenario"] == name]
        if len(got) != want:
            print(f"conformance {dut}: {name}: {len(got)} rows, the file has {want} checks")
            bad += 1
        missing = [r for r in got if r["dut_verdict"] not in ("PASS", "FAIL", "N/A", "ROW", "NOTE")]
        if missing:
            print(f"conformance {dut}: {name}: rows without a verdict: {missing}")
            bad += 1
        if name in must and any(r["dut_verdict"] == "FAIL" for r in got):
            print(f"conformance {dut}: {name} fails: "
                  + "; ".join(f'{r["check"]} = {r["dut_value"]}' for r in got if r["dut_verdict"] == "FAIL"))
            bad += 1
sys.exit(1 if bad else 0)
PY
echo "conformance: tables in out/dut-python/ and out/dut-c/"
