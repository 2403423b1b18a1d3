"""Optional TaskNet backend: any torchvision detection model (the R2SNet paper's Faster R-CNN
ResNet-50 FPN by default) behind the same ``ProposalModel`` interface.

torchvision is an optional extra (``pip install .[torchvision]``; it needs torch 2.14.1), so it
is imported only when a ``TorchvisionProposalModel`` is built. Nothing is downloaded: the
model is built with ``weights=None, weights_backbone=None`` and the user's weights file is
loaded, either safetensors or a state-dict file read with ``torch.load(weights_only=True)``
(no arbitrary unpickling).

Configured for raw proposals as in the reference: ``box_score_thresh=0``,
``box_nms_thresh=1.0`` (NMS off), ``box_detections_per_img >= 300``. torchvision returns one row
per (proposal, class) with labels 1 = closed, 2 = open; each becomes
``[cx, cy, w, h, score, score * [label == closed], score * [label == open]]``, normalised by
the image size and sorted by score descending (the built-in model's convention
``p_closed + p_open = conf`` holds).
"""
from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cloud_tasknet.inference import TopKProposer, check_image, check_k

__all__ = ["load_state_dict_file", "TorchvisionProposalModel", "detections_to_rows"]


def load_state_dict_file(path: str | Path) -> dict:
    """A safetensors file or a torch state-dict file (weights_only) -> {name: tensor}."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such weights file")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    obj = torch.load(str(path), map_location="cpu", weights_only=True)
    if isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
        obj = obj["model"]  # torchvision reference-script checkpoints
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a state dict, got {type(obj).__name__}")
    return obj


class TorchvisionProposalModel(TopKProposer):
    """``ProposalModel`` interface over ``torchvision.models.detection.<builder>``.

    ``num_classes`` counts background (3 = bg, closed, open). ``min_size`` / ``max_size`` set
    torchvision's internal resize (None keeps its defaults, 800 / 1333)."""

    def __init__(self, weights: str | Path | None, builder: str = "fasterrcnn_resnet50_fpn", num_classes: int = 3,
                 top_k: int = 300, min_size: int | None = None, max_size: int | None = None,
                 model_id: str | None = None, model_version: str | None = None, batch_size: int = 4):
        # lazy: torchvision is the optional extra; without it this raises a clear ImportError here
        import torchvision  # noqa: F401
        from torchvision.models import detection

        build = getattr(detection, builder, None)
        if build is None or not callable(build):
            raise ValueError(f"torchvision.models.detection has no model builder {builder!r}")
        kwargs = dict(weights=None, weights_backbone=None, num_classes=num_classes, box_score_thresh=0.0,
                      box_nms_thresh=1.0, box_detections_per_img=max(300, int(top_k)))
        if min_size is not None:
            kwargs["min_size"] = int(min_size)
        if max_size is not None:
            kwargs["max_size"] = int(max_size)
        self.model = build(**kwargs).eval()
        if weights is not None:
            state = load_state_dict_file(weights)
            self.model.load_state_dict(state, strict=True)
            digest = hashlib.sha256(Path(weights).read_bytes()).hexdigest()[:12]
        else:
            digest = "random"
        self.model_id = model_id or f"torchvision-{builder}"
        self.model_version = model_version or digest
        self.top_k = int(top_k)
        self.batch_size = int(batch_size)

    def propose_topk(self, images: Sequence[np.ndarray], k: int) -> list[np.ndarray]:
        import torch

        check_k(k)
        images = list(images)
        out: list[np.ndarray] = []
        with torch.inference_mode():
            for a in range(0, len(images), self.batch_size):
                chunk = images[a:a + self.batch_size]
                tensors = []
                for i, img in enumerate(chunk):
                    check_image(img, f"image {a + i}")
                    rgb = np.ascontiguousarray(img[:, :, ::-1])  # torchvision models expect RGB 0-1
                    tensors.append(torch.from_numpy(rgb).permute(2, 0, 1).float() / 255.0)
                for img, det in zip(chunk, self.model(tensors)):
                    out.append(detections_to_rows(det["boxes"].numpy(), det["scores"].numpy(), det["labels"].numpy(),
                                                  img.shape[1], img.shape[0], k))
        return out


def detections_to_rows(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, width: int, height: int, k: int) -> np.ndarray:
    """torchvision output (xyxy pixels, scores, labels 1/2) -> float32 [min(k, n), 7] proposal rows."""
    order = np.argsort(-scores, kind="stable")[:k]
    b, s, lab = boxes[order].astype(np.float32), scores[order].astype(np.float32), labels[order]
    rows = np.zeros((len(order), 7), np.float32)
    rows[:, 0] = (b[:, 0] + b[:, 2]) * 0.5 / width
    rows[:, 1] = (b[:, 1] + b[:, 3]) * 0.5 / height
    rows[:, 2] = (b[:, 2] - b[:, 0]) / width
    rows[:, 3] = (b[:, 3] - b[:, 1]) / height
    rows[:, 4] = s
    rows[:, 5] = np.where(lab == 1, s, 0.0)
    rows[:, 6] = np.where(lab == 2, s, 0.0)
    return rows
