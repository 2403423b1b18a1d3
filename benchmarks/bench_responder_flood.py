"""One robot floods the TaskNet responder while another runs its frame loop: what each gets, and
the responder's memory before, at the peak of and after the flood.

    .venv/bin/python benchmarks/bench_responder_flood.py [--phase-s 15] [--calm-fps 2] [--json]

Processes on a loopback router, as deployed: the responder (`python -m cloud_tasknet`, its default
two dispatchers, one torch thread each) and the calm robot (`fleet agent --fps 2`, its TaskNet
deadline 3/4 of a frame period); the flooder is this process, asking on its own caller key as
fast as the responder answers: ``--outstanding`` small frames (320x240 JPEG, k=30) out at once
for one phase, then ``--large-outstanding`` 4096x4096 PNGs at k=1000 for another (bounded in
count too). Printed: the flooder's answered / busy counts per phase, the calm robot's frames and
the share answered within their deadline, the responder's RSS before the flood (after
warm-up), its peak (VmHWM, reset at the flood's start) and after (once it settles, at most 60 s).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the flooder (tests/flood_load.py)

from _figures import print_figures  # noqa: E402
from _zenoh_procs import bench_frame, percentile, start_responder, start_router, stop, supervisor, weights_spec  # noqa: E402
from flood_load import Flooder, large_png_request, reset_peak, rss_mb, small_frame_request  # noqa: E402

from perception_common.transport import keys, wire  # noqa: E402
from perception_common.transport.zenoh_config import free_loopback_port, open_client  # noqa: E402


def _settled_rss(pid: int, limit_s: float = 60.0) -> float:
    """RSS once two readings 2 s apart differ by under 1 %, or after ``limit_s``."""
    end, last = time.monotonic() + limit_s, rss_mb(pid)
    while time.monotonic() < end:
        time.sleep(2.0)
        now = rss_mb(pid)
        if abs(now - last) < 0.01 * last:
            return now
        last = now
    return last


def run(args: argparse.Namespace) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    start_router(endpoint)
    weights, weights_note = weights_spec()
    tn = start_responder(endpoint, "tasknet-flood", weights, "--workers", "2", "--torch-threads", "1")
    sup = supervisor()
    calm = sup.start("calm", ["agent", "--robot", "bot-calm", "--router", endpoint, "--source", "sim", "--environment",
                              "e1_dark_corridor", "--fps", str(args.calm_fps), "--k", "30",
                              "--cache-dir", tempfile.mkdtemp(prefix="bench-flood-")])
    sup.wait_for_line(calm, "running on", 120)
    got: list[wire.Detections] = []
    seen_at: list[float] = []
    lock = threading.Lock()

    def on_det(sample) -> None:
        with lock:
            got.append(wire.decode(sample.payload.to_bytes(), wire.Detections))
            seen_at.append(time.monotonic())

    try:
        with open_client(endpoint) as s:
            sub = s.declare_subscriber(keys.detections("bot-calm"), on_det)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and sum(d.tasknet_error is None for d in list(got)) < 6:
                time.sleep(0.2)
            before = _settled_rss(tn.proc.pid, 20)
            reset_peak(tn.proc.pid)
            with lock:
                n0 = len(got)
            t0 = time.monotonic()
            frame = bench_frame(7)
            small = Flooder(s, "tasknet-flood", "bot-flood", small_frame_request(frame), args.outstanding).run(args.phase_s, 20_000)
            t_large = time.monotonic() - t0
            large = Flooder(s, "tasknet-flood", "bot-flood", large_png_request(frame), args.large_outstanding).run(args.phase_s, 8_000)
            window_s = time.monotonic() - t0
            with lock:
                frames, times = got[n0:], [t - t0 for t in seen_at[n0:]]
            peak = rss_mb(tn.proc.pid, "VmHWM")
            after = _settled_rss(tn.proc.pid)
            sub.undeclare()
    finally:
        sup.stop(calm, timeout_s=20)
        log = stop(tn)
    answered = sum(d.tasknet_error is None for d in frames)
    errors: dict[str, int] = {}
    for d in frames:
        if d.tasknet_error:
            errors[d.tasknet_error] = errors.get(d.tasknet_error, 0) + 1
    return {
        "weights": weights_note,
        "flooder_small": small.as_dict(),
        "flooder_large": large.as_dict(),
        "calm_fps": args.calm_fps,
        "calm_frames": len(frames),
        "calm_frames_expected": round(args.calm_fps * window_s),
        "calm_answered": answered,
        "calm_answered_pct": round(100.0 * answered / len(frames), 1) if frames else 0.0,
        "calm_errors": errors,
        "calm_missed_at_s": [round(t, 1) for d, t in zip(frames, times) if d.tasknet_error],
        "calm_latency_ms_p50_p99_max": [round(percentile([d.latency_ms for d in frames], q)) for q in (50, 99, 100)],
        "large_phase_from_s": round(t_large, 1),
        "rss_before_mb": round(before),
        "rss_peak_mb": round(peak),
        "rss_after_mb": round(after),
        "rss_after_vs_before_pct": round(100.0 * (after - before) / before, 1),
        "flood_log_lines": sum("caller bot-flood refused busy" in line for line in log.splitlines()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--phase-s", type=float, default=15.0, help="seconds of each flood phase (small, then large)")
    p.add_argument("--calm-fps", type=float, default=2.0)
    p.add_argument("--outstanding", type=int, default=32, help="small queries out at once")
    p.add_argument("--large-outstanding", type=int, default=48, help="large queries out at once")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    figures = run(args)
    print_figures(figures, "\n".join(f"{k:>26}: {v}" for k, v in figures.items()), args.json)


if __name__ == "__main__":
    main()
