"""What every refiner is, whatever its adapter kind and runtime: the ``Refiner`` protocol.

The robot agent (robot_agent/agent.py, robot_agent/detection.py), the fleet's gate
(fleet/services/worker.py) and adaptation's evaluation (r2snet/evaluation.py) use a refiner
only through these members. The refiners that satisfy it, each built complete by its
constructor (or ``from_state``, which reads everything from the adapter file):

| refiner | kind | runtime |
|---|---|---|
| ``r2snet.refine.R2SNetRefiner`` | ``r2snet`` | torch |
| ``r2snet.anchored.AnchoredRefiner`` | ``r2snet_anchored`` | torch |
| ``r2snet.recalibrated.RecalibratedTaskNet`` | ``recalibrated_tasknet`` | numpy |
| ``robot_agent.onnx_refiner.OnnxRefiner`` | ``r2snet``, ``r2snet_anchored`` | onnxruntime |

Imports no torch, so the robot's onnxruntime path can name it.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from r2snet.recalibration import Recalibration
from r2snet.refine import Detections

__all__ = ["Refiner"]


@runtime_checkable
class Refiner(Protocol):
    """TaskNet proposals [N, 7] of an image (rows ``[cx, cy, w, h, conf, p_closed, p_open]``)
    -> door detections (pixel xyxy boxes, scores, labels 0 closed / 1 open)."""

    @property
    def kind(self) -> str:
        """The adapter kind's name (r2snet/adapter_kinds.py)."""

    @property
    def operating_threshold(self) -> float | None:
        """The confidence threshold chosen on the robot's pool at adaptation (anchored kind,
        recalibrated TaskNet); None: the caller's (the R2SNet paper's rho_c for the r2snet kind)."""

    @property
    def recalibration(self) -> Recalibration | None:
        """The robot's recalibrated TaskNet when the adapter carries one (the recalibrated
        TaskNet: its own), else None."""

    def refine_batch(self, images: list[np.ndarray], proposals: list[np.ndarray],
                     conf_threshold: float | None = None) -> list[Detections]:
        """One ``Detections`` per image after NMS and ``conf_threshold`` (None: the refiner's
        own; 0 keeps all). ValueError when the lists differ in length or a proposal set is
        malformed."""

    def refine(self, image: np.ndarray, proposals: np.ndarray) -> Detections:
        """``refine_batch`` of one image at the refiner's own threshold."""

    def detect(self, image: np.ndarray, proposals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Refinement + class-agnostic NMS, nothing thresholded (the caller thresholds) ->
        (pixel xyxy [n, 4], scores [n], labels [n])."""
