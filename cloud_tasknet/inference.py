"""Raw TaskNet proposals for images: the interface the responder, the R2SNet pipelines and the
evaluation use.

``ProposalModel.propose(images)`` returns, per image, ALL raw proposals (the ``top_k`` most
confident anchors after decoding, default 300): float32 ``[N, 7]`` rows
``[cx, cy, w, h, conf, p_closed, p_open]``, boxes normalised by the image's width / height,
sorted by ``conf`` descending, no NMS and no threshold (the robot does post-processing).
``conf`` is the calibrated probability that the box is a correct door (see
``cloud_tasknet.model``); ``p_closed + p_open = conf``.

Any image size is accepted: frames are resized to the network's input size and the boxes come
back normalised, so they apply to the original frame.

Imports: torch and cv2 load inside the methods, so that the ``ProposalSource`` interface and
``check_image`` can be imported without them.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from perception_common.metrics import detections_from_proposals

__all__ = ["ProposalSource", "check_image", "images_to_tensor", "TopKProposer", "check_k", "ProposalModel"]


class ProposalSource(Protocol):
    """What every TaskNet backend offers (the built-in one and the torchvision wrapper)."""

    model_id: str
    model_version: str

    def propose(self, images: Sequence[np.ndarray]) -> list[np.ndarray]: ...

    def propose_topk(self, images: Sequence[np.ndarray], k: int) -> list[np.ndarray]: ...


def check_image(img: np.ndarray, where: str = "image") -> None:
    """ValueError unless ``img`` is a uint8 [H, W, 3] array of at least 8 x 8."""
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"{where}: expected a BGR uint8 [H, W, 3] array, got {getattr(img, 'dtype', type(img).__name__)} {getattr(img, 'shape', '')}")
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise ValueError(f"{where}: image of {img.shape[1]}x{img.shape[0]} is too small")


def images_to_tensor(images: Sequence[np.ndarray], width: int, height: int):
    """BGR uint8 images of any sizes -> float32 tensor [B, 3, height, width] (0-255, BGR)."""
    import cv2
    import torch

    batch = np.empty((len(images), height, width, 3), np.uint8)
    for i, img in enumerate(images):
        check_image(img, f"image {i}")
        batch[i] = img if img.shape[:2] == (height, width) else cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(batch).permute(0, 3, 1, 2).float()


class TopKProposer:
    """``propose`` in terms of ``propose_topk`` and ``top_k``, for every proposal model."""

    top_k: int

    def propose(self, images: Sequence[np.ndarray]) -> list[np.ndarray]:
        """BGR uint8 images -> per image float32 [min(top_k, anchors), 7] raw proposals."""
        return self.propose_topk(images, self.top_k)

    def propose_topk(self, images: Sequence[np.ndarray], k: int) -> list[np.ndarray]:
        raise NotImplementedError


def check_k(k: int) -> None:
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")


class ProposalModel(TopKProposer):
    """The built-in TaskNet behind the proposal interface.

    ``batch_size``: images per forward pass. ``top_k``: proposals returned per image."""

    def __init__(self, model, model_id: str = "tasknet", model_version: str = "untrained", top_k: int = 300,
                 batch_size: int = 8, metadata: dict | None = None):
        if top_k < 1 or batch_size < 1:
            raise ValueError("top_k and batch_size must be >= 1")
        self.model = model.eval()
        self.model_id = str(model_id)
        self.model_version = str(model_version)
        self.top_k = int(top_k)
        self.batch_size = int(batch_size)
        self.metadata = dict(metadata or {})

    @classmethod
    def from_weights(cls, path: str | Path, **kwargs) -> ProposalModel:
        """Load ``path`` (.safetensors + its JSON); WeightsError if it cannot be used."""
        from cloud_tasknet.weights import load_tasknet

        model, meta = load_tasknet(path)
        kwargs.setdefault("model_id", meta.get("model_id", "tasknet"))
        kwargs.setdefault("model_version", meta.get("model_version", "unknown"))
        return cls(model, metadata=meta, **kwargs)

    def propose_topk(self, images: Sequence[np.ndarray], k: int) -> list[np.ndarray]:
        """As ``propose`` with the ``k`` most confident proposals per image."""
        import torch

        check_k(k)
        images = list(images)
        cfg = self.model.config
        w_in, h_in = cfg.input_width, cfg.input_height
        out: list[np.ndarray] = []
        with torch.inference_mode():
            for a in range(0, len(images), self.batch_size):
                x = images_to_tensor(images[a:a + self.batch_size], w_in, h_in)
                boxes, scores = self.model.detect(x, top_k=k)
                boxes = boxes.numpy()
                scores = scores.numpy()
                for b, s in zip(boxes, scores):
                    rows = np.empty((len(b), 7), np.float32)
                    rows[:, 0] = (b[:, 0] + b[:, 2]) * 0.5 / w_in
                    rows[:, 1] = (b[:, 1] + b[:, 3]) * 0.5 / h_in
                    rows[:, 2] = (b[:, 2] - b[:, 0]) / w_in
                    rows[:, 3] = (b[:, 3] - b[:, 1]) / h_in
                    rows[:, 4:7] = s
                    out.append(rows)
        return out

    def detections(self, images: Sequence[np.ndarray], k: int | None = None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per image (pixel xyxy in that image's size, conf, label) of the raw proposals, for
        ``perception_common.metrics`` (no NMS here either)."""
        props = self.propose_topk(images, k or self.top_k)
        return [detections_from_proposals(p, img.shape[1], img.shape[0]) for p, img in zip(props, images)]
