"""Cross-check amb.dbc with cantools (a DBC implementation nobody here wrote).

usage: check.py DBC decode IN.json      frames from our encoder: cantools must decode them to
                                        our physical values (within half an LSB)
       check.py DBC encode OUT.json     cantools encodes values for every message; we decode
Loading must produce no warnings (strict mode, warnings are errors).
"""
import json
import random
import sys
import warnings

warnings.simplefilter("error")
import cantools  # noqa: E402


def load(path):
    db = cantools.database.load_file(path, strict=True)
    return db


def main():
    dbc, mode, path = sys.argv[1:4]
    db = load(dbc)
    if mode == "decode":
        cases = json.load(open(path))
        bad = 0
        for c in cases:
            m = db.get_message_by_name(c["message"])
            data = bytes.fromhex(c["hex"])
            got = m.decode(data, decode_choices=False, scaling=True, allow_truncated=False)
            for s in m.signals:
                want = c["values"][s.name]
                tol = abs(s.scale) * 0.5 * (1 + 1e-9) + abs(want) * 1e-13 if not s.is_float else abs(want) * 1e-6
                if abs(got[s.name] - want) > tol:
                    print(f"{m.name}.{s.name}: ours {want}, cantools {got[s.name]}")
                    bad += 1
            if m.is_fd != c["fd"] or m.frame_id != c["id"] or m.length != len(data):
                print(f"{m.name}: id/format/length differ")
                bad += 1
        print(f"decoded {len(cases)} frames, {bad} mismatches")
        sys.exit(1 if bad else 0)
    elif mode == "encode":
        rng = random.Random(1234)
        out = []
        for m in db.messages:
            for _ in range(20):
                vals = {}
                for s in m.signals:
                    lo, hi = s.minimum, s.maximum
                    if s.is_float:
                        v = rng.uniform(-1e6, 1e6)
                    else:
                        raw_lo = (lo - s.offset) / s.scale
                        raw_hi = (hi - s.offset) / s.scale
                        raw = rng.randint(int(round(min(raw_lo, raw_hi))), int(round(max(raw_lo, raw_hi))))
                        v = raw * s.scale + s.offset
                        v = min(max(v, lo), hi)
                    vals[s.name] = v
                data = m.encode(vals, scaling=True, strict=True)
                out.append({"message": m.name, "id": m.frame_id, "fd": m.is_fd, "hex": data.hex(), "values": vals})
        json.dump(out, open(path, "w"))
        print(f"encoded {len(out)} frames of {len(db.messages)} messages")
    else:
        sys.exit("mode must be decode or encode")


if __name__ == "__main__":
    main()
