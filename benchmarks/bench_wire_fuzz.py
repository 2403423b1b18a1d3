"""Fuzz the wire decoder with 200,000 mutated frames (10,000 per message type by default) and
print, per type, how many raised WireError, how many decoded, and the count of any other
exception (target 0), of invalid messages that decoded (target 0) and of decoded messages
with a value out of the spec's ranges (target 0; tests/wire_fuzz.py ``out_of_range``).

    .venv/bin/python benchmarks/bench_wire_fuzz.py [--frames 200000] [--seed 2026]

The mutations are those of tests/wire_fuzz.py (the default suite runs 2,000 per type, seed 0;
`-m slow`, which .ci/run includes, 10,000 per type).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the shared fuzzer (tests/wire_fuzz.py)

import wire_fuzz  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200_000, help="total frames, split evenly over the message types")
    ap.add_argument("--seed", type=int, default=2026)
    args = ap.parse_args()
    n_types = len(wire_fuzz.examples())
    per_type = -(-args.frames // n_types)
    t0 = time.perf_counter()
    stats = wire_fuzz.run(per_type, args.seed)
    seconds = time.perf_counter() - t0
    print(f"{'message type':22s} {'frames':>7s} {'WireError':>9s} {'decoded':>7s} {'other exc':>9s} {'invalid ok':>10s} "
          f"{'out of range':>12s}")
    for name, st in stats.items():
        print(f"{name:22s} {st.frames:7d} {st.wire_errors:9d} {st.accepted:7d} {sum(st.other.values()):9d} "
              f"{sum(st.invalid_accepted.values()):10d} {sum(st.out_of_range.values()):12d}  {dict(st.other) or ''}")
    total = sum(st.frames for st in stats.values())
    other = sum(sum(st.other.values()) for st in stats.values())
    invalid = sum(sum(st.invalid_accepted.values()) for st in stats.values())
    ranges = sum(sum(st.out_of_range.values()) for st in stats.values())
    print(f"total: {total} frames in {seconds:.1f} s, non-WireError exceptions: {other}, "
          f"invalid messages accepted: {invalid}, out of range: {ranges} (seed {args.seed})")
    return 0 if other == 0 and invalid == 0 and ranges == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
