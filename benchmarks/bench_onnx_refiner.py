"""The robot agent refining on torch vs onnxruntime, in one run on the same frame: ms per frame
at k=100 and the agent's RSS for each path (target: at most 150 MB RSS without torch).

The parent renders one simulated frame, gets its k=100 TaskNet proposals (in-process TaskNet)
and exports the adapter to ONNX once (``python -m r2snet.export``, timed). Then each path runs
in its own fresh process: a real ``Agent`` with a Zenoh session on a loopback router started
here, its adapter in the on-disk cache (so it is loaded at start as after a restart, the ONNX
already exported beside it), a camera that repeats the frame and a TaskNet that replays the
recorded proposals (the TaskNet runs in the cloud, not on the robot). The agent's own
per-frame timings (proposals in -> refined detections published) and its RSS are reported.

The adapter is the pre-trained R2SNet as a full r2snet adapter (BFNet + descriptors + heads,
the graph every r2snet adapter exports to).

    .venv/bin/python benchmarks/bench_onnx_refiner.py [--frames 60] [--k 100]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cloud_tasknet.inference import ProposalModel
from fleet.sim.environment import load_environment
from perception_common.runtime import child_processes
from perception_common.transport.router import open_router
from perception_common.transport.zenoh_config import free_loopback_port, open_client
from robot_agent.adapter_cache import AdapterCache, CachedAdapter
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.agent_report import rss_mb
from robot_agent.sources import Frame, FrameSource

ROOT = Path(__file__).resolve().parents[1]
PRETRAINED = ROOT / "weights" / "r2snet_pretrained.safetensors"
TASKNET = ROOT / "weights" / "tasknet_general.safetensors"


def _peak_rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return 0.0


def child(args) -> int:
    """One agent on one refiner path; prints a JSON line."""
    rss_imports = rss_mb()
    work = Path(args.dir)
    f = np.load(work / "frame.npz")
    image, proposals = f["image"], f["proposals"]
    data = PRETRAINED.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    cache_dir = work / f"cache-{args.child}"
    onnx = (work / "adapter.onnx").read_bytes() if args.child == "onnx" else None  # as the worker exported it
    meta = {"onnx_sha256": None if onnx is None else hashlib.sha256(onnx).hexdigest()}
    AdapterCache(cache_dir / "bench").store(CachedAdapter(1, sha, data, meta, onnx))
    del data  # the agent reads its adapter from the cache, as after a restart

    class SameFrame(FrameSource):
        def __iter__(self):
            for i in range(args.frames + args.warmup):
                yield Frame(i, image, "bench", None, time.time())

    class Replay:  # the recorded answer of the cloud TaskNet
        def propose(self, img, k):
            return proposals[:k], None

    cfg = AgentConfig(robot_id="bench", router=args.router, k=args.k, cache_dir=str(cache_dir), refiner=args.child,
                      precision="float32", tasknet_startup_wait_s=0, health_interval_s=1.0)
    with open_client(args.router, 5000) as session:
        agent = Agent(cfg, session, SameFrame(), tasknet=Replay()).start()
        try:
            refiner = agent.adapters.slot.for_frame().refiner
            rss_loaded = rss_mb()
            agent.run()
            frame_ms = np.asarray(list(agent.report.frame_ms)[args.warmup:])
            t = time.perf_counter()
            for _ in range(args.frames):
                refiner.detect(image, proposals[:args.k])
            detect_ms = (time.perf_counter() - t) / args.frames * 1000
            out = {"path": args.child, "refiner": type(refiner).__name__, "frames": len(frame_ms),
                   "frame_ms_median": round(float(np.median(frame_ms)), 2),
                   "frame_ms_p95": round(float(np.percentile(frame_ms, 95)), 2), "detect_ms_mean": round(detect_ms, 2),
                   "rss_imports_mb": round(rss_imports, 1), "rss_loaded_mb": round(rss_loaded, 1),
                   "rss_mb": round(rss_mb(), 1), "peak_rss_mb": round(_peak_rss_mb(), 1),
                   "torch_loaded": "torch" in sys.modules, "adapted_frames": agent.report.adapted_frames}
        finally:
            agent.stop()
    print(json.dumps(out), flush=True)
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=60, help="frames measured per path")
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--k", type=int, default=100, help="TaskNet proposals per frame given to R2SNet")
    p.add_argument("--child", choices=["torch", "onnx"], help=argparse.SUPPRESS)
    p.add_argument("--dir", help=argparse.SUPPRESS)
    p.add_argument("--router", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        return child(args)

    # lazy: torch and OpenCV (fleet.sim.render), which the --child run of this script must not
    # load: it measures the agent's RSS and whether torch is loaded
    import torch

    from fleet.sim.render import render_frame

    torch.set_num_threads(1)
    sample = render_frame(load_environment("house1"), 100_000)
    proposals = ProposalModel.from_weights(str(TASKNET)).propose_topk([sample.image], args.k)[0]
    router_ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = open_router(router_ep)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            np.savez(work / "frame.npz", image=sample.image, proposals=proposals)
            t = time.monotonic()
            res = child_processes.run([sys.executable, "-m", "r2snet.export", str(PRETRAINED), str(work / "adapter.onnx")],
                                      capture_output=True, text=True, cwd=ROOT)
            if res.returncode != 0:
                print(res.stderr[-2000:], file=sys.stderr)
                return 1
            report = json.loads(res.stdout)
            print(f"export: {time.monotonic() - t:.1f} s (child process, checked at k={report['checked_k']}), "
                  f"max abs diff {report['max_abs_diff']}")
            print(f"frame {sample.image.shape[1]}x{sample.image.shape[0]}, k={args.k}, {args.frames} frames per path "
                  f"after {args.warmup} warm-up, 1 thread")
            for path in ("torch", "onnx"):
                run = child_processes.run([sys.executable, __file__, "--child", path, "--dir", tmp, "--router", router_ep,
                                           "--frames", str(args.frames), "--warmup", str(args.warmup), "--k", str(args.k)],
                                          capture_output=True, text=True, cwd=ROOT, timeout=600)
                if run.returncode != 0:
                    print(run.stderr[-2000:], file=sys.stderr)
                    return 1
                r = json.loads(run.stdout.strip().splitlines()[-1])
                print(f"{path:5s} ({r['refiner']}): {r['frame_ms_median']:6.2f} ms/frame median "
                      f"(p95 {r['frame_ms_p95']:.2f}; refiner.detect {r['detect_ms_mean']:.2f} ms)  "
                      f"RSS {r['rss_mb']:.0f} MB (peak {r['peak_rss_mb']:.0f}; after imports {r['rss_imports_mb']:.0f}, "
                      f"adapter loaded {r['rss_loaded_mb']:.0f})  torch loaded: {r['torch_loaded']}  "
                      f"adapted frames: {r['adapted_frames']}")
    finally:
        router.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
