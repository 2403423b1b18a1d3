"""TaskNet inference speed on the CPU: ms per frame at batch 1 (median over many frames), plus
the NMS + threshold post-processing a robot adds, and batched throughput.

    .venv/bin/python benchmarks/bench_tasknet.py [--weights weights/tasknet_general.safetensors]
        [--threads 2] [--frames 200] [--batch 8]

Uses simulated general-domain frames when fleet.sim is available, random frames otherwise.
The cores are shared with other work: the load average is printed beside the figures.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported

import numpy as np
import torch

from cloud_tasknet.inference import ProposalModel
from cloud_tasknet.model import TaskNet, count_parameters
from fleet.sim.dataset import render_samples
from perception_common.boxes import nms
from perception_common.metrics import detections_from_proposals


def _frames(n: int):
    try:
        return [s.image for s in render_samples("house1", n, 999, workers=1)], "fleet.sim house1"
    except Exception as e:  # the simulator is optional for a speed figure
        rng = np.random.default_rng(0)
        return [rng.integers(0, 255, (240, 320, 3), dtype=np.uint8) for _ in range(n)], f"random ({type(e).__name__})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default="weights/tasknet_general.safetensors")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--batch", type=int, default=8)
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    if Path(args.weights).exists():
        pm = ProposalModel.from_weights(args.weights, batch_size=1)
        what = f"{args.weights} ({pm.model_version})"
    else:
        pm = ProposalModel(TaskNet(), batch_size=1)
        what = "random weights (no weights file)"
    frames, source = _frames(args.frames)
    for f in frames[:5]:
        pm.propose([f])  # warm-up
    times, post = [], []
    for f in frames:
        t = time.perf_counter()
        p = pm.propose([f])[0]
        t1 = time.perf_counter()
        boxes, conf, _ = detections_from_proposals(p, f.shape[1], f.shape[0])
        keep = nms(boxes, conf, 0.5)
        _ = keep[conf[keep] >= 0.75]
        t2 = time.perf_counter()
        times.append((t1 - t) * 1000)
        post.append((t2 - t1) * 1000)
    pm.batch_size = args.batch
    t = time.perf_counter()
    pm.propose(frames)
    batched = (time.perf_counter() - t) * 1000 / len(frames)
    cfg = pm.model.config
    print(f"TaskNet {what}: {count_parameters(pm.model) / 1e6:.2f} M parameters, input {cfg.input_width}x{cfg.input_height}, "
          f"frames: {source} {frames[0].shape[1]}x{frames[0].shape[0]}, {args.threads} threads, load average {os.getloadavg()[0]:.2f}")
    q = statistics.quantiles(times, n=20)
    print(f"batch 1: median {statistics.median(times):.2f} ms/frame (p5 {q[0]:.2f}, p95 {q[-1]:.2f}) over {len(times)} frames, "
          f"300 proposals each")
    print(f"post-processing (NMS 0.5 + conf >= 0.75 on 300 proposals): median {statistics.median(post):.2f} ms")
    print(f"batch {args.batch}: {batched:.2f} ms/frame")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
