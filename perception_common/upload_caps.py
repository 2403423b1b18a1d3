"""The caps of one onboarding upload, in one place, so that an upload the orchestrator accepts is
one its job can run: every image the worker sends the TaskNet responder is the uploaded file
itself (stored as uploaded, never re-encoded), so the responder's per-image caps
(cloud_tasknet/responder.py) and the orchestrator's are the same numbers, these defaults.

Per upload:
- ``DEFAULT_MAX_UPLOAD_BYTES``: the bundle in all (refused at begin, from the manifest);
- ``DEFAULT_MAX_IMAGE_BYTES`` / ``DEFAULT_MAX_IMAGE_PIXELS``: one image file's bytes and pixels
  (``perception_common.images``; the responder's request cap);
- ``DEFAULT_MAX_UPLOAD_PIXELS``: decoded pixels of the whole upload, each reference counted (a
  COCO file whose 500 entries name one 48 KB PNG of 4096 x 4096 pixels is 8.4 G pixels to
  decode, not 16.8 M);
- ``DEFAULT_MAX_UPLOAD_SAMPLES``: labelled samples (image references).

What a worker holds per sample is bounded too: it decodes one image at a time and keeps a
working copy whose longer side is at most ``WORKING_MAX_SIDE`` (fleet/services/upload_blobs.py).
So a worker's memory for the largest legal upload is bounded by the sample cap x (the working
copy + what adaptation holds per sample), and its decoding time by the pixel cap
(benchmarks/bench_upload_amplification.py).
"""
from __future__ import annotations

from perception_common.images import DEFAULT_MAX_IMAGE_BYTES, DEFAULT_MAX_IMAGE_PIXELS

__all__ = ["DEFAULT_MAX_UPLOAD_BYTES", "DEFAULT_MAX_UPLOAD_PIXELS", "DEFAULT_MAX_UPLOAD_SAMPLES",
           "DEFAULT_MAX_IMAGE_BYTES", "DEFAULT_MAX_IMAGE_PIXELS", "WORKING_MAX_SIDE"]

DEFAULT_MAX_UPLOAD_BYTES = 512 * 2**20
# 30 images of the largest size, or 300 frames of 1280 x 720 (276 M) with room to spare.
DEFAULT_MAX_UPLOAD_PIXELS = 512 * 2**20
# An adaptation holds per sample its crops, features and resized copies besides the working
# copy (about 1.3 MB more per sample, measured): at the largest legal upload a worker peaked at
# 1769 MiB with 1000 samples, 1027 MiB with 400 and 970 MiB with 300, the frames a robot
# onboards with in the demo (benchmarks/bench_upload_amplification.py).
DEFAULT_MAX_UPLOAD_SAMPLES = 300
# Twice the side R2SNet looks at (r2snet/model.py: 160 x 120; the TaskNet is sent the uploaded
# file itself), and the simulator's 320 x 240 frames stay as they are.
WORKING_MAX_SIDE = 320

