"""The one loader of adapter files of every kind, which the robot agent, the gate and adaptation
use: an adapter is a safetensors file whose ``adapter.kind`` tensor says what it holds (the
kinds and what each runs as: r2snet/adapter_kinds.py).

Every loaded refiner is a ``r2snet.refiner_protocol.Refiner``, built complete by its kind's
``from_state`` (the recalibration the file carries included).
"""
from __future__ import annotations

from r2snet.adapter_kinds import adapter_kind
from r2snet.recalibrated import RecalibratedTaskNet
from r2snet.refine import R2SNetRefiner
from r2snet.refiner_protocol import Refiner

__all__ = ["state_from_bytes", "load_refiner"]


def state_from_bytes(data: bytes) -> dict:
    """safetensors bytes -> tensors (never pickle); ValueError if they are not safetensors."""
    from safetensors.torch import load

    try:
        return load(bytes(data))
    except Exception as e:  # safetensors raises its own error types
        raise ValueError(f"not a safetensors adapter ({len(data)} bytes): {e}") from None


def load_refiner(data: bytes | dict, base=None, **overrides) -> Refiner:
    """Adapter bytes or state dict -> a refiner of its kind. ``base``: the pre-trained R2SNet
    (model or path; None: the default weights) for the kinds that need one; ``overrides``:
    RefineConfig fields (``nms_iou``, ``precision``, ...), ignored where a kind has no such field."""
    state = state_from_bytes(data) if isinstance(data, (bytes, bytearray, memoryview)) else data
    kind = adapter_kind(state)
    if kind == "recalibrated_tasknet":
        return RecalibratedTaskNet.from_state(state, **overrides)
    if kind == "r2snet_anchored":
        # lazy: loads torch, which importing this module does not (the robot's torch-free
        # agent imports it, robot_agent/detection.py)
        from r2snet.anchored import AnchoredRefiner

        return AnchoredRefiner.from_state(state, base, **overrides)
    return R2SNetRefiner.from_state(state, base, **overrides)
