"""How the cloud side scales: adaptation jobs per minute with 1, 2 and 4 workers, and TaskNet
frames per second with 1 and 2 responders (docs/deployment.md).

jobs: per worker count, a fresh registry (SQLite by default, or --registry-url) with
``artifact_root "registry"`` (uploads and adapters in the database, as across hosts), a router,
one TaskNet responder, W `fleet worker` processes; then --jobs jobs are enqueued at once, each on
the same stored upload of --samples simulated frames with the fast adaptation config, and timed
until the last one ends. Besides jobs/min it reads every process's CPU time (/proc/<pid>/stat),
so it reports jobs per CPU-second and how busy the machine's cores were: on a small machine
adaptation is CPU-bound, and the CPU-bound ceiling (cores / CPU-seconds per job) says why more
workers stop helping.

frames: a router, R responders (1 dispatcher thread, 1 torch thread each), --clients client
threads in this process (own Zenoh session and TaskNetClient each, which spreads requests over
the responders it sees) sending the same JPEG frame back to back for --seconds.

    .venv/bin/python benchmarks/bench_mesh_scaling.py [--workers 1 2 4] [--jobs 8] [--responders 1 2]
        [--clients 4] [--seconds 8] [--registry-url postgresql://...] [--skip-jobs] [--skip-frames]
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import _zenoh_procs as procs
import cv2
import numpy as np

from adapter_registry.opening import open_store
from cloud_tasknet.client import TaskNetClient, open_session
from fleet.services.supervisor import Supervisor
from fleet.services.upload_blobs import store_upload
from fleet.sim.dataset import render_samples
from perception_common.samples import write_coco
from perception_common.transport import wire
from perception_common.transport.zenoh_config import free_loopback_port

ROOT = Path(__file__).resolve().parents[1]

FAST_ADAPTATION = {"epochs": 1, "flip": False, "threads": 1, "proposal_batch": 4}
TICKS = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """user + system CPU time of a live process (0.0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / TICKS


def machine_jiffies() -> tuple[int, int]:
    """(busy, total) CPU jiffies of the whole machine so far (/proc/stat), every process's."""
    fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = fields[3] + fields[4]  # idle + iowait
    return sum(fields) - idle, sum(fields)


def machine_busy(since: tuple[int, int]) -> float:
    """Fraction of the machine's CPU time that was busy since ``since`` (machine_jiffies())."""
    busy, total = machine_jiffies()
    return (busy - since[0]) / max(1, total - since[1])


def _cores() -> int:
    return len(os.sched_getaffinity(0))


def bench_jobs(n_workers: int, n_jobs: int, n_samples: int, registry_url: str | None, weights: str, out: Path,
               epochs: int = 1) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    url = registry_url or f"sqlite:///{out / 'registry.db'}"
    router = f"tcp/127.0.0.1:{free_loopback_port()}"
    store = open_store(url, "registry")
    write_coco(render_samples("e1_dark_corridor", n_samples, 0), out / "upload")
    payload = {**store_upload(store.artifacts, out / "upload").payload(), "adaptation": {**FAST_ADAPTATION, "epochs": epochs}}
    env = {**os.environ, "R2SNET_PRETRAINED": str(ROOT / "weights" / "r2snet_pretrained.safetensors")}
    with Supervisor(out / "logs", env=env) as sup:
        sup.wait_for_line(sup.start("router", ["router", "--listen", router]), "listening", 30)
        tn = sup.start("tasknet", ["--router", router, "--weights", weights, "--responder-id", "t1", "--workers", "1",
                                   "--torch-threads", "1"], module="cloud_tasknet")
        sup.wait_for_line(tn, "serving", 120)
        workers = [sup.start(f"w{i}", ["worker", "--router", router, "--registry-url", url, "--artifact-root", "registry",
                                       "--worker-id", f"w{i}", "--poll-s", "0.2", "--torch-threads", "1"])
                   for i in range(n_workers)]
        for w in workers:
            sup.wait_for_line(w, "ready", 120)
        procs = [tn, *workers]
        cpu0 = {c.name: cpu_seconds(c.proc.pid) for c in procs}
        ids = []
        for j in range(n_jobs):
            robot = f"bench{j}"
            store.ensure_robot(robot)
            ids.append(store.jobs.enqueue(robot, payload).id)
        t0 = time.monotonic()
        jiffies0 = machine_jiffies()
        deadline = t0 + 1800
        while True:
            jobs = [store.jobs.get(i) for i in ids]
            if all(j.state in ("succeeded", "failed", "cancelled") for j in jobs):
                break
            if time.monotonic() > deadline or sup.dead({c.name for c in procs}):
                raise RuntimeError(f"jobs did not finish: {[j.state for j in jobs]}")
            time.sleep(0.2)
        wall = time.monotonic() - t0
        busy = machine_busy(jiffies0)
        cpu = {c.name: round(cpu_seconds(c.proc.pid) - cpu0[c.name], 2) for c in procs}
    store.close()
    failed = [j.id for j in jobs if j.state != "succeeded"]
    total_cpu = sum(cpu.values())
    worker_cpu = sum(v for k, v in cpu.items() if k != "tasknet")
    return {"workers": n_workers, "jobs": n_jobs, "failed": failed, "wall_s": round(wall, 2),
            "jobs_per_min": round(60 * n_jobs / wall, 2), "cpu_s": cpu, "cpu_s_per_job": round(total_cpu / n_jobs, 2),
            "worker_cpu_s_per_job": round(worker_cpu / n_jobs, 2),
            "jobs_per_cpu_s": round(n_jobs / total_cpu, 4) if total_cpu else None,
            "cores_busy": round(total_cpu / wall, 2), "machine_busy": round(busy, 3),
            "mean_job_s": round(sum(j.result.get("seconds_total", 0) for j in jobs if j.result) / n_jobs, 2)}


def bench_frames(n_responders: int, n_clients: int, seconds: float, weights: str) -> dict:
    router = f"tcp/127.0.0.1:{free_loopback_port()}"
    started = [procs.start_router(router)]
    try:
        for r in range(n_responders):
            started.append(procs.start_responder(router, f"t{r}", weights, "--workers", "1", "--torch-threads", "1"))
        data = cv2.imencode(".jpg", procs.bench_frame(0))[1].tobytes()
        sessions = [open_session(router) for _ in range(n_clients)]
        clients = [TaskNetClient(s, timeout_s=30) for s in sessions]
        try:
            for c in clients:
                c.wait_for_responders(n_responders, 20)
                c.propose(data, 30)
            counts = [0] * n_clients
            used: list[set] = [set() for _ in range(n_clients)]
            stop_at = time.monotonic() + seconds
            cpu0 = [cpu_seconds(p.pid) for p in started[1:]]
            jiffies0 = machine_jiffies()

            def loop(i: int) -> None:
                while time.monotonic() < stop_at:
                    try:
                        _, meta = clients[i].propose(data, 30)
                    except Exception:
                        continue
                    counts[i] += 1
                    used[i].add(getattr(meta, "responder_id", None))

            threads = [threading.Thread(target=loop, args=(i,)) for i in range(n_clients)]
            t0 = time.monotonic()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            wall = time.monotonic() - t0
            cpu = [round(cpu_seconds(p.pid) - c0, 2) for p, c0 in zip(started[1:], cpu0)]
            busy = machine_busy(jiffies0)
        finally:
            for c in clients:
                c.close()
            for s in sessions:
                s.close()
    finally:
        for p in reversed(started):
            procs.stop(p)
    return {"responders": n_responders, "clients": n_clients, "fps": round(sum(counts) / wall, 2),
            "responder_cpu_s": cpu, "machine_busy": round(busy, 3),
            "responders_used": sorted({str(u) for s in used for u in s})}


def message_sizes(k: int = 30) -> dict:
    """Encoded bytes of each per-frame message (wire.encode), with a simulated 320x240 frame
    encoded as the TaskNetClient sends it (JPEG) and three detected doors."""

    # what TaskNetClient.encode_image sends (its default JPEG quality 95)
    jpeg = cv2.imencode(".jpg", procs.bench_frame(0), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    props = np.tile(np.array([[0.5, 0.5, 0.2, 0.6, 0.9, 0.8, 0.2]], np.float32), (k, 1))
    sizes = {
        "proposals_request": len(wire.encode(wire.ProposalsRequest(jpeg, k, "r1-000001", "r1"))),
        "proposals_reply": len(wire.encode(wire.ProposalsReply(props, "r1-000001", "tasknet", "65b791b675bf", 320, 240,
                                                               12.5, "t1"))),
        "detections": len(wire.encode(wire.Detections("r1", 1, "sim", "adapted", 320, 240, 80.0, 3, 0.0,
                                                      np.ones((3, 6), np.float32)))),
        "health": len(wire.encode(wire.Health("r1", "running", 100, 2.0, 3, 0, 400.0, None, 0.0))),
    }
    return sizes


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--jobs", type=int, default=8)
    ap.add_argument("--samples", type=int, default=12, help="simulated frames per job's upload")
    ap.add_argument("--epochs", type=int, default=1, help="adaptation epochs per job (the fast config: 1)")
    ap.add_argument("--responders", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--registry-url", default=None, help="default: a fresh SQLite file per worker count")
    ap.add_argument("--skip-jobs", action="store_true")
    ap.add_argument("--skip-frames", action="store_true")
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args()

    weights, what = procs.weights_spec()
    cores = _cores()
    print(f"machine: {cores} cores available, load average {os.getloadavg()[0]:.2f} at start; TaskNet {what}")
    res: dict = {"cores": cores, "load_at_start": round(os.getloadavg()[0], 2), "jobs": [], "frames": []}
    if not args.skip_jobs:
        with tempfile.TemporaryDirectory(prefix="bench-mesh-") as tmp:
            for w in args.workers:
                r = bench_jobs(w, args.jobs, args.samples, args.registry_url, weights, Path(tmp) / f"w{w}", args.epochs)
                res["jobs"].append(r)
                print(f"{w} worker(s): {r['jobs']} jobs in {r['wall_s']:.1f}s = {r['jobs_per_min']:.2f} jobs/min; "
                      f"{r['cpu_s_per_job']:.1f} CPU-s per job ({r['worker_cpu_s_per_job']:.1f} in workers), "
                      f"{r['jobs_per_cpu_s']} jobs per CPU-second; fleet processes used {r['cores_busy']:.2f} of "
                      f"{cores} cores, the machine was {100 * r['machine_busy']:.0f}% busy; failed {r['failed']}", flush=True)
        one, most = res["jobs"][0], res["jobs"][-1]
        speedup = most["jobs_per_min"] / one["jobs_per_min"]
        ceiling = 60 * cores / one["cpu_s_per_job"]
        res["speedup"] = round(speedup, 2)
        res["cpu_bound_ceiling_jobs_per_min"] = round(ceiling, 2)
        print(f"{most['workers']} workers / 1 worker: {speedup:.2f}x jobs per minute")
        if speedup < 1.8:
            cpu_limited = most["machine_busy"] > 0.9
            why = (f"the CPU is the limit: with {most['workers']} workers the machine's {cores} cores were "
                   f"{100 * most['machine_busy']:.0f}% busy (all processes), of which the fleet's got "
                   f"{most['cores_busy']:.2f} cores (load {res['load_at_start']:.2f} at start: the cores are shared)"
                   if cpu_limited else
                   f"the jobs wait on something else than CPU: the machine was only {100 * most['machine_busy']:.0f}% busy")
            print(f"below 1.8x: {why}. A job costs {one['cpu_s_per_job']:.1f} CPU-s (workers + responder): "
                  f"{cores} free cores would allow {ceiling:.1f} jobs/min. Jobs per CPU-second: "
                  + ", ".join(f"{r['workers']} worker(s) {r['jobs_per_cpu_s']}" for r in res["jobs"]))
    sizes = message_sizes()
    res["message_bytes"] = sizes
    print("per-frame message bytes: " + ", ".join(f"{k} {v}" for k, v in sizes.items()))
    if not args.skip_frames:
        for n in args.responders:
            r = bench_frames(n, args.clients, args.seconds, weights)
            res["frames"].append(r)
            print(f"{n} responder(s), {r['clients']} clients: {r['fps']:.1f} frames/s (responder CPU-s {r['responder_cpu_s']}, "
                  f"machine {100 * r['machine_busy']:.0f}% busy, replies from {r['responders_used']})", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
