"""Image preprocessing for BFNet in numpy only (no torch), shared by the torch refiner
(``r2snet.model.preprocess`` wraps it) and the onnxruntime refiner on the robot
(robot_agent/onnx_refiner.py).

    BGR uint8 [H, W, 3] images (any size) -> resize to (h, w) with INTER_AREA -> RGB ->
    ImageNet normalisation -> float32 [B, 3, h, w]
"""
from __future__ import annotations

import numpy as np

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "preprocess_array"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # RGB
IMAGENET_STD = (0.229, 0.224, 0.225)


def preprocess_array(images: list[np.ndarray], image_size: tuple[int, int]) -> np.ndarray:
    """BGR uint8 [H, W, 3] images -> normalised RGB float32 [B, 3, h, w], (h, w) = ``image_size``."""
    import cv2

    h, w = image_size
    out = np.empty((len(images), h, w, 3), dtype=np.float32)
    for i, img in enumerate(images):
        if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"image {i}: expected [H, W, 3] BGR, got {getattr(img, 'shape', type(img))}")
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        out[i] = img[:, :, ::-1]
    out = (out / 255.0 - np.asarray(IMAGENET_MEAN, np.float32)) / np.asarray(IMAGENET_STD, np.float32)
    return np.ascontiguousarray(out.transpose(0, 3, 1, 2))
