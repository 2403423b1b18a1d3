"""Check that runs scored the same frames as docs/experiments/yardstick_round3/: every figure of
the recalibrated TaskNet, the TaskNet at 0.75 and the shipped adapter identical (they are
deterministic on one thread, so equal figures mean equal frames, proposals and splits).

    .venv/bin/python docs/experiments/yardstick_ceiling/same_frames.py runs/ceiling_e1 runs/ceiling_e2 ...
"""
import json
import sys

r = json.load(open("docs/experiments/yardstick_round3/yardstick.json"))["environments"]
for f in sys.argv[1:]:
    d = json.load(open(f + "/yardstick.json"))["environments"]
    for e, ms in d.items():
        for m in ("recalibrated", "tasknet_075", "anchored_image"):
            a, b = ms[m], r[e][m]
            keys = [k for k in b if isinstance(b[k], (int, float)) and k != "seconds"]
            diff = [k for k in keys if a.get(k) != b[k] and not (a.get(k) != a.get(k) and b[k] != b[k])]  # NaN == NaN here
            print(f"{e} {m}: {len(keys) - len(diff)} of {len(keys)} figures identical" + (f", differ: {diff}" if diff else "")
                  + f"; curve identical: {a['curve'] == b['curve']}")
