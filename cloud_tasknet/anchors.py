"""Anchor boxes of the TaskNet and the box coding between anchors and boxes.

Doors are tall: frontal doors have height/width about 2-2.5, doors on side walls seen at a
grazing angle are very thin (median about 4, 95th percentile about 11), so the anchor ratios
are tall (h / w = 2, 4, 8 by default, see ``TaskNetConfig``).

Layout: for a feature map of ``[h, w]`` cells at stride ``s``, the anchors of a level are
ordered (row, column, anchor shape), matching the head output reshaped from
``[B, A * C, h, w]`` to ``[B, h * w * A, C]``. All levels are concatenated, finest first.
Anchor centres sit at ``((col + 0.5) * s, (row + 0.5) * s)`` in input pixels.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = ["BOX_CODER_WEIGHTS", "anchor_shapes", "grid_anchors", "AnchorGenerator", "encode", "decode",
           "box_iou"]

# Weights of the (dx, dy, dw, dh) coding (Faster R-CNN's): regression targets of about unit scale.
# Stored in TaskNetConfig.box_weights, so a weights file always decodes with its own coding.
BOX_CODER_WEIGHTS = (10.0, 10.0, 5.0, 5.0)
_DWH_CLAMP = math.log(1000.0 / 16)


def anchor_shapes(size: float, scales: Sequence[float], ratios: Sequence[float]) -> torch.Tensor:
    """Anchor (width, height) of one level -> float32 [len(scales) * len(ratios), 2].

    ``size`` is the side of the square of the same area; ratio r = h / w, so w = s / sqrt(r)
    and h = s * sqrt(r) with s = size * scale. Order: scale-major, then ratio."""
    out = []
    for sc in scales:
        s = size * sc
        for r in ratios:
            out.append((s / math.sqrt(r), s * math.sqrt(r)))
    return torch.tensor(out, dtype=torch.float32)


def grid_anchors(feat_h: int, feat_w: int, stride: int, shapes: torch.Tensor) -> torch.Tensor:
    """Anchors of one level, pixel xyxy float32 [feat_h * feat_w * A, 4], ordered (row, col, a)."""
    ys = (torch.arange(feat_h, dtype=torch.float32) + 0.5) * stride
    xs = (torch.arange(feat_w, dtype=torch.float32) + 0.5) * stride
    cy, cx = torch.meshgrid(ys, xs, indexing="ij")  # [h, w]
    centres = torch.stack([cx, cy], -1).reshape(-1, 1, 2)  # [h*w, 1, 2]
    half = shapes.reshape(1, -1, 2) * 0.5  # [1, A, 2]
    return torch.cat([centres - half, centres + half], -1).reshape(-1, 4)


class AnchorGenerator:
    """Anchors for the pyramid levels of one input size (cached per feature-map shapes).

    ``sizes[i]`` and ``strides[i]`` belong to level i; every level has the same number A of
    anchor shapes (``len(scales) * len(ratios)``), so one shared head serves all levels."""

    def __init__(self, sizes: Sequence[float], strides: Sequence[int], scales: Sequence[float], ratios: Sequence[float]):
        if len(sizes) != len(strides):
            raise ValueError(f"{len(sizes)} anchor sizes for {len(strides)} pyramid levels")
        self.strides = tuple(int(s) for s in strides)
        self.shapes = [anchor_shapes(sz, scales, ratios) for sz in sizes]
        self.num_anchors = len(scales) * len(ratios)
        self._cache: dict[tuple, torch.Tensor] = {}

    def __call__(self, feature_shapes: Sequence[tuple[int, int]]) -> torch.Tensor:
        """[(h, w) per level] -> float32 [N, 4] pixel xyxy, N = sum(h * w * A)."""
        key = tuple(tuple(s) for s in feature_shapes)
        if key not in self._cache:
            self._cache[key] = torch.cat([grid_anchors(h, w, st, sh) for (h, w), st, sh in zip(feature_shapes, self.strides, self.shapes)])
        return self._cache[key]


def _centre_size(boxes: torch.Tensor, min_size: float | None = None) -> tuple[torch.Tensor, ...]:
    """xyxy [N, 4] -> (cx, cy, w, h), each [N]; ``min_size`` clamps w and h first."""
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    if min_size is not None:
        w, h = w.clamp(min=min_size), h.clamp(min=min_size)
    return boxes[:, 0] + 0.5 * w, boxes[:, 1] + 0.5 * h, w, h


def encode(anchors: torch.Tensor, boxes: torch.Tensor, weights: tuple = BOX_CODER_WEIGHTS) -> torch.Tensor:
    """Regression targets of ``boxes`` [N, 4] xyxy relative to ``anchors`` [N, 4] -> [N, 4]."""
    wx, wy, ww, wh = weights
    ax, ay, aw, ah = _centre_size(anchors)
    bx, by, bw, bh = _centre_size(boxes, min_size=1e-3)
    return torch.stack([wx * (bx - ax) / aw, wy * (by - ay) / ah, ww * torch.log(bw / aw), wh * torch.log(bh / ah)], -1)


def decode(anchors: torch.Tensor, deltas: torch.Tensor, weights: tuple = BOX_CODER_WEIGHTS) -> torch.Tensor:
    """Inverse of ``encode``: ``deltas`` [..., N, 4] on ``anchors`` [N, 4] -> boxes [..., N, 4] xyxy."""
    wx, wy, ww, wh = weights
    ax, ay, aw, ah = _centre_size(anchors)
    dx, dy = deltas[..., 0] / wx, deltas[..., 1] / wy
    dw = (deltas[..., 2] / ww).clamp(max=_DWH_CLAMP)
    dh = (deltas[..., 3] / wh).clamp(max=_DWH_CLAMP)
    cx, cy = ax + dx * aw, ay + dy * ah
    w, h = aw * torch.exp(dw), ah * torch.exp(dh)
    return torch.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], -1)


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of [n, 4] and [m, 4] xyxy -> [n, m] (torch twin of perception_common.boxes.pairwise_iou)."""
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0) * (a[:, 3] - a[:, 1]).clamp(min=0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    union = area_a[:, None] + area_b[None, :] - inter
    return inter / union.clamp(min=1e-9)
