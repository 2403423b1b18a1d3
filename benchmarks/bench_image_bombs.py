"""Peak RSS of the TaskNet responder and of the orchestrator, idle vs under decompression bombs
within the byte caps (target: below 2x idle), each in its own process on a loopback router.

    .venv/bin/python benchmarks/bench_image_bombs.py [--side 16383] [--rounds 3]

Inputs, all under the 8 MiB per-image byte cap: a complete, valid all-black PNG of side x side
pixels (~0.8 MB for 16383), and PNG / JPEG / WebP / BMP / TIFF files whose headers announce
side x side pixels (tests/image_bombs.py); for reference, the largest image the caps accept
(4096 x 4096 noise JPEG). The responder gets each as a ProposalsRequest, the orchestrator each
inside a COCO upload. Idle = RSS after warm-up requests; peak = VmHWM after it was reset
(/proc/PID/clear_refs 5) at the start of the bombs. A bare process decoding the same bombs
with cv2.imdecode (no guard) shows what they would cost.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the bomb makers (tests/image_bombs.py), the /proc readers (tests/flood_load.py)

from _zenoh_procs import start_responder, start_router, stop, supervisor, weights_spec  # noqa: E402
from flood_load import reset_peak, rss_mb  # noqa: E402
from image_bombs import FORMATS, header_bomb, png_bomb  # noqa: E402

from perception_common.runtime import child_processes  # noqa: E402
from perception_common.transport import keys, wire  # noqa: E402
from perception_common.transport.bundle import bundle_from_files  # noqa: E402
from perception_common.transport.zenoh_config import free_loopback_port, open_client  # noqa: E402
from robot_agent.onboarding import OnboardingClient, OnboardingError  # noqa: E402


def bombs(side: int) -> dict[str, bytes]:
    out = {f"PNG {side}x{side} (valid)": png_bomb(side, side)}
    for fmt in FORMATS:
        out[f"{fmt} header {side}x{side}"] = header_bomb(fmt, side, side)
    return out


def largest_accepted() -> bytes:
    img = np.random.default_rng(0).integers(0, 255, (4096, 4096, 3), dtype=np.uint8)
    img = cv2.GaussianBlur(img, (0, 0), 3)  # noise that still fits the 8 MiB cap as a JPEG
    data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    assert len(data) <= 8 * 2**20, len(data)
    return data


UNGUARDED = r"""
import resource, sys, cv2, numpy as np
data = open(sys.argv[1], "rb").read()
img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, None if img is None else img.shape)
"""


def unguarded_peak(data: bytes) -> str:
    with tempfile.NamedTemporaryFile(suffix=".img") as f:
        f.write(data)
        f.flush()
        out = child_processes.run([sys.executable, "-c", UNGUARDED, f.name], capture_output=True, text=True, timeout=300).stdout.split()
    return f"{float(out[0]):.0f} MB" if out else "failed"


def responder_run(endpoint: str, inputs: dict[str, bytes], big: bytes, rounds: int) -> dict:

    weights, _ = weights_spec()
    proc = start_responder(endpoint, "bomb-rx", weights, "--workers", "1")
    good = cv2.imencode(".jpg", np.full((480, 640, 3), 120, np.uint8))[1].tobytes()

    def ask(session, image: bytes) -> str:
        frame = wire.encode(wire.ProposalsRequest(image=image, k=30, request_id="b"))
        [r] = list(session.get(keys.tasknet_proposals("bomb-rx"), payload=frame, timeout=60))
        msg = wire.decode((r.ok if r.ok is not None else r.err).payload.to_bytes())
        return "ok" if isinstance(msg, wire.ProposalsReply) else msg.code

    try:
        with open_client(endpoint) as s:
            time.sleep(0.5)
            for _ in range(5):
                assert ask(s, good) == "ok"
            idle = rss_mb(proc.proc.pid)
            reset_peak(proc.proc.pid)
            codes = {name: {ask(s, data) for _ in range(rounds)} for name, data in inputs.items()}
            bomb_peak = rss_mb(proc.proc.pid, "VmHWM")
            big_code = ask(s, big)
            big_peak = rss_mb(proc.proc.pid, "VmHWM")
    finally:
        stop(proc)
    return {"idle": idle, "bomb_peak": bomb_peak, "codes": codes, "big_code": big_code, "big_peak": big_peak}


def orchestrator_run(endpoint: str, inputs: dict[str, bytes], big: bytes, rounds: int, work: Path) -> dict:

    sup = supervisor()
    proc = sup.start("orchestrator", ["orchestrator", "--router", endpoint, "--registry-url", f"sqlite:///{work / 'reg.db'}",
                                      "--artifact-root", str(work / "art"), "--upload-root", str(work / "up"),
                                      "--min-samples", "2"])
    sup.wait_for_line(proc, "orchestrator ready", 60)
    small = cv2.imencode(".png", np.full((48, 64, 3), 90, np.uint8))[1].tobytes()

    def upload(session, image: bytes, robot: str) -> str:
        doc = {"images": [{"id": 1, "file_name": "a.png"}, {"id": 2, "file_name": "b.img"}],
               "annotations": [{"id": i, "image_id": i, "category_id": 1, "bbox": [2, 2, 20, 30]} for i in (1, 2)],
               "categories": [{"id": 1, "name": "closed"}, {"id": 2, "name": "open"}]}
        files = {"annotations.json": json.dumps(doc).encode(), "a.png": small, "b.img": image}
        try:
            OnboardingClient(session, robot).upload_bundle(*bundle_from_files(files, "coco"))
            return "accepted"
        except OnboardingError as e:
            return e.code

    try:
        with open_client(endpoint) as s:
            time.sleep(0.5)
            for i in range(3):
                assert upload(s, small, f"warm{i}") == "accepted"
            idle = rss_mb(proc.proc.pid)
            reset_peak(proc.proc.pid)
            codes = {name: {upload(s, data, "bomb") for _ in range(rounds)} for name, data in inputs.items()}
            bomb_peak = rss_mb(proc.proc.pid, "VmHWM")
            big_code = upload(s, big, "big")
            big_peak = rss_mb(proc.proc.pid, "VmHWM")
    finally:
        stop(proc)
    return {"idle": idle, "bomb_peak": bomb_peak, "codes": codes, "big_code": big_code, "big_peak": big_peak}


def report(name: str, r: dict) -> bool:
    ratio = r["bomb_peak"] / r["idle"]
    print(f"{name}: idle {r['idle']:.0f} MB, peak under bombs {r['bomb_peak']:.0f} MB ({ratio:.2f}x idle), "
          f"peak after the largest accepted image {r['big_peak']:.0f} MB ({r['big_peak'] / r['idle']:.2f}x idle, {r['big_code']})")
    for bomb, codes in r["codes"].items():
        print(f"    {bomb:28s} -> {', '.join(sorted(codes))}")
    return ratio < 2.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", type=int, default=16383, help="side in pixels the bombs announce (WebP max 16383)")
    ap.add_argument("--rounds", type=int, default=3, help="times each bomb is sent")
    ap.add_argument("--skip-unguarded", action="store_true", help="skip the bare cv2.imdecode reference")
    args = ap.parse_args()
    inputs = bombs(args.side)
    big = largest_accepted()
    print(f"inputs: {', '.join(f'{k} ({len(v) / 1024:.0f} KB)' for k, v in inputs.items())}; "
          f"largest accepted: 4096x4096 JPEG ({len(big) / 2**20:.1f} MB)")
    if not args.skip_unguarded:
        for name in [n for n in inputs if "valid" in n or n.startswith(("JPEG", "WEBP"))]:
            print(f"unguarded cv2.imdecode of {name}: peak RSS {unguarded_peak(inputs[name])}")
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = start_router(endpoint)
    try:
        ok = report("responder", responder_run(endpoint, inputs, big, args.rounds))
        with tempfile.TemporaryDirectory() as work:
            ok &= report("orchestrator", orchestrator_run(endpoint, inputs, big, args.rounds, Path(work)))
    finally:
        stop(router)
    print("target (peak under bombs < 2x idle):", "met" if ok else "NOT met")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
