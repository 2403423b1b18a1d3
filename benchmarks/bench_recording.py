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
and hides its cost. The camera repeats ``--images`` pre-rendered simulated frames, unpaced
(rendering does not count; a paced camera would hide any cost).

Blocks alternate in one process: an "off" block of ``--off-block`` frames (the agent has no
recorder: the loop ``fleet agent`` runs without ``--record``), then a block of ``--block``
frames of one recording variant, and so on, each variant in turn, ending with an off block.
Each variant's block is compared with the mean of the off blocks on either side of it, so a
change in the machine's load falls on both alike; the spread of those ratios is reported with
the ratio of the totals. A variant (``--variants``) is ``stored`` (uncompressed PNG, the
default) or ``compressed`` (OpenCV's default PNG compression), with ``:N`` for the writer
thread's nice steps (default AgentConfig's); each records into its own folder with the same
caps. After each block the recording's files are counted and sized on disk, and a thread
samples the process's RSS every 0.2 s. The writer thread's CPU (from /proc) and the frame
loop's are reported per frame.

    .venv/bin/python benchmarks/bench_recording.py [--frames 600] [--block 50] [--off-block N]
        [--variants stored,compressed:0] [--max-frames 400] [--max-bytes 50000000]
        [--tasknet replay|responder] [--no-adapter] [--cache-dir DIR] [--long]

``--long`` is the 10,000-frame run (blocks of 500, off blocks of 100: about 12,000 frames).
``--cache-dir`` keeps the agent's adapter cache, with the adapter's ONNX export (minutes on a
busy machine), for the next run.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import statistics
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
from robot_agent.recorder import FrameRecorder, RecordingStore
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

    def propose(self, image, k, deadline_s=None):
        return self.by_image[id(image)][:k], None


class RssSampler(threading.Thread):
    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.peak, self.stop = 0.0, threading.Event()
        self.blocks: list[float] = []  # the peak of each block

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


def thread_cpu_s(tid: int) -> float:
    """CPU seconds (user + system) of one of this process's threads, from /proc (0 elsewhere)."""
    try:
        fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Variant:
    """One way of recording (or "off": none): its recorder, folder and tallies."""

    def __init__(self, spec: str, folder: Path, cfg: AgentConfig):
        kind, _, nice = spec.partition(":")
        if kind not in ("stored", "compressed", "off"):
            raise SystemExit(f"unknown variant {spec!r}: stored or compressed, optionally :NICE")
        self.name, self.folder = spec, folder
        self.recorder = None
        if kind != "off":
            store = RecordingStore(folder, cfg.record_max_frames, cfg.record_max_bytes)
            self.recorder = FrameRecorder(store, cfg.record_every, cfg.record_queue, compress=kind == "compressed",
                                          nice=int(nice) if nice else cfg.record_nice)
        self.frames, self.seconds, self.loop_cpu_s, self.writer_cpu_s = 0, 0.0, 0.0, 0.0
        self.writer_frames = 0
        self.block_fps: list[float] = []
        self.worst = {"frames": 0, "bytes": 0}

    def sample_writer_cpu(self) -> None:
        """The writer thread's CPU so far (read while it runs: /proc forgets a thread that ended)."""
        thread = None if self.recorder is None else self.recorder._thread  # the bench's own probe
        if thread is not None and thread.native_id is not None:
            self.writer_cpu_s, self.writer_frames = thread_cpu_s(thread.native_id), self.recorder.recorded


def run_block(agent: Agent, images: list, index: int, n: int, variant: Variant, rss: RssSampler) -> float:
    """``n`` frames with ``variant``'s recorder (``variant.recorder`` None: off) -> fps."""
    agent.recorder = variant.recorder
    agent.frame_loop.source = Camera(images, index, n)
    cpu0 = time.thread_time()
    agent.run()
    fps = n / max(agent.frame_loop.run_s, 1e-9)
    variant.loop_cpu_s += time.thread_time() - cpu0
    variant.seconds += agent.frame_loop.run_s
    variant.frames += n
    variant.block_fps.append(fps)
    peak = rss.take_peak()
    rss.blocks.append(peak)
    line = f"  {variant.name:14s} {n:4d} frames {fps:7.2f} fps, RSS peak {peak:.1f} MB, load {os.getloadavg()[0]:.1f}"
    if variant.recorder is not None:
        variant.sample_writer_cpu()
        count, size = disk(variant.folder)
        variant.worst = {"frames": max(variant.worst["frames"], count), "bytes": max(variant.worst["bytes"], size)}
        line += f"; recording {count} frames, {size} bytes"
    print(line, flush=True)
    return fps


def interleave(agent: Agent, images: list, args: argparse.Namespace, off: Variant, variants: list[Variant],
               rss: RssSampler) -> dict[str, list[float]]:
    """off, v1, off, v2, ..., off: each variant block's fps over the mean of the off blocks beside it."""
    index, ratios = args.warmup, {v.name: [] for v in variants}
    before = run_block(agent, images, index, args.off_block, off, rss)
    index += args.off_block
    while any(v.frames < args.frames for v in variants):
        for v in variants:
            n = min(args.block, args.frames - v.frames)
            if n <= 0:
                continue
            fps = run_block(agent, images, index, n, v, rss)
            after = run_block(agent, images, index + n, args.off_block, off, rss)
            index += n + args.off_block
            ratios[v.name].append(fps / ((before + after) / 2))
            before = after
    return ratios


def report(variants: list[Variant], off: Variant, ratios: dict[str, list[float]], args: argparse.Namespace,
           rss: RssSampler, load: tuple[float, float]) -> bool:
    """Print each variant's figures against off -> whether the default variant met every target."""
    fps_off = off.frames / max(off.seconds, 1e-9)
    half = len(rss.blocks) // 2
    growth = max(rss.blocks[half:]) - max(rss.blocks[:half]) if half else 0.0
    print(f"  recording off: {off.frames:6d} frames {fps_off:7.2f} fps, frame loop {1e3 * off.loop_cpu_s / off.frames:.2f} "
          f"ms CPU a frame")
    ok = True
    for i, v in enumerate(variants):
        c, r = v.recorder.counters(), sorted(ratios[v.name])
        count, size = disk(v.folder)
        worst = {"frames": max(v.worst["frames"], count), "bytes": max(v.worst["bytes"], size)}
        ratio = v.frames / max(v.seconds, 1e-9) / fps_off
        print(f"  {v.name} (nice {v.recorder.nice}): {v.frames:6d} frames {v.frames / max(v.seconds, 1e-9):7.2f} fps, "
              f"frame loop {1e3 * v.loop_cpu_s / v.frames:.2f} ms CPU a frame, writer "
              f"{1e3 * v.writer_cpu_s / max(v.writer_frames, 1):.2f} ms CPU a recorded frame")
        print(f"    on / off: {ratio * 100:.1f} % of the totals; per block median {statistics.median(r) * 100:.1f} %, "
              f"quartiles {_quantile(r, 0.25) * 100:.1f}-{_quantile(r, 0.75) * 100:.1f} %, range "
              f"{r[0] * 100:.1f}-{r[-1] * 100:.1f} % ({len(r)} blocks; target >= 95 %)")
        print(f"    recorded {c['recorded']}, dropped {c['dropped']}, evicted {c['evicted']}, errors {c['errors']}; "
              f"disk at most {worst['frames']} frames, {worst['bytes']} bytes at any block end (caps "
              f"{args.max_frames}, {args.max_bytes}); now {count} frames, {size} bytes")
        fine = (worst["frames"] <= args.max_frames and worst["bytes"] <= args.max_bytes
                and c["recorded"] + c["dropped"] + c["too_large"] + c["errors"] == v.frames)
        ok = ok and fine and (ratio >= 0.95 or i > 0)  # the default (first) variant carries the rate target
    print(f"  RSS: peak {max(rss.blocks):.1f} MB; peak of the second half minus the first: {growth:+.1f} MB "
          f"(bound {args.max_rss_growth_mb:.0f} MB)")
    print(f"  load average (1 min): {load[0]:.1f} at the start, {load[1]:.1f} at the end, on {os.cpu_count()} CPUs")
    return ok and growth < args.max_rss_growth_mb


def _quantile(sorted_values: list[float], q: float) -> float:
    return statistics.quantiles(sorted_values, n=4, method="inclusive")[int(q * 4) - 1] if len(sorted_values) > 1 \
        else sorted_values[0]


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=600, help="frames with each recording variant on (in all)")
    p.add_argument("--block", type=int, default=50, help="frames per recording block")
    p.add_argument("--off-block", type=int, default=0, help="frames per off block (default --block)")
    p.add_argument("--variants", default="stored", help="comma-separated: stored, compressed, each with :NICE")
    p.add_argument("--long", action="store_true", help="the 10,000-frame run: --frames 10000 --block 500 --off-block 100")
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--max-frames", type=int, default=400, help="AgentConfig.record_max_frames")
    p.add_argument("--max-bytes", type=int, default=50_000_000, help="AgentConfig.record_max_bytes")
    p.add_argument("--max-rss-growth-mb", type=float, default=32.0, help="bound on RSS growth over the run")
    p.add_argument("--queue", type=int, default=16, help="AgentConfig.record_queue")
    p.add_argument("--images", type=int, default=40, help="distinct camera frames")
    p.add_argument("--environment", default="e1_dark_corridor")
    p.add_argument("--tasknet", choices=("replay", "responder"), default="replay")
    p.add_argument("--no-adapter", action="store_true",
                   help="the TaskNet baseline alone (a cheaper frame, so the recording's share of the CPU shows more)")
    p.add_argument("--cache-dir", default="", help="the agent's adapter cache (default: a new temporary folder)")
    args = p.parse_args()
    if args.long:
        args.frames, args.block, args.off_block = 10_000, 500, 100
    args.off_block = args.off_block or args.block
    return args


def prepare(args: argparse.Namespace, out: Path) -> tuple[list, Replay | None, Path, str]:
    """(camera images, replayed TaskNet or None, adapter cache folder, weights description)."""
    weights, described = weights_spec()
    env = load_environment(args.environment)
    images = [render_frame(env, 100_000 + i).image for i in range(args.images)]
    cache_dir = Path(args.cache_dir or out / "cache")
    if not args.no_adapter:
        data = PRETRAINED.read_bytes()
        onnx = exported_onnx(cache_dir)  # as the worker exports it (robot_agent/onnx_refiner.py loads it)
        AdapterCache(cache_dir / "bench-bot").store(CachedAdapter(1, hashlib.sha256(data).hexdigest(), data,
                                                                  {"onnx_sha256": hashlib.sha256(onnx).hexdigest()}, onnx))
    replay = Replay(weights, images) if args.tasknet == "replay" else None
    return images, replay, cache_dir, f"{weights}|{described}"


def main() -> int:
    args = parse_args()
    load0 = os.getloadavg()[0]
    out = Path(tempfile.mkdtemp(prefix="bench_recording_"))
    images, replay, cache_dir, weights = prepare(args, out)
    weights, described = weights.split("|", 1)
    router = f"tcp/127.0.0.1:{free_loopback_port()}"
    cfg = AgentConfig(robot_id="bench-bot", router=router, k=30, cache_dir=str(cache_dir), health_interval_s=1.0,
                      record_max_frames=args.max_frames, record_max_bytes=args.max_bytes, record_queue=args.queue,
                      drift_pool_frames=len(images))
    variants = [Variant(spec, out / f"recording-{i}", cfg) for i, spec in enumerate(args.variants.split(","))]
    off = Variant("off", out, cfg)
    rss = RssSampler()
    with Supervisor(out / "logs") as sup:
        r = sup.start("router", ["router", "--listen", router])
        sup.wait_for_line(r, "listening", 30)
        if replay is None:
            tn = sup.start("tasknet", ["--router", router, "--weights", weights, "--responder-id", "tn-bench",
                                       "--workers", "1"], module="cloud_tasknet")
            sup.wait_for_line(tn, "serving", 120)
        with open_client(router) as session:
            agent = Agent(cfg, session, Camera(images, 0, args.warmup), tasknet=replay).start()
            for v in variants:
                v.recorder.start()
            try:
                agent.learn_drift_reference(images)
                agent.run()  # warm-up, not recorded: the adapter's first frames, caches
                print(f"warm-up done: {args.warmup} frames in {agent.frame_loop.run_s:.1f} s", flush=True)
                if agent.frame_loop.current is None and not args.no_adapter:
                    print("the adapter was not installed; see the log above")
                    return 1
                rss.start()
                rss.take_peak()
                ratios = interleave(agent, images, args, off, variants, rss)
            finally:
                agent.stop()
                for v in variants:
                    v.recorder.stop()
                rss.stop.set()
    detector = "TaskNet baseline" if args.no_adapter else f"adapter ({agent.summary()['adapter_kind']})"
    print(f"agent with {detector} and TaskNet ({described}, {args.tasknet}), unpaced camera, blocks of {args.block} "
          f"frames (off {args.off_block}), caps {args.max_frames} frames / {args.max_bytes} bytes, queue {args.queue}:")
    return 0 if report(variants, off, ratios, args, rss, (load0, os.getloadavg()[0])) else 1


if __name__ == "__main__":
    raise SystemExit(main())
