"""Render speed of the simulated door world: frames/s with 1 and 2 worker processes.

    .venv/bin/python benchmarks/bench_sim.py [--n 400] [--env house5]

Prints wall-clock frames/s (and CPU-seconds per frame for the single process, which is less
sensitive to other load on a shared machine).
"""
from __future__ import annotations

import argparse
import time

import cv2

from fleet.sim.dataset import render_samples
from fleet.sim.environment import list_environments, load_environment
from fleet.sim.render import render_frame


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=400)
    ap.add_argument("--env", default=None, help="one environment (default: all shipped, n frames each for 1 worker)")
    args = ap.parse_args()

    cv2.setNumThreads(1)
    names = [args.env] if args.env else list_environments()
    render_frame(load_environment(names[0]), 0)  # warm-up: texture bank, imports
    total_n, total_wall, total_cpu = 0, 0.0, 0.0
    for name in names:
        env = load_environment(name)
        n = args.n if args.env else max(20, args.n // len(names))
        w0, c0 = time.perf_counter(), time.process_time()
        render_samples(env, n, seed=0, workers=1)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        total_n, total_wall, total_cpu = total_n + n, total_wall + wall, total_cpu + cpu
        print(f"1 worker  {name:20s} {n / wall:6.1f} frames/s  ({1000 * cpu / n:.1f} CPU-ms/frame)")
    print(f"1 worker  {'all':20s} {total_n / total_wall:6.1f} frames/s  ({1000 * total_cpu / total_n:.1f} CPU-ms/frame)")
    env = load_environment(names[-1] if args.env else "house5")
    for workers in (1, 2):
        w0 = time.perf_counter()
        render_samples(env, args.n, seed=1, workers=workers)
        wall = time.perf_counter() - w0
        print(f"{workers} worker{'s' if workers > 1 else ' '} {env.name:20s} {args.n / wall:6.1f} frames/s  (incl. pool start-up)")


if __name__ == "__main__":
    main()
