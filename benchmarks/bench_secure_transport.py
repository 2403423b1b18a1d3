"""What security costs on the wire: plain TCP against mutual TLS + the generated access control.

For each mode a real router process (`fleet router`, with ``--credentials`` for the secured
mode) and two client sessions in this process (the secured ones as responder ``t1`` and robot
``r1``, each with its own certificate):
  query      round trip of a 40 KB request / 4 KB reply through the router, on the
             responder's key (the TaskNet client's path), median and p99 over --reps
  open       time to open one client session (TCP connect + TLS handshake + Zenoh open)
  reconnect  router killed (SIGTERM) and started again on the same port: time from starting
             the new router process until a publication of the robot reaches the subscriber
             again (median of --restarts)
The two modes alternate for --rounds rounds (the machine is shared: its load drifts); each
figure is the median over the rounds.

    .venv/bin/python benchmarks/bench_secure_transport.py [--reps 500] [--restarts 2] [--rounds 3]
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import _zenoh_procs as procs  # this script's folder is on sys.path when it runs

from fleet.security.credentials import identity_folder, init_fleet, issue
from perception_common.transport import keys
from perception_common.transport.zenoh_config import free_loopback_port, open_client


def start_router(endpoint: str, credentials: str | None):
    return procs.start_router(endpoint, *(["--credentials", credentials] if credentials else []))


def measure(mode: str, root: Path | None, reps: int, restarts: int) -> dict:
    secure = root is not None
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_loopback_port()}"
    cred = (lambda role, ident: str(identity_folder(root, role, ident))) if secure else (lambda role, ident: None)
    router = start_router(endpoint, str(root) if secure else None)
    sessions = []
    try:
        opens = []
        for role, ident in (("responder", "t1"), ("robot", "r1"), ("observer", "o")):
            t = time.perf_counter()
            sessions.append(open_client(endpoint, 5000, cred(role, ident)))
            opens.append((time.perf_counter() - t) * 1000)
        server, robot, observer = sessions
        reply = b"r" * 4096
        server.declare_queryable(keys.tasknet_proposals("t1"), lambda q: q.reply(q.key_expr, reply), complete=True)
        querier = robot.declare_querier(keys.tasknet_proposals("t1"), timeout=5.0)
        request = b"q" * 40_000
        deadline = time.monotonic() + 10
        while not list(querier.get(payload=request)):
            if time.monotonic() > deadline:
                raise RuntimeError("the queryable never answered")
            time.sleep(0.05)
        times = []
        for i in range(reps + 20):
            t = time.perf_counter()
            got = list(querier.get(payload=request))
            dt = (time.perf_counter() - t) * 1000
            if not got or got[0].ok is None:
                raise RuntimeError(f"query {i} not answered")
            if i >= 20:
                times.append(dt)
        received = []
        observer.declare_subscriber(keys.ALL_DETECTIONS, lambda s: received.append(1))
        pub = robot.declare_publisher(keys.detections("r1"))
        recon = []
        for _ in range(restarts):
            procs.stop(router)
            time.sleep(0.5)
            n = len(received)
            t = time.monotonic()
            router = start_router(endpoint, str(root) if secure else None)
            while len(received) == n and time.monotonic() - t < 30:
                pub.put(b"d")
                time.sleep(0.02)
            if len(received) == n:
                raise RuntimeError("no publication came through after the router restart")
            recon.append(time.monotonic() - t)
        times.sort()
        return {"mode": mode, "query_median_ms": statistics.median(times), "query_p99_ms": times[int(0.99 * (len(times) - 1))],
                "open_median_ms": statistics.median(opens), "reconnect_median_s": statistics.median(recon)}
    finally:
        for s in reversed(sessions):
            s.close()
        procs.stop(router)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=500)
    ap.add_argument("--restarts", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "credentials"
        init_fleet(root)
        for role, ident in (("router", "main"), ("responder", "t1"), ("robot", "r1"), ("observer", "o")):
            issue(root, role, ident)
        runs = [measure(mode, r, args.reps, args.restarts) for _ in range(args.rounds)
                for mode, r in (("tcp", None), ("mtls+acl", root))]
    rows = [{"mode": mode, **{k: statistics.median(x[k] for x in runs if x["mode"] == mode) for k in runs[0] if k != "mode"}}
            for mode in ("tcp", "mtls+acl")]
    print(f"{'mode':10} {'query median ms':>15} {'query p99 ms':>12} {'session open ms':>15} {'reconnect s':>11}")
    for r in rows:
        print(f"{r['mode']:10} {r['query_median_ms']:15.3f} {r['query_p99_ms']:12.3f} {r['open_median_ms']:15.1f} "
              f"{r['reconnect_median_s']:11.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
