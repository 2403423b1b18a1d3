"""Peak RSS of an adaptation worker handed the largest legal upload (issue #21, memory
amplification: 30 / 60 references to one 48 KB PNG of 4096 x 4096 took a worker to 2.2 / 3.5 GB).
Target: under 1 GB.

    .venv/bin/python benchmarks/bench_upload_amplification.py [--no-job] [--full-size]

The upload fills the default caps (perception_common/upload_caps.py: samples and decoded pixels)
with every trick of tests/upload_tricks.py: as many references as fit to a ~60 KB flat PNG of
4096 x 4096 and to a ~6.5 MiB noise JPEG of 4096 x 4096 (the largest image the caps accept,
whose re-encoded copy would be over the responder's cap), the remaining samples naming a
320 x 320 PNG (a full-size working copy each). The
orchestrator's commit (``UploadStore``) accepts it and it is stored in a folder artifact store as
the orchestrator stores it; then, each in a child process whose peak RSS is its own
``resource.getrusage(RUSAGE_SELF).ru_maxrss``:

- ``imports``: the worker's module imported (torch, r2snet...), nothing read: the baseline;
- ``read``: what a worker does with a job's upload before adapting: ``WorkingUpload`` decodes it
  one image at a time into working copies, and each sample's TaskNet request is built from its
  stored file (checked against the responder's request cap);
- ``full-size`` (``--full-size``): what the worker held before: every decoded image in a list
  (~0.9 GB of pixels at the default caps);
- ``job`` (unless ``--no-job``): a real ``fleet worker --max-jobs 1`` on a real router, TaskNet
  responder and registry, running the upload's job to the end (a one-epoch adaptation).
A second upload naming the flat PNG 61 times is refused by the commit (``too_large``).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the upload makers (tests/upload_tricks.py)

from _zenoh_procs import start_responder, start_router, stop, supervisor, weights_spec  # noqa: E402
from upload_tricks import coco_files, flat_png, largest_legal_refs, noise_jpeg  # noqa: E402

from adapter_registry.opening import open_store  # noqa: E402
from fleet.services.upload_blobs import store_upload  # noqa: E402
from fleet.services.uploads import UploadRefused, UploadStore  # noqa: E402
from perception_common.runtime import child_processes  # noqa: E402
from perception_common.transport.bundle import bundle_from_files, iter_chunks  # noqa: E402
from perception_common.transport.zenoh_config import free_loopback_port  # noqa: E402
from perception_common.upload_caps import DEFAULT_MAX_UPLOAD_PIXELS, DEFAULT_MAX_UPLOAD_SAMPLES  # noqa: E402

TARGET_MB = 1024.0
FAST_ADAPTATION = {"epochs": 1, "flip": False, "threads": 1, "proposal_batch": 4}

CHILD = r"""
import json, resource, sys
import fleet.services.worker  # everything a worker imports (torch, r2snet, zenoh...)
from adapter_registry.opening import open_store
from fleet.services.upload_blobs import WorkingUpload
from perception_common.transport import wire
from perception_common.upload_caps import DEFAULT_MAX_IMAGE_BYTES
mode, registry, artifacts, payload = sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
store = open_store(registry, artifacts)
info = {}
if mode == "read":
    with WorkingUpload(store.artifacts, payload) as upload:
        sizes = [len(upload.encoded(s.image)) for s in upload.samples]
        for s in upload.samples[:40]:  # requests as the worker builds them
            wire.encode(wire.ProposalsRequest(image=upload.encoded(s.image), k=30, request_id="b"))
        info = {"samples": len(upload.samples), "largest_request_image_mb": max(sizes) / 2**20,
                "within_responder_cap": max(sizes) <= DEFAULT_MAX_IMAGE_BYTES,
                "working_mb": sum(s.image.nbytes for s in upload.samples) / 2**20}
elif mode == "full-size":
    import tempfile
    from fleet.services.upload_blobs import fetch_upload
    from fleet.services.uploads import read_accepted
    with tempfile.TemporaryDirectory() as tmp:
        samples = read_accepted(fetch_upload(store.artifacts, payload["upload_sha256"], tmp))
        info = {"samples": len(samples), "decoded_mb": sum(s.image.nbytes for s in samples) / 2**20}
store.close()
print(json.dumps({"peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, **info}))
"""

WORKER_CHILD = r"""
import json, resource, sys
from fleet.cli.main import main
code = main(sys.argv[1:])
print(json.dumps({"exit": code, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def commit(store: UploadStore, robot: str, files: dict) -> object:
    m, stream = bundle_from_files(files, "coco")
    uid = store.begin(robot, m)
    for i, data in iter_chunks(stream, m.chunk_size):
        store.chunk(robot, uid, i, data)
    return store.commit(robot, uid)


def child(mode: str, registry: str, artifacts: str, payload: dict) -> dict:
    res = child_processes.run([sys.executable, "-c", CHILD, mode, registry, artifacts, json.dumps(payload)],
                              capture_output=True, text=True, timeout=1800, cwd=ROOT)
    if res.returncode != 0:
        raise RuntimeError(f"{mode} child failed: {res.stderr.strip().splitlines()[-1:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def job_run(work: Path, registry: str, artifacts: str, job_id: int) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = start_router(endpoint)
    weights, _ = weights_spec()
    responder = start_responder(endpoint, "amp-rx", weights, "--workers", "1")
    try:
        t0 = time.monotonic()
        res = child_processes.run(
            [sys.executable, "-c", WORKER_CHILD, "worker", "--router", endpoint, "--registry-url", registry,
             "--artifact-root", artifacts, "--worker-id", "amp-w", "--max-jobs", "1", "--torch-threads", "1",
             "--tasknet-timeout-s", "60"], capture_output=True, text=True, timeout=3600, cwd=ROOT)
        out = json.loads(res.stdout.strip().splitlines()[-1]) if res.stdout.strip() else {"exit": res.returncode}
        with open_store(registry, artifacts) as s:
            job = s.jobs.get(job_id)
        return {**out, "state": job.state, "error": (job.error or "").split("\n")[0], "seconds": time.monotonic() - t0}
    finally:
        stop(responder)
        stop(router)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-job", action="store_true", help="skip the real worker running the job")
    ap.add_argument("--full-size", action="store_true", help="also hold every decoded image (the old way)")
    args = ap.parse_args()
    n_big, n_small = largest_legal_refs(DEFAULT_MAX_UPLOAD_SAMPLES, DEFAULT_MAX_UPLOAD_PIXELS)
    png, jpg, small = flat_png(), noise_jpeg(), flat_png(320, 60)
    refs = {"flat.png": (png, n_big), "noise.jpg": (jpg, n_big), "small.png": (small, n_small)}
    pixels = 2 * n_big * 4096 * 4096 + n_small * 320 * 320
    print(f"upload: {n_big} x flat 4096x4096 PNG ({len(png) / 1024:.0f} KB), {n_big} x noise 4096x4096 JPEG "
          f"({len(jpg) / 2**20:.1f} MiB), {n_small} x 320x320 PNG: {2 * n_big + n_small} samples, "
          f"{pixels / 1e6:.0f} M pixels (caps: {DEFAULT_MAX_UPLOAD_SAMPLES} samples, {DEFAULT_MAX_UPLOAD_PIXELS / 1e6:.0f} M)")
    with tempfile.TemporaryDirectory(prefix="bench-amp-") as tmp:
        work = Path(tmp)
        registry, artifacts = f"sqlite:///{work / 'reg.db'}", str(work / "art")
        uploads = UploadStore(work / "up", 512 << 20, 10)
        try:
            commit(uploads, "amp-bad", coco_files({"flat.png": (png, 61)}))
            print("61 references to the flat PNG: ACCEPTED (not refused)")
            return 1
        except UploadRefused as e:
            print(f"61 references to the flat PNG: refused {e.code}: {e}")
        t0 = time.monotonic()
        acc = commit(uploads, "amp", coco_files(refs))
        print(f"orchestrator commit: {acc.n_samples} samples accepted in {time.monotonic() - t0:.1f} s, stored "
              f"{sum(p.stat().st_size for p in (acc.folder / 'images').iterdir()) / 2**20:.1f} MiB of images")
        with open_store(registry, artifacts) as s:
            s.ensure_robot("amp")
            payload = {**store_upload(s.artifacts, acc.folder).payload(), "adaptation": FAST_ADAPTATION}
            job_id = int(s.jobs.enqueue("amp", payload, max_attempts=1).id)
        ok = True
        for mode in ("imports", "read") + (("full-size",) if args.full_size else ()):
            r = child(mode, registry, artifacts, payload)
            extra = {k: (round(v, 1) if isinstance(v, float) else v) for k, v in r.items() if k != "peak_mb"}
            print(f"child {mode:9s}: peak RSS {r['peak_mb']:.0f} MB  {extra}")
            if mode == "read":
                ok &= r["peak_mb"] < TARGET_MB and r["within_responder_cap"]
        if not args.no_job:
            r = job_run(work, registry, artifacts, job_id)
            print(f"child job      : peak RSS {r.get('peak_mb', float('nan')):.0f} MB, job {r['state']} in "
                  f"{r['seconds']:.0f} s {r['error']}")
            ok &= r.get("peak_mb", TARGET_MB) < TARGET_MB and r["state"] == "succeeded"
    supervisor().stop_all()
    print(f"target (worker peak RSS < {TARGET_MB:.0f} MB):", "met" if ok else "NOT met")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
