#!/usr/bin/env python3
"""Compare a regenerated validation report with the committed one.

The report comes from lockstep runs, which are repeatable, except for what the recorder
stamps: a frame that reaches the recorder on a period boundary can be stamped with either
period (README, "Repeatability"), which moves a windowed figure by at most one unit in its
last printed digit. Everything else must be identical: the same lines, the same words, the
same numbers. Exits 1 and prints every other difference.

usage: report_diff.py COMMITTED REGENERATED
"""

import re
import sys

NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


def last_digit_unit(text):
    """One unit in the last printed digit of a number as written (1 for '12', 0.01 for '1.04')."""
    return 10.0 ** -len(text.split(".")[1]) if "." in text else 1.0


def same_but_last_digit(a, b):
    """Lines equal except for numbers that differ by at most one unit in their last digit."""
    if NUMBER.sub("#", a) != NUMBER.sub("#", b):
        return False
    for x, y in zip(NUMBER.findall(a), NUMBER.findall(b)):
        if x == y:
            continue
        unit = max(last_digit_unit(x), last_digit_unit(y))
        if last_digit_unit(x) != last_digit_unit(y) or abs(float(x) - float(y)) > unit * 1.0001:
            return False
    return True


def main():
    if len(sys.argv) != 3:
        print(__doc__.strip().splitlines()[-1], file=sys.stderr)
        return 2
    old = open(sys.argv[1], encoding="utf-8").read().splitlines()
    new = open(sys.argv[2], encoding="utf-8").read().splitlines()
    bad = []
    if len(old) != len(new):
        bad.append(f"{len(old)} lines committed, {len(new)} regenerated")
    flips = 0
    for k, (a, b) in enumerate(zip(old, new), start=1):
        if a == b:
            continue
        if same_but_last_digit(a, b):
            flips += 1
            continue
        bad.append(f"line {k}:\n  - {a}\n  + {b}")
    if bad:
        print(f"{sys.argv[1]} is stale against {sys.argv[2]} (regenerate it: hil report):")
        for b in bad[:20]:
            print(b)
        if len(bad) > 20:
            print(f"... and {len(bad) - 20} more")
        return 1
    print(f"report matches ({flips} lines differ only by one unit in a last digit)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
