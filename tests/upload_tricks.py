"""Uploads that cost far more than their bytes (issue #21), for the fault suite
(tests/faults/test_faults.py) and benchmarks/bench_upload_amplification.py:

- ``flat_png(4096)``: a valid 4096 x 4096 PNG of ~60 KB, 16.8 M pixels (50 MB) decoded;
- ``noise_jpeg()``: a 4096 x 4096 JPEG of ~6.5 MiB, under the 8 MiB per-image cap, whose decoded
  pixels re-encoded as a JPEG of quality 95 (what the worker used to send the TaskNet) are
  ~8.4 MiB, over the responder's cap, and as a PNG (how the orchestrator used to store it)
  ~40 MB;
- ``coco_files(refs)``: a COCO upload whose ``images`` entries name those files, each as many
  times as ``refs`` says (the same file named again and again), with one door box each.
"""
from __future__ import annotations

import json
from collections.abc import Sequence

import cv2
import numpy as np

from perception_common.samples import Sample

__all__ = ["flat_png", "noise_jpeg", "coco_files", "largest_legal_refs"]


def flat_png(side: int = 4096, value: int = 90) -> bytes:
    return cv2.imencode(".png", np.full((side, side, 3), value, np.uint8))[1].tobytes()


def noise_jpeg(side: int = 4096, seed: int = 0) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (side, side, 3), dtype=np.uint8)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def coco_files(refs: dict[str, tuple[bytes, int]], box=(8, 8, 100, 200), samples: Sequence[Sample] = ()) -> dict[str, bytes]:
    """{file name: (bytes, times named)} -> the upload's files (annotations.json + each file once),
    each entry with one door ``box``; ``samples`` (e.g. simulated frames) are added as PNG files
    with their own boxes."""
    refs = {**refs, **{f"frame{i:03d}.png": (cv2.imencode(".png", s.image)[1].tobytes(), 1) for i, s in enumerate(samples)}}
    boxes = {f"frame{i:03d}.png": (s.boxes, s.labels) for i, s in enumerate(samples)}
    names = [name for name, (_data, n) in refs.items() for _ in range(n)]
    annotations = []
    for i, name in enumerate(names):
        xyxy, labels = boxes.get(name, ([[box[0], box[1], box[0] + box[2], box[1] + box[3]]], [i % 2]))
        for (x0, y0, x1, y1), label in zip(xyxy, labels):
            annotations.append({"id": len(annotations) + 1, "image_id": i + 1, "category_id": int(label) + 1,
                                "bbox": [float(x0), float(y0), float(x1 - x0), float(y1 - y0)]})
    doc = {"images": [{"id": i + 1, "file_name": n} for i, n in enumerate(names)], "annotations": annotations,
           "categories": [{"id": 1, "name": "closed"}, {"id": 2, "name": "open"}]}
    return {"annotations.json": json.dumps(doc).encode(), **{name: data for name, (data, _n) in refs.items()}}


def largest_legal_refs(max_samples: int, max_pixels: int, big_side: int = 4096, small_side: int = 320) -> tuple[int, int]:
    """(references to each of the two big images, references to the small one) that fill both the
    sample cap and the pixel cap of one upload as far as they go: the most decoding work and the
    most working copies a worker can be handed."""
    small = small_side * small_side
    big = big_side * big_side
    n_big = (max_pixels - max_samples * small) // (2 * (big - small))
    return int(n_big), int(max_samples - 2 * n_big)
