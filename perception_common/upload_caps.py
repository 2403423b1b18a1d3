"""The caps of one onboarding upload, in one place, so that an upload the orchestrator accepts is
one its job can run: every image the worker sends the TaskNet responder is the uploaded file
itself (stored as uploaded, never re-encoded), so the responder's per-image caps
(cloud_tasknet/responder.py) and the orchestrator's are the same numbers, these defaults.

Per upload:
- ``max_upload_bytes``: the bundle in all (refused at begin, from the manifest);
- ``image``: one image file's bytes and pixels (``perception_common.images.ImageLimits``, the
  responder's request cap);
- ``max_pixels``: decoded pixels of the whole upload, each reference counted (a COCO file whose
  500 entries name one 48 KB PNG of 4096 x 4096 pixels is 8.4 G pixels to decode, not 16.8 M);
- ``max_samples``: labelled samples (image references).

What a worker holds per sample is bounded too: it decodes one image at a time and keeps a
working copy whose longer side is at most ``WORKING_MAX_SIDE`` (fleet/services/upload_blobs.py).
So a worker's memory for the largest legal upload is bounded by ``max_samples`` x the working
copy, and its decoding time by ``max_pixels`` (benchmarks/bench_upload_amplification.py).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from perception_common.images import DEFAULT_MAX_IMAGE_BYTES, DEFAULT_MAX_IMAGE_PIXELS, ImageLimits

__all__ = ["DEFAULT_MAX_UPLOAD_BYTES", "DEFAULT_MAX_UPLOAD_PIXELS", "DEFAULT_MAX_UPLOAD_SAMPLES",
           "DEFAULT_MAX_IMAGE_BYTES", "DEFAULT_MAX_IMAGE_PIXELS", "WORKING_MAX_SIDE", "UploadCaps"]

DEFAULT_MAX_UPLOAD_BYTES = 512 * 2**20
# 30 images of the largest size, or 300 frames of 1280 x 720 (276 M) with room to spare.
DEFAULT_MAX_UPLOAD_PIXELS = 512 * 2**20
DEFAULT_MAX_UPLOAD_SAMPLES = 1000
# Twice the side R2SNet looks at (r2snet/model.py: 160 x 120; the TaskNet is sent the uploaded
# file itself), and the simulator's 320 x 240 frames stay as they are.
WORKING_MAX_SIDE = 320


@dataclass(frozen=True)
class UploadCaps:
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES
    image: ImageLimits = field(default_factory=ImageLimits)
    max_pixels: int = DEFAULT_MAX_UPLOAD_PIXELS
    max_samples: int = DEFAULT_MAX_UPLOAD_SAMPLES

    def __post_init__(self) -> None:
        for name in ("max_upload_bytes", "max_pixels", "max_samples"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"upload caps: {name} must be >= 1, got {getattr(self, name)}")
