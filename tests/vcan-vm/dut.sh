#!/usr/bin/env bash
# The C controller (examples/c-controller, a foreign DUT written against SocketCAN only) against
# the bench's plant on a kernel vcan0: compiles it here, then inside ONE throwaway VM
# (tests/vcan-vm/run.sh) runs lift-off twice:
#   (a) hil starts it per run:  --dut "$ctl --iface vcan0 --profile {profile} --out {out}"
#   (b) it is already on the bus, as an ECU would be: started in the background first, then
#       hil run --dut external, then stopped (SIGTERM, wait).
# Prints each run's summary; exits non-zero when either run fails.
#
#   tests/vcan-vm/dut.sh [HIL]      HIL: the hil binary (default /var/tmp/amb-hil-target/debug/hil,
#                                   else cargo metadata's target directory; nothing is built)
set -euo pipefail
cd "$(dirname "$0")/../.."

hil=${1:-}
if [[ -z $hil ]]; then
  hil=/var/tmp/amb-hil-target/debug/hil
  if [[ ! -x $hil ]] && command -v cargo >/dev/null; then
    target=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
    hil=$target/debug/hil
  fi
fi
[[ -x $hil ]] || { echo "dut.sh: $hil: no hil binary (build the workspace first)" >&2; exit 1; }
hil=$(realpath "$hil")
for b in plant-emulator; do
  [[ -x $(dirname "$hil")/$b ]] || { echo "dut.sh: $(dirname "$hil")/$b missing" >&2; exit 1; }
done

# Scratch on the host (the VM sees this filesystem read-only; its own TMPDIR is a tmpfs).
scratch=$(mktemp -d "${TMPDIR:-/tmp}/c-controller.XXXXXX")
case $scratch in /dev/shm/*) echo "dut.sh: TMPDIR under /dev/shm is not visible in the VM" >&2; exit 1 ;; esac
trap 'rm -rf "$scratch"' EXIT
ctl=$scratch/controller
gcc -O2 -Wall -Wextra -Werror -o "$ctl" examples/c-controller/controller.c -lm
"$ctl" --selftest >/dev/null || { "$ctl" --selftest; exit 1; }

# The VM's script, in a file: the kernel command line that carries run.sh's command is short.
cat > "$scratch/vm.sh" <<EOF
set -uo pipefail
hil='$hil'
ctl='$ctl'
sc=scenarios/catalog/liftoff.toml
summary() { # the run's result as hil printed it, and the DUT's own lines
  echo "----- \$1: hil exit \$2, \$3 s wall"
  cat "\$TMPDIR/\$1.log"
  [[ -f \$4 ]] && { echo "  DUT stderr:"; sed 's/^/    /' "\$4"; }
  [[ -f \$5 ]] && { echo "  DUT report \$5:"; sed 's/^/    /' "\$5"; }
}

# (a) hil starts the controller for the run.
t0=\$(date +%s)
"\$hil" run "\$sc" --bus socketcan:vcan0 --dut "\$ctl --iface vcan0 --profile {profile} --out {out}" \\
  --out "\$TMPDIR/c-liftoff" > "\$TMPDIR/a.log" 2>&1
rc_a=\$?
t_a=\$(( \$(date +%s) - t0 ))

# (b) the controller is on the bus first, as an ECU; hil only joins it.
t0=\$(date +%s)
"\$ctl" --iface vcan0 2> "\$TMPDIR/ecu.stderr" &
ecu=\$!
"\$hil" run "\$sc" --bus socketcan:vcan0 --dut external --out "\$TMPDIR/c-external" > "\$TMPDIR/b.log" 2>&1
rc_b=\$?
kill -TERM "\$ecu" 2>/dev/null
wait "\$ecu"
rc_ecu=\$?
t_b=\$(( \$(date +%s) - t0 ))

summary a "\$rc_a" "\$t_a" "\$TMPDIR/c-liftoff/controller.stderr.log" "\$TMPDIR/c-liftoff/dut/controller.json"
summary b "\$rc_b" "\$t_b" "\$TMPDIR/ecu.stderr" /nonexistent
echo "----- (b) background controller exited with \$rc_ecu"
echo "DUT_RESULT a=\$rc_a b=\$rc_b ecu=\$rc_ecu"
[[ \$rc_a -eq 0 && \$rc_b -eq 0 && \$rc_ecu -eq 0 ]]
EOF

start=$(date +%s)
set +e
tests/vcan-vm/run.sh bash -c "bash '$scratch/vm.sh'"
rc=$?
set -e
echo "dut.sh: VM run took $(( $(date +%s) - start )) s wall, exit $rc"
exit "$rc"
