"""A robot's recalibration of the TaskNet: the settings ``r2snet.recalibrated`` fits on the
robot's pool (F1 threshold, class bias) with the k and NMS IoU they were fitted at, and their
tensors in an adapter file (``recalibration.*``). A recalibrated TaskNet adapter holds only
these; every other kind may carry them too, so the robot can report all three detectors.

Imports nothing of ``r2snet`` but the kind codes, so every refiner module can read it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from r2snet.adapter_kinds import KIND_RECALIBRATED

__all__ = ["Recalibration", "carried_recalibration"]


@dataclass
class Recalibration:
    threshold: float = 0.75
    class_bias: float = 0.0
    k: int = 30
    nms_iou: float = 0.5

    def to_state(self) -> dict:
        import torch

        return {"adapter.kind": torch.tensor([KIND_RECALIBRATED], dtype=torch.int64),
                "adapter.k": torch.tensor([self.k], dtype=torch.int64),
                "recalibration.threshold": torch.tensor([self.threshold], dtype=torch.float64),
                "recalibration.class_bias": torch.tensor([self.class_bias], dtype=torch.float64),
                "recalibration.nms_iou": torch.tensor([self.nms_iou], dtype=torch.float64)}

    @classmethod
    def from_state(cls, state: dict) -> Recalibration:
        try:
            value = lambda name: float(state[name].reshape(-1)[0])  # noqa: E731
            r = cls(value("recalibration.threshold"), value("recalibration.class_bias"), int(value("adapter.k")),
                    value("recalibration.nms_iou"))
        except KeyError as e:
            raise ValueError(f"recalibrated TaskNet adapter lacks {e.args[0]}") from None
        if not (np.isfinite([r.threshold, r.class_bias, r.nms_iou]).all() and r.k >= 1):
            raise ValueError("recalibrated TaskNet adapter holds a non-finite or invalid setting")
        return r


def carried_recalibration(state: dict) -> Recalibration | None:
    """The robot's recalibration an adapter state dict (tensors or numpy arrays) carries, else None."""
    return Recalibration.from_state(state) if "recalibration.threshold" in state else None
