"""Decoding of the anchored adapter's residual logits, in numpy only (no torch): shared by the
torch refiner (``r2snet.anchored.AnchoredRefiner``) and the onnxruntime refiner on the robot
(robot_agent/onnx_refiner.py). The decodings are described in r2snet/anchored.py.

    door logit  = logit(conf) + r_door                   P(door) = sigmoid(door logit)
    class logit = log p_open - log p_closed + r_class    P(open | door) = sigmoid(class logit)
"""
from __future__ import annotations

import numpy as np

from perception_common.boxes import cxcywh_norm_to_xyxy, nms
from r2snet.refine import Detections, postprocess, topk_proposals

__all__ = ["DECODINGS", "CONF_EPS", "anchored_logits_np", "decode_anchored", "decode_tasknet_dual"]

DECODINGS = ("argmax", "dual")
CONF_EPS = 1e-4


def anchored_logits_np(proposals: np.ndarray, residual: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Proposals [..., 7], residual [..., 2] -> (door logit [...], class logit [...]), float32."""
    conf = np.clip(proposals[..., 4].astype(np.float32), CONF_EPS, 1 - CONF_EPS)
    ratio = np.log(proposals[..., 6] + np.float32(1e-12)) - np.log(proposals[..., 5] + np.float32(1e-12))
    return (np.log(conf / (1 - conf)) + residual[..., 0]).astype(np.float32), (ratio + residual[..., 1]).astype(np.float32)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return (1.0 / (1.0 + np.exp(-x.astype(np.float64)))).astype(np.float32)


def decode_anchored(proposals: np.ndarray, residual: np.ndarray, valid: np.ndarray, width: int, height: int,
                    nms_iou: float, conf_threshold: float, decoding: str = "dual",
                    operating_threshold: float | None = None) -> Detections:
    """One image: proposals [k, 7], residual [k, 2], valid [k] -> Detections (NMS is
    class-agnostic on P(door), then ``conf_threshold``). With ``operating_threshold`` the
    second-class copies of the dual decoding are ranked just below it, so that above the
    operating point every box appears once, with its more likely class (the robot publishes one
    detection per box), and below it the ranking goes on."""
    if decoding not in DECODINGS:
        raise ValueError(f"decoding must be one of {DECODINGS}, got {decoding!r}")
    rows = np.where(valid)[0]
    p, r = np.asarray(proposals, np.float32)[rows], np.asarray(residual, np.float32)[rows]
    door, cls = anchored_logits_np(p, r)
    # sigmoid(logit(c)) must give back c exactly when the residual is 0, so that an untrained
    # adapter ranks (and thresholds) like the TaskNet: use conf itself there
    p_door = np.where(r[:, 0] == 0, p[:, 4], _sigmoid(door)).astype(np.float32)
    if decoding == "argmax":
        return postprocess(p[:, :4], (cls > 0).astype(np.int64), p_door, width, height, nms_iou, conf_threshold)
    p_open = _sigmoid(cls)
    boxes = cxcywh_norm_to_xyxy(p[:, :4], width, height)
    keep = nms(boxes, p_door, nms_iou)
    n = len(keep)
    scores = np.concatenate([p_door[keep] * (1 - p_open[keep]), p_door[keep] * p_open[keep]]).astype(np.float32)
    if operating_threshold is not None and n:
        second = np.concatenate([p_open[keep] > 0.5, p_open[keep] <= 0.5])  # the less likely class's copy
        cap = np.float32(operating_threshold - 1e-5)  # below it for every threshold test (exact or with 1e-6 slack)
        scores = np.where(second, np.minimum(scores, cap), scores).astype(np.float32)
    order = np.argsort(-scores, kind="stable")
    order = order[scores[order] >= conf_threshold - 1e-6]
    return Detections(np.concatenate([boxes[keep], boxes[keep]])[order].astype(np.float32),
                      np.concatenate([np.zeros(n, np.int64), np.ones(n, np.int64)])[order], scores[order])


def decode_tasknet_dual(proposals: np.ndarray, width: int, height: int, k: int, nms_iou: float, class_bias: float = 0.0,
                        operating_threshold: float | None = None) -> Detections:
    """The TaskNet's own top-k proposals, dual-decoded with nothing learnt: ``decode_anchored``
    with a residual of (0, ``class_bias``) (a recalibration's bias; 0: the plain TaskNet), so
    P(door) is the TaskNet's confidence. Nothing thresholded."""
    p = topk_proposals(proposals, k)
    residual = np.zeros((len(p), 2), np.float32)
    residual[:, 1] = class_bias
    return decode_anchored(p, residual, np.ones(len(p), bool), width, height, nms_iou, 0.0, "dual", operating_threshold)
