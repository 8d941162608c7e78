#!/usr/bin/env bash
# The SocketCAN suite on a real kernel vcan0: builds the vcan tests here, runs them inside
# the throwaway VM (tests/vcan-vm/run.sh) where a missing vcan0 is a failure, never a skip.
# On a host that already has vcan0, runs them directly instead.
set -euo pipefail
cd "$(dirname "$0")/../.."
# The workspace's own test build (the README's test command made it): same features, no rebuild.
bin=$(cargo test --workspace --all-targets --no-run --message-format=json 2>/dev/null | python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == "vcan":
        print(m["executable"])')
[[ -x $bin ]] || { echo "vcan suite: test binary not built" >&2; exit 1; }
if [[ -e /sys/class/net/vcan0 ]]; then
  echo "vcan suite: vcan0 present on this host, running directly"
  AMB_REQUIRE_VCAN=1 "$bin" --test-threads=1
else
  echo "vcan suite: no vcan0 here (kernel without CAN): running inside the VM"
  tests/vcan-vm/run.sh env AMB_REQUIRE_VCAN=1 "$bin" --test-threads=1
fi

# The compensated paper scenario over real SocketCAN: hil, controller and plant-emulator as
# separate processes on the kernel's vcan0, all of its checks must pass.
target=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
cargo build -q --workspace --all-targets   # the test command's build: nothing to do
hil="$target/debug/hil"
[[ -x $hil ]] || { echo "vcan suite: $hil not built" >&2; exit 1; }
if [[ -e /sys/class/net/vcan0 ]]; then
  "$hil" run scenarios/catalog/paper_compensated.toml --bus socketcan:vcan0 --out "${TMPDIR:-/tmp}/hil-vcan"
else
  tests/vcan-vm/run.sh bash -c "$hil run scenarios/catalog/paper_compensated.toml --bus socketcan:vcan0 --out \$TMPDIR/hil-vcan"
fi

# A foreign controller on the kernel's vcan0: the C controller of examples/c-controller (the
# SocketCAN API only), started by hil for a lockstep lift-off and once as an ECU already on
# the bus (--dut external).
tests/vcan-vm/dut.sh "$hil"
