"""The recalibrated TaskNet: the floor every per-robot adapter must beat, and the detector a
robot runs when no adapter beats it.

It keeps the TaskNet's proposals and ranking and fits two numbers on the robot's own labelled
pool: a class bias (open vs closed; the label is ``log p_open - log p_closed + bias > 0``) that
maximises the pool's full-curve mAP, and the confidence threshold that maximises F1 on the pool
with that bias. A threshold does not change the full-curve mAP; the bias can, through the
labels.

Detections: top-k proposals -> labels with the bias -> class-agnostic NMS -> conf >= threshold.
As an adapter it is a tiny safetensors file (``Recalibration.to_state`` / ``from_state`` in
r2snet/recalibration.py) with ``adapter.kind`` = RECALIBRATED, so it travels, is signed and
cached like any adapter.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from perception_common.yardstick import Scored
from r2snet.adapter_kinds import KIND_NAMES, KIND_RECALIBRATED
from r2snet.recalibration import Recalibration
from r2snet.refine import Detections, tasknet_baseline

__all__ = ["CLASS_BIAS_GRID", "recalibrated_detections", "fit_recalibration", "RecalibratedTaskNet"]

CLASS_BIAS_GRID = tuple(np.round(np.arange(-2.0, 2.01, 0.25), 2))


def recalibrated_detections(proposals: Sequence[np.ndarray], sizes: Sequence[tuple[int, int]], k: int, nms_iou: float,
                            class_bias: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(boxes, scores, labels) per image, nothing thresholded. ``sizes``: (width, height) each."""
    out = []
    for p, (w, h) in zip(proposals, sizes):
        d = tasknet_baseline(p, w, h, k, nms_iou, 0.0, class_bias)
        out.append((d.boxes, d.scores, d.labels))
    return out


def fit_recalibration(proposals: Sequence[np.ndarray], samples: Sequence, k: int = 30, nms_iou: float = 0.5,
                      biases: Sequence[float] = CLASS_BIAS_GRID) -> tuple[Recalibration, dict]:
    """Fit the class bias (pool full-curve mAP; the smallest |bias| among ties) and the F1
    threshold on a robot's pool -> (Recalibration, {"pool_map_full": {bias: mAP}}).

    ``samples``: Sample-like ground truth with ``width`` / ``height``."""
    sizes = [(s.width, s.height) for s in samples]
    by_bias = {}
    for b in biases:
        by_bias[float(b)] = Scored.of(recalibrated_detections(proposals, sizes, k, nms_iou, float(b)), samples).map_full()
    finite = {b: m for b, m in by_bias.items() if np.isfinite(m)}
    best = max(finite, key=lambda b: (round(finite[b], 9), -abs(b))) if finite else 0.0
    scored = Scored.of(recalibrated_detections(proposals, sizes, k, nms_iou, best), samples)
    return Recalibration(scored.f1_threshold(), best, k, nms_iou), {"pool_map_full": by_bias}


class RecalibratedTaskNet:
    """The recalibrated TaskNet as a ``r2snet.refiner_protocol.Refiner`` (it needs no image); its
    ``recalibration`` is its own."""

    kind = KIND_NAMES[KIND_RECALIBRATED]

    @property
    def operating_threshold(self) -> float:
        return self.recalibration.threshold

    def __init__(self, recalibration: Recalibration):
        self.recalibration = recalibration
        self.precision = "float32"
        self.packed_layers = 0

    @classmethod
    def from_state(cls, state: dict, **overrides) -> RecalibratedTaskNet:
        r = Recalibration.from_state(state)
        known = {f.name for f in dataclasses.fields(Recalibration)}
        return cls(dataclasses.replace(r, **{k: v for k, v in overrides.items() if k in known}))

    def refine_batch(self, images: list[np.ndarray], proposals: list[np.ndarray],
                     conf_threshold: float | None = None) -> list[Detections]:
        if len(images) != len(proposals):
            raise ValueError(f"{len(images)} images but {len(proposals)} proposal sets")
        r = self.recalibration
        thr = r.threshold if conf_threshold is None else conf_threshold
        return [tasknet_baseline(p, img.shape[1], img.shape[0], r.k, r.nms_iou, thr, r.class_bias)
                for img, p in zip(images, proposals)]

    def refine(self, image: np.ndarray, proposals: np.ndarray) -> Detections:
        return self.refine_batch([image], [proposals])[0]

    def detect(self, image: np.ndarray, proposals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = self.refine_batch([image], [proposals], conf_threshold=0.0)[0]
        return d.boxes, d.scores, d.labels
