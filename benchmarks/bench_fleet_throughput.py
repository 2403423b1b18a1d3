"""Aggregate frames/s of 1, 4 and 8 robot agents against ONE TaskNet responder, and agent RSS.

Every process is real (`python -m fleet router`, `python -m cloud_tasknet`, `python -m fleet
agent` x N) on loopback. Each agent loops over the same folder of pre-rendered simulated frames
(so rendering does not count) in TaskNet-baseline mode (no adapter: the responder is the
shared resource being measured; with an adapter each robot's own R2SNet runs on its own CPU),
for ``--frames`` frames, and reports frames / seconds of its frame loop. Aggregate = sum over
agents. Target: 8 robots >= 1.5x one robot.

    .venv/bin/python benchmarks/bench_fleet_throughput.py [--robots 1 4 8] [--frames 150]
        [--weights weights/tasknet_general.safetensors | random:0]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2

from fleet.services.supervisor import Supervisor
from fleet.sim.dataset import render_samples
from perception_common.transport.zenoh_config import free_loopback_port

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 4, 8])
    ap.add_argument("--frames", type=int, default=150, help="frames per agent")
    ap.add_argument("--weights", default="weights/tasknet_general.safetensors")
    ap.add_argument("--responder-workers", type=int, default=2)
    ap.add_argument("--images", type=int, default=20, help="distinct frames in the folder")
    args = ap.parse_args()

    weights = args.weights
    if not weights.startswith("random") and not (ROOT / weights).is_file():
        print(f"note: {weights} not found; using an untrained TaskNet (random:0): same compute, meaningless boxes")
        weights = "random:0"
    tmp = Path(tempfile.mkdtemp(prefix="bench_fleet_"))

    frames_dir = tmp / "frames"
    frames_dir.mkdir()
    for i, s in enumerate(render_samples("e1_dark_corridor", args.images, 123)):
        cv2.imwrite(str(frames_dir / f"{i:04d}.png"), s.image)
    results = []
    for n in args.robots:
        router = f"tcp/127.0.0.1:{free_loopback_port()}"
        with Supervisor(tmp / f"logs{n}") as sup:
            r = sup.start("router", ["router", "--listen", router])
            sup.wait_for_line(r, "listening", 30)
            t = sup.start("tasknet", ["--router", router, "--weights", weights, "--responder-id", "bench",
                                      "--workers", str(args.responder_workers)], module="cloud_tasknet")
            sup.wait_for_line(t, "serving", 120)
            agents = []
            for i in range(n):
                rep = tmp / f"n{n}_r{i}.json"
                agents.append((sup.start(f"agent{i}", [
                    "agent", "--robot", f"bench{i}", "--router", router, "--source", f"folder:{frames_dir}", "--loop",
                    "--frames", str(args.frames), "--cache-dir", str(tmp / f"cache{n}"), "--report", str(rep),
                    "--health-interval-s", "1.0"]), rep))
            deadline = time.monotonic() + 600
            while any(a.proc.poll() is None for a, _ in agents) and time.monotonic() < deadline:
                time.sleep(0.5)
            reps = []
            for a, rep in agents:
                if a.proc.returncode != 0 or not rep.is_file():
                    print(f"agent failed ({a.proc.returncode}):\n{a.tail()}")
                    return 1
                reps.append(json.loads(rep.read_text()))
        fps = [r["frames"] / max(r["run_s"], 1e-6) for r in reps]
        row = {"robots": n, "aggregate_fps": round(sum(fps), 1), "per_robot_fps": round(sum(fps) / n, 1),
               "frame_ms_median": round(sorted(r["frame_ms_median"] for r in reps)[n // 2], 1),
               "tasknet_failures": sum(r["tasknet_failures"] for r in reps),
               "agent_rss_mb_max": max(r["rss_mb"] for r in reps)}
        results.append(row)
        print(json.dumps(row), flush=True)
    base = results[0]["aggregate_fps"]
    for row in results:
        print(f"{row['robots']} robot(s): {row['aggregate_fps']:7.1f} frames/s aggregate "
              f"({row['aggregate_fps'] / base:.2f}x one robot), {row['per_robot_fps']:.1f} per robot, "
              f"median {row['frame_ms_median']} ms/frame, agent RSS <= {row['agent_rss_mb_max']} MB, "
              f"failures {row['tasknet_failures']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
