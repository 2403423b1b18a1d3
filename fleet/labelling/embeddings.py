"""Image embeddings for the core-set selection: what makes two frames of one building look alike.

The embedding is a downscaled grey image (the layout: where walls, doors and the floor are)
beside a hue-saturation-value histogram (the lighting and the materials), each L2-normalised, so
each half weighs the same in a Euclidean distance. It needs no weights, no download and no
torch: a few hundred microseconds per frame on the robot's 320x240 frames. BFNet's pooled
features (r2snet) would see doors better, but they cost a model load and a forward pass per
frame, and k-centre only needs "these two frames look alike", which the layout and the colours
already answer on the simulated buildings (tests/test_labelling_selection.py).
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np

__all__ = ["THUMB_SIZE", "HIST_BINS", "image_embedding", "embed_images"]

THUMB_SIZE = (16, 12)  # width, height of the grey thumbnail: 192 values
HIST_BINS = (8, 4, 4)  # hue, saturation, value: 128 values


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def image_embedding(image: np.ndarray) -> np.ndarray:
    """BGR uint8 [H, W, 3] -> float32 [320]: the grey thumbnail (mean removed) and the HSV
    histogram, each of unit length."""
    import cv2

    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    thumb = cv2.resize(grey, THUMB_SIZE, interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
    thumb = _unit(thumb - thumb.mean())
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    hist = cv2.calcHist([hsv], [0, 1, 2], None, list(HIST_BINS), [0, 180, 0, 256, 0, 256]).ravel()
    hist = _unit(np.sqrt(hist.astype(np.float32)))  # the square root: a few large bins do not dominate
    return np.concatenate([thumb, hist]).astype(np.float32)


def embed_images(images: Iterable[np.ndarray]) -> np.ndarray:
    """float32 [n, 320], one row per image."""
    rows = [image_embedding(im) for im in images]
    return np.stack(rows) if rows else np.zeros((0, THUMB_SIZE[0] * THUMB_SIZE[1] + int(np.prod(HIST_BINS))), np.float32)
