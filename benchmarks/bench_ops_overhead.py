"""What observability costs per frame: wire encode + decode of a k=100 ProposalsReply and of a
Detections frame, without and with the metrics' frame counters
(perception_common/runtime/metrics.py), and one JSON log event vs one text log event.

    .venv/bin/python benchmarks/bench_ops_overhead.py [--n 20000]

Prints microseconds per operation for each, best of 5 rounds (with and without counters
alternating, so load on the machine weighs on both alike).
"""
from __future__ import annotations

import argparse
import io
import logging
import time

import numpy as np

from perception_common.runtime import metrics
from perception_common.runtime.logs import configure_logging
from perception_common.transport import wire


def _best_us(fn, n: int, rounds: int = 5) -> float:
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def main() -> int:

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20_000, help="operations per round")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    props = rng.random((100, 7), dtype=np.float32)
    reply = wire.ProposalsReply(props, "req-1", "tasknet", "v", 320, 240, 12.5, "tasknet-0")
    det = wire.Detections("r1", 1, "sim", "adapted", 320, 240, 20.0, 1, 1.0, rng.random((5, 6), dtype=np.float32))
    metrics.enable()
    counter = metrics.count_frame  # the observer enable() installs
    rows = []
    for name, msg in (("ProposalsReply k=100", reply), ("Detections n=5", det)):
        def round_trip(m=msg):
            wire.decode(wire.encode(m))
        plain = counted = float("inf")
        for _ in range(5):  # alternate the two, so a busy machine slows both alike
            while counter in wire.FRAME_OBSERVERS:
                wire.FRAME_OBSERVERS.remove(counter)
            plain = min(plain, _best_us(round_trip, args.n, rounds=1))
            wire.FRAME_OBSERVERS.append(counter)
            counted = min(counted, _best_us(round_trip, args.n, rounds=1))
        rows.append((name, plain, counted))
    print(f"{'frame (encode + decode)':26s} {'plain us':>9s} {'counted us':>10s} {'overhead us':>11s}")
    for name, plain, counted in rows:
        print(f"{name:26s} {plain:9.1f} {counted:10.1f} {counted - plain:11.1f}")

    log = logging.getLogger("bench.ops")
    for fmt in ("text", "json"):
        configure_logging(fmt, logging.INFO, service="bench", instance="0", stream=io.StringIO())
        us = _best_us(lambda: log.info("job %s done", 7, extra={"event": "job_done", "job_id": 7}), args.n)
        print(f"log event, {fmt:4s}: {us:6.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
