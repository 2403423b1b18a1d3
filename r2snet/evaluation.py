"""Held-out evaluation of per-robot detectors on the yardstick (perception_common/yardstick.py),
shared by adaptation (what a version records), the fleet's gate and the experiments.

- ``detections(refiner, samples, proposals)``: any refiner kind (r2snet/adapter_kinds.py) over
  frames -> per-image (boxes, scores, labels) after NMS, nothing thresholded.
- ``summary(scored, threshold, weights, reference)``: the figures of one detector on one image
  set: full-curve mAP with its bootstrap interval, the R2SNet paper's thresholded mAP, TP / FP / BFD at
  its operating threshold, and against ``reference`` (the recalibrated TaskNet) the paired
  full-curve difference and the BFD-at-the-same-TP rule; ``bfd_curve``: the lowest BFD the
  detector reaches at each TP rate of ``TP_GRID`` (how it ranks doors against background).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from perception_common.metrics import evaluate
from perception_common.yardstick import Scored, interval, paired_difference

__all__ = ["TP_GRID", "detections", "summary"]

TP_GRID = (30, 40, 50)  # % of GT doors


def detections(refiner: Any, samples: Sequence, proposals: Sequence[np.ndarray]) -> list[tuple]:
    """(boxes, scores, labels) per frame, after NMS, before any threshold."""
    return [refiner.detect(s.image, p) for s, p in zip(samples, proposals)]


def summary(preds: Sequence, samples: Sequence, threshold: float, weights: np.ndarray,
            reference: Scored | None = None) -> tuple[dict, Scored]:
    """-> ({map_full, map_full_lo, map_full_hi, map, tp, fp, bfd, threshold, bfd_curve[, vs_recal,
    vs_recal_lo, vs_recal_hi, bfd_recal_at_tp, tp_recal_at_bfd, bfd_ok]}, Scored)."""
    scored = Scored.of(preds, samples)
    lo, hi = interval(scored.map_full(weights))
    m = {"map_full": scored.map_full(), "map_full_lo": lo, "map_full_hi": hi,
         "map": evaluate(preds, samples, threshold)["map"], **scored.indicators(threshold),
         "bfd_curve": {str(t): scored.bfd_at_tp(t) for t in TP_GRID}}
    if reference is not None:
        d = paired_difference(scored, reference, weights)
        ok, bfd = scored.bfd_no_worse_than(reference, threshold, weights)
        m.update({"vs_recal": d["diff"], "vs_recal_lo": d["lo"], "vs_recal_hi": d["hi"],
                  "bfd_recal_at_tp": bfd["other_bfd_at_tp"], "tp_recal_at_bfd": bfd["other_tp_at_bfd"],
                  "bfd_excess_lo": bfd["bfd_excess_lo"], "bfd_excess_hi": bfd["bfd_excess_hi"], "bfd_ok": ok})
    return m, scored
