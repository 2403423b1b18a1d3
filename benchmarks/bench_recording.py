"""The robot's recording (``--record DIR``): memory and disk stay within their caps over a
10,000-frame run, and the agent's frame rate with recording on is at least 95 % of its rate with
recording off, both measured in one run.

A router runs as a real process (fleet.services.supervisor) on loopback and the agent here,
publishing its detections and health, with an adapter (the pre-trained R2SNet as a full
adapter, from its on-disk cache as after a restart, on onnxruntime where installed) and its
drift signal on (the reference from the camera's own frames). The TaskNet (trained weights when
present) is either a responder process (``--tasknet responder``) or, by default, its recorded
proposals on the same frames replayed in the agent (``--tasknet replay``, as
benchmarks/bench_onnx_refiner.py does): that measures the robot's own work, which is what the
recording competes with; a frame loop that waits on the network leaves the CPU to the writer
and hides its cost. The camera
repeats ``--images`` pre-rendered simulated frames, unpaced (rendering does not count; a paced
camera would hide any cost). Recording off and on alternate in blocks of ``--block`` frames
(off: the agent has no recorder, so the loop is the one ``fleet agent`` runs without
``--record``), so a change in the machine's load falls on both alike; recording on totals
``--frames``. After each block the recording's files are counted and sized on disk, and a
thread samples the process's RSS every 0.2 s.

    .venv/bin/python benchmarks/bench_recording.py [--frames 10000] [--off-frames 10000] [--block 500]
        [--max-frames 400] [--max-bytes 50000000] [--tasknet replay|responder] [--no-adapter] [--cache-dir DIR]

``--cache-dir`` keeps the agent's adapter cache, with the adapter's ONNX export (minutes on a
busy machine), for the next run.
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
import threading
import time
from pathlib import Path

from _zenoh_procs import weights_spec

from fleet.services.supervisor import Supervisor
from fleet.sim.environment import load_environment
from fleet.sim.render import render_frame
from perception_common.recording import FRAMES_DIR
from perception_common.runtime import child_processes
from perception_common.transport.zenoh_config import free_loopback_port, open_client
from robot_agent.adapter_cache import AdapterCache, CachedAdapter
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.agent_report import rss_mb
from robot_agent.sources import Frame, FrameSource

ROOT = Path(__file__).resolve().parents[1]
PRETRAINED = ROOT / "weights" / "r2snet_pretrained.safetensors"


class Camera(FrameSource):
    """``n`` frames cycling through ``images``, numbered on from ``start``."""

    def __init__(self, images: list, start: int, n: int):
        self.images, self.start, self.n = images, start, n

    def __iter__(self):
        for i in range(self.start, self.start + self.n):
            yield Frame(i, self.images[i % len(self.images)], f"bench:{i}", None, time.time())


class Replay:
    """The TaskNet's proposals on the camera's frames, computed once here and replayed."""

    def __init__(self, weights: str, images: list):
        from cloud_tasknet.responder import load_model

        model = load_model(weights)
        self.by_image = {id(im): model.propose_topk([im], 30)[0] for im in images}

    def propose(self, image, k):
        return self.by_image[id(image)][:k], None


class RssSampler(threading.Thread):
    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.peak, self.stop = 0.0, threading.Event()

    def run(self) -> None:
        while not self.stop.wait(0.2):
            self.peak = max(self.peak, rss_mb())

    def take_peak(self) -> float:
        """The peak since the last call."""
        peak, self.peak = self.peak, rss_mb()
        return max(peak, self.peak)


def exported_onnx(cache_dir: Path) -> bytes:
    """The pre-trained R2SNet's ONNX export, made once per cache folder (``python -m r2snet.export``)."""
    path = cache_dir / "r2snet_pretrained.onnx"
    if not path.is_file():
        cache_dir.mkdir(parents=True, exist_ok=True)
        res = child_processes.run([sys.executable, "-m", "r2snet.export", str(PRETRAINED), str(path)],
                                  capture_output=True, text=True, cwd=ROOT)
        if res.returncode != 0:
            raise SystemExit(f"ONNX export failed:\n{res.stderr[-2000:]}")
    return path.read_bytes()


def disk(folder: Path) -> tuple[int, int]:
    """(complete frames, bytes of every file) in the recording, while its writer may be at work."""
    frames, size = 0, 0
    for p in (folder / FRAMES_DIR).iterdir():
        try:
            size += p.stat().st_size
        except FileNotFoundError:  # evicted while listed
            continue
        frames += p.suffix == ".npz"
    return frames, size


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=10_000, help="frames with recording on (in all)")
    p.add_argument("--off-frames", type=int, default=10_000, help="frames with recording off (in all)")
    p.add_argument("--block", type=int, default=500, help="frames per block; off and on blocks alternate")
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--max-frames", type=int, default=400, help="AgentConfig.record_max_frames")
    p.add_argument("--max-bytes", type=int, default=50_000_000, help="AgentConfig.record_max_bytes")
    p.add_argument("--queue", type=int, default=16, help="AgentConfig.record_queue")
    p.add_argument("--images", type=int, default=40, help="distinct camera frames")
    p.add_argument("--environment", default="e1_dark_corridor")
    p.add_argument("--tasknet", choices=("replay", "responder"), default="replay")
    p.add_argument("--no-adapter", action="store_true",
                   help="the TaskNet baseline alone (a cheaper frame, so the recording's share of the CPU shows more)")
    p.add_argument("--cache-dir", default="", help="the agent's adapter cache (default: a new temporary folder)")
    args = p.parse_args()

    weights, described = weights_spec()
    env = load_environment(args.environment)
    images = [render_frame(env, 100_000 + i).image for i in range(args.images)]
    router = f"tcp/127.0.0.1:{free_loopback_port()}"
    out = Path(tempfile.mkdtemp(prefix="bench_recording_"))
    cache_dir = Path(args.cache_dir or out / "cache")
    if not args.no_adapter:
        data = PRETRAINED.read_bytes()
        onnx = exported_onnx(cache_dir)  # as the worker exports it (robot_agent/onnx_refiner.py loads it)
        AdapterCache(cache_dir / "bench-bot").store(CachedAdapter(1, hashlib.sha256(data).hexdigest(), data,
                                                                  {"onnx_sha256": hashlib.sha256(onnx).hexdigest()}, onnx))
    replay = Replay(weights, images) if args.tasknet == "replay" else None
    rec_dir = out / "recording"
    cfg = AgentConfig(robot_id="bench-bot", router=router, k=30, cache_dir=str(cache_dir), health_interval_s=1.0,
                      record=str(rec_dir), record_max_frames=args.max_frames, record_max_bytes=args.max_bytes,
                      record_queue=args.queue, drift_pool_frames=len(images))
    seconds = {"off": 0.0, "on": 0.0}
    frames = {"off": 0, "on": 0}
    worst = {"frames": 0, "bytes": 0}
    rss = RssSampler()
    with Supervisor(out / "logs") as sup:
        r = sup.start("router", ["router", "--listen", router])
        sup.wait_for_line(r, "listening", 30)
        if replay is None:
            tn = sup.start("tasknet", ["--router", router, "--weights", weights, "--responder-id", "tn-bench",
                                       "--workers", "1"], module="cloud_tasknet")
            sup.wait_for_line(tn, "serving", 120)
        with open_client(router) as session:
            t0 = time.monotonic()
            agent = Agent(cfg, session, Camera(images, 0, args.warmup), tasknet=replay).start()
            recorder = agent.recorder
            agent.recorder = None  # the warm-up is not recorded
            try:
                print(f"agent started ({time.monotonic() - t0:.0f} s)", flush=True)
                agent.learn_drift_reference(images)
                agent.run()  # warm-up: the adapter's first frames, caches
                print(f"warm-up done: {args.warmup} frames in {agent.frame_loop.run_s:.1f} s", flush=True)
                if agent.frame_loop.current is None and not args.no_adapter:
                    print("the adapter was not installed; see the log above")
                    return 1
                rss.start()
                rss_start = rss.take_peak()
                rss_blocks = []
                index, mode = args.warmup, "off"
                while frames["on"] < args.frames or frames["off"] < args.off_frames:
                    total = args.frames if mode == "on" else args.off_frames
                    n = min(args.block, total - frames[mode])
                    if n > 0:
                        agent.recorder = recorder if mode == "on" else None
                        agent.frame_loop.source = Camera(images, index, n)
                        agent.run()
                        index += n
                        seconds[mode] += agent.frame_loop.run_s
                        frames[mode] += n
                        count, size = disk(rec_dir)
                        worst = {"frames": max(worst["frames"], count), "bytes": max(worst["bytes"], size)}
                        rss_blocks.append(rss.take_peak())
                        print(f"  {mode:3s} block: {n} frames, {n / max(agent.frame_loop.run_s, 1e-9):6.2f} fps; recording "
                              f"{count} frames, {size} bytes, RSS peak {rss_blocks[-1]:.1f} MB", flush=True)
                    mode = "on" if mode == "off" else "off"
                agent.recorder = recorder
            finally:
                agent.stop()
                rss.stop.set()
    count, size = disk(rec_dir)
    worst = {"frames": max(worst["frames"], count), "bytes": max(worst["bytes"], size)}
    c = recorder.counters()
    fps = {m: frames[m] / max(seconds[m], 1e-9) for m in seconds}
    ratio = fps["on"] / fps["off"]
    half = len(rss_blocks) // 2
    growth = max(rss_blocks[half:]) - max(rss_blocks[:half]) if half else 0.0
    detector = "TaskNet baseline" if args.no_adapter else f"adapter ({agent.summary()['adapter_kind']})"
    print(f"agent with {detector} and TaskNet ({described}, {args.tasknet}), unpaced camera, "
          f"blocks of {args.block} frames, caps {args.max_frames} frames / {args.max_bytes} bytes, queue {args.queue}:")
    print(f"  recording off: {frames['off']:6d} frames {fps['off']:7.2f} fps")
    print(f"  recording on:  {frames['on']:6d} frames {fps['on']:7.2f} fps  (recorded {c['recorded']}, "
          f"dropped {c['dropped']}, evicted {c['evicted']}, errors {c['errors']})")
    print(f"  on / off rate: {ratio * 100:6.1f} % (target >= 95 %)")
    print(f"  disk: at most {worst['frames']} frames, {worst['bytes']} bytes at any block end "
          f"(caps {args.max_frames}, {args.max_bytes}); now {count} frames, {size} bytes")
    print(f"  RSS: {rss_start:.1f} MB after warm-up, peak {max(rss_blocks):.1f} MB; peak of the second half "
          f"minus the first: {growth:+.1f} MB")
    ok = (ratio >= 0.95 and worst["frames"] <= args.max_frames and worst["bytes"] <= args.max_bytes
          and c["recorded"] + c["dropped"] + c["too_large"] + c["errors"] == frames["on"] and growth < 32.0)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
