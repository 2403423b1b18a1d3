"""The robot's detection steps on one frame, and the evaluation of its detectors on the frames
that come with ground truth: the TaskNet baseline (NMS, then the R2SNet paper's threshold), an adapter
of any kind (r2snet/adapters.py) and the robot's recalibrated TaskNet (r2snet/recalibrated.py).
Rows are pixel xyxy boxes with a confidence and a label.

Imports: the r2snet and yardstick pieces load inside the functions that need them, so the agent
starts (and runs the TaskNet baseline) without torch.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from perception_common.boxes import nms
from perception_common.metrics import detections_from_proposals
from perception_common.yardstick import bootstrap_weights, curve_summary
from r2snet.adapters import load_refiner
from r2snet.evaluation import summary
from r2snet.refiner_protocol import Refiner

__all__ = ["tasknet_detections", "threshold", "default_refiner_loader", "adapted_threshold",
           "DetectorEvaluation"]


def tasknet_detections(proposals: np.ndarray, width: int, height: int, nms_iou: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TaskNet baseline before the threshold: NMS over the raw proposals -> (xyxy, conf, label)."""
    boxes, scores, labels = detections_from_proposals(proposals, width, height)
    keep = nms(boxes, scores, nms_iou)
    return boxes[keep], scores[keep], labels[keep]


def threshold(det: tuple[np.ndarray, np.ndarray, np.ndarray], conf: float) -> np.ndarray:
    """(boxes, scores, labels) -> float32 [n, 6] rows [x0, y0, x1, y1, score, label], score >= conf."""
    boxes, scores, labels = det
    m = scores >= conf
    return np.concatenate([boxes[m], scores[m, None], labels[m, None].astype(np.float32)], axis=1).astype(np.float32).reshape(-1, 6)


def default_refiner_loader(data: bytes, nms_iou: float = 0.5, precision: str = "float32") -> Refiner:
    """safetensors bytes of an adapter of any kind (r2snet/adapters.py) -> its torch refiner
    (``detect``: refinement + NMS, before the confidence threshold; ``operating_threshold``
    None: use AgentConfig.r2snet_threshold)."""
    return load_refiner(data, nms_iou=nms_iou, precision=precision)


def adapted_threshold(refiner: Any, default: float) -> float:
    """The adapter's own operating point (chosen on the robot's pool at adaptation), else ``default``."""
    thr = getattr(refiner, "operating_threshold", None)
    return default if thr is None else float(thr)


class DetectorEvaluation:
    """The detectors' detections on every frame with ground truth since the last swap: the
    TaskNet (NMS, nothing thresholded), the installed adapter, and the robot's recalibrated
    TaskNet when the adapter carries one (r2snet/recalibrated.py)."""

    N_BOOT = 200  # bootstrap resamples of the evaluated frames (the intervals in the report)

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.truth, self.tasknet, self.adapted, self.recalibrated = [], [], [], []
        self.thresholds: dict[str, float] = {}

    def metrics(self, tasknet_conf: float, adapted_conf: float) -> dict | None:
        """{"frames", "tasknet", "adapted"?, "recalibrated"?}: full-curve mAP with its interval,
        mAP / TP / FP / BFD at each detector's operating threshold (the TaskNet's is
        ``tasknet_conf``, the R2SNet paper's 0.75), and the operating curve (TP@BFD with its interval,
        the curve, door AP, class accuracy; perception_common.yardstick.curve_summary)."""
        if not self.truth:
            return None
        w = bootstrap_weights(sum(1 for s in self.truth if len(s.boxes)), self.N_BOOT)

        def figures(preds: list, thr: float) -> dict:
            m, scored = summary(preds, self.truth, thr, w)
            return {**m, **curve_summary(scored, w)[0]}

        out = {"frames": len(self.truth), "tasknet": figures(self.tasknet, tasknet_conf)}
        if len(self.recalibrated) == len(self.truth):
            out["recalibrated"] = figures(self.recalibrated, self.thresholds["recalibrated"])
        if len(self.adapted) == len(self.truth):
            out["adapted"] = figures(self.adapted, self.thresholds.get("adapted", adapted_conf))
        return out
