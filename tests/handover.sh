#!/usr/bin/env bash
# What a lockstep handover between plant and controller costs on this machine (tests/handover.c:
# a system call, sched_yield alone, a context switch by sched_yield between two processes on
# one core (and between two threads, and with a working set touched each turn), and spinning on
# a shared word across two cores; medians of 5, ns). Lockstep runs
# at the speed of these and of the cores: README, "How fast lockstep runs here". Needs gcc.
#
#   tests/handover.sh
set -euo pipefail
cd "$(dirname "$0")"
command -v gcc >/dev/null || { echo "handover: needs gcc"; exit 2; }
bin=$(mktemp -d)
trap 'rm -rf "$bin"' EXIT
gcc -O2 -Wall -Wextra -Werror -pthread -o "$bin/handover" handover.c
"$bin/handover"
