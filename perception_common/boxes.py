"""Box geometry shared by the TaskNet, R2SNet, metrics and the simulator.

Conventions:
- pixel boxes are ``xyxy`` float32 ``[n, 4]`` (x0, y0, x1, y1), x to the right, y down;
- proposals use normalised ``cxcywh`` in [0, 1] (divided by image width / height), as in the
  R2SNet paper (eq. 1).
"""
from __future__ import annotations

import numpy as np

__all__ = ["xyxy_to_cxcywh_norm", "cxcywh_norm_to_xyxy", "box_area", "pairwise_iou", "nms"]


def xyxy_to_cxcywh_norm(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """[n, 4] pixel xyxy -> [n, 4] normalised cxcywh."""
    b = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    out = np.empty_like(b)
    out[:, 0] = (b[:, 0] + b[:, 2]) * 0.5 / width
    out[:, 1] = (b[:, 1] + b[:, 3]) * 0.5 / height
    out[:, 2] = (b[:, 2] - b[:, 0]) / width
    out[:, 3] = (b[:, 3] - b[:, 1]) / height
    return out


def cxcywh_norm_to_xyxy(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """[n, 4] normalised cxcywh -> [n, 4] pixel xyxy."""
    b = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    out = np.empty_like(b)
    out[:, 0] = (b[:, 0] - b[:, 2] * 0.5) * width
    out[:, 1] = (b[:, 1] - b[:, 3] * 0.5) * height
    out[:, 2] = (b[:, 0] + b[:, 2] * 0.5) * width
    out[:, 3] = (b[:, 1] + b[:, 3] * 0.5) * height
    return out


def box_area(boxes: np.ndarray) -> np.ndarray:
    b = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    return np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)


def pairwise_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box in ``a`` [n, 4] with every box in ``b`` [m, 4] (xyxy) -> [n, m].

    Disjoint boxes have IoU 0 (intersections are clipped at zero on both axes)."""
    a = np.asarray(a, dtype=np.float32).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float32).reshape(-1, 4)
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    union = box_area(a)[:, None] + box_area(b)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0).astype(np.float32)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.5) -> np.ndarray:
    """Class-agnostic greedy NMS. Returns indices of kept boxes, highest score first.

    Ties in score are broken by the lower index first (stable sort), as torchvision does on
    the CPU for equal scores in practice; tests compare against torchvision where installed."""
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float32).reshape(-1)
    if boxes.shape[0] != scores.shape[0]:
        raise ValueError(f"nms: {boxes.shape[0]} boxes but {scores.shape[0]} scores")
    order = np.argsort(-scores, kind="stable")
    if order.size == 0:
        return order.astype(np.int64)
    iou = pairwise_iou(boxes[order], boxes[order])
    suppressed = np.zeros(order.size, dtype=bool)
    keep = []
    for i in range(order.size):
        if suppressed[i]:
            continue
        keep.append(order[i])
        suppressed |= iou[i] > iou_threshold
    return np.asarray(keep, dtype=np.int64)
