"""Aggregate throughput of one TaskNet responder with 1, 4 and 8 concurrent clients, with and
without micro-batching.

Processes: a router (`fleet router`), one responder (`python -m cloud_tasknet`) per setting
(both up at once, cells interleaved over --rounds so load changes hit both alike), and this process running C client threads, each with its own Zenoh session and TaskNetClient,
each sending the same pre-encoded JPEG frame back to back for --seconds. Figures: replies per
second summed over the clients, median/p99 round trip, the responder's mean batch size.

Settings compared (same worker count, so only batching differs):
  no batching : --workers W --max-batch 1
  batching    : --workers W --max-batch 8 --batch-window-ms 2

    .venv/bin/python benchmarks/bench_responder_throughput.py [--seconds 4] [--rounds 2] [--workers 2]
"""
from __future__ import annotations

import argparse
import os
import re
import threading
import time

import _zenoh_procs as procs  # this script's folder is on sys.path when it runs
import cv2

from cloud_tasknet.client import TaskNetClient, open_session
from perception_common.transport.zenoh_config import free_loopback_port


def run_clients(endpoint: str, responder_id: str, data: bytes, n_clients: int, seconds: float, k: int) -> dict:
    sessions = [open_session(endpoint) for _ in range(n_clients)]
    # one caller id each, as robots have: the responder's fair share is per caller (a shared id would be one caller)
    clients = [TaskNetClient(s, timeout_s=30, responder_ids=[responder_id], client_id=f"bench-{i}") for i, s in enumerate(sessions)]
    try:
        for c in clients:
            c.wait_for_responders(1, 10)
            c.propose(data, k)  # warm up each path
        counts = [0] * n_clients
        rtts: list[list[float]] = [[] for _ in range(n_clients)]
        batches: list[list[int]] = [[] for _ in range(n_clients)]
        errors: list[str] = []
        start = threading.Barrier(n_clients + 1)
        stop_at = [0.0]

        def loop(i: int) -> None:
            start.wait()
            while time.perf_counter() < stop_at[0]:
                try:
                    _, meta = clients[i].propose(data, k)
                except Exception as e:  # busy etc.: count, keep going
                    errors.append(type(e).__name__)
                    continue
                counts[i] += 1
                rtts[i].append(meta.round_trip_ms)
                batches[i].append(meta.batch_size)

        threads = [threading.Thread(target=loop, args=(i,)) for i in range(n_clients)]
        for t in threads:
            t.start()
        stop_at[0] = time.perf_counter() + seconds
        t0 = time.perf_counter()
        start.wait()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - t0
    finally:
        for c in clients:
            c.close()
        for s in sessions:
            s.close()
    all_rtt = [x for r in rtts for x in r]
    all_b = [x for b in batches for x in b]
    return {
        "fps": sum(counts) / elapsed,
        "replies": sum(counts),
        "rtt50": procs.percentile(all_rtt, 50),
        "rtt99": procs.percentile(all_rtt, 99),
        "batch": sum(all_b) / len(all_b) if all_b else 0.0,
        "errors": len(errors),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--rounds", type=int, default=2, help="repeat the interleaved cells")
    ap.add_argument("--clients", default="1,4,8")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-batch", type=int, default=8)
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--torch-threads", type=int, default=0, help="responder torch threads (0 = torch's default)")
    args = ap.parse_args()

    weights, described = procs.weights_spec()
    frame = procs.bench_frame(0)
    data = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    client_counts = [int(c) for c in args.clients.split(",")]
    settings = [
        ("no batching", "nobatch", ["--workers", str(args.workers), "--max-batch", "1"]),
        (f"batching <= {args.max_batch}", "batch", ["--workers", str(args.workers), "--max-batch", str(args.max_batch), "--batch-window-ms", "2"]),
    ]
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = procs.start_router(endpoint)
    responders = {}
    results = []
    try:
        # Both responders run side by side (the idle one costs nothing) and the cells are
        # interleaved, rounds times, so a change in machine load hits both settings alike.
        for _name, rid, flags in settings:
            if args.torch_threads:
                flags = flags + ["--torch-threads", str(args.torch_threads)]
            responders[rid] = procs.start_responder(endpoint, rid, weights, *flags)
        for rnd in range(args.rounds):
            for n in client_counts:
                for name, rid, _ in settings:
                    r = run_clients(endpoint, rid, data, n, args.seconds, args.k)
                    results.append((name, n, rnd, r))
                    print(f"  round {rnd} {name:16s} clients={n}: {r['fps']:7.1f} frames/s", flush=True)
    finally:
        for rid, proc in responders.items():
            out = procs.stop(proc)
            m = re.search(r"stopping: (.*)", out)
            print(f"  responder {rid} stats: {m.group(1) if m else out.strip()[-200:]}", flush=True)
        procs.stop(router)

    print(f"\nmodel: {described}; frame {frame.shape[1]}x{frame.shape[0]} JPEG {len(data)} bytes; k={args.k}; "
          f"{args.seconds:.0f} s per cell; responder workers {args.workers}; {os.cpu_count()} CPU cores shared with the clients and router; "
          f"load average {os.getloadavg()[0]:.1f} at the end")
    print(f"{'setting':18s} {'clients':>7s} {'round':>5s} {'frames/s':>9s} {'rtt p50 ms':>11s} {'rtt p99 ms':>11s} {'mean batch':>11s} {'errors':>7s}")
    for name, n, rnd, r in sorted(results, key=lambda x: (x[0], x[1], x[2])):
        print(f"{name:18s} {n:7d} {rnd:5d} {r['fps']:9.1f} {r['rtt50']:11.1f} {r['rtt99']:11.1f} {r['batch']:11.2f} {r['errors']:7d}")
    print("\nmean frames/s over rounds:")
    for n in client_counts:
        cells = {name: [r["fps"] for nm, c, _, r in results if nm == name and c == n] for name, _, _ in settings}
        means = {name: sum(v) / len(v) for name, v in cells.items()}
        base, batched = means[settings[0][0]], means[settings[1][0]]
        print(f"  clients={n}: no batching {base:6.1f}, batching {batched:6.1f}  (x{batched / base:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
