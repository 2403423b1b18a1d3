"""Adapter files of every kind, and the one loader the robot agent and the gate use.

An adapter is a safetensors file whose ``adapter.kind`` tensor (int64 [1]) says what it holds;
a file without it is a plain R2SNet adapter (the paper's heads, ``r2snet.refine.Refiner``):

| kind | code | holds | runs as |
|---|---|---|---|
| ``r2snet`` | 0 | R2SNet MLPs + heads (or the whole model) | ``r2snet.refine.Refiner`` |
| ``recalibrated_tasknet`` | 1 | threshold, class bias, k | ``r2snet.recalibrated.RecalibratedTaskNet`` |
| ``r2snet_anchored`` | 2 | the residual head + its threshold | ``r2snet.anchored.AnchoredRefiner`` (pre-trained R2SNet base) |

Every loaded refiner has ``refine(image, proposals)``, ``refine_batch``, ``detect``, a ``kind``
name, an ``operating_threshold`` (None: the caller's) and ``recalibration`` (the robot's
recalibrated TaskNet when the file carries one, else None).
"""
from __future__ import annotations

KIND_R2SNET, KIND_RECALIBRATED, KIND_ANCHORED = 0, 1, 2
KIND_NAMES = {KIND_R2SNET: "r2snet", KIND_RECALIBRATED: "recalibrated_tasknet", KIND_ANCHORED: "r2snet_anchored"}


def adapter_kind(state: dict) -> str:
    """The kind name of an adapter state dict ("r2snet" when it carries no ``adapter.kind``)."""
    t = state.get("adapter.kind")
    code = int(t.reshape(-1)[0]) if t is not None else KIND_R2SNET
    if code not in KIND_NAMES:
        raise ValueError(f"unknown adapter kind {code}")
    return KIND_NAMES[code]


def state_from_bytes(data: bytes) -> dict:
    """safetensors bytes -> tensors (never pickle); ValueError if they are not safetensors."""
    # lazy: loads safetensors, which importing this module does not
    from safetensors.torch import load

    try:
        return load(bytes(data))
    except Exception as e:  # safetensors raises its own error types
        raise ValueError(f"not a safetensors adapter ({len(data)} bytes): {e}") from None


def load_refiner(data: bytes | dict, base=None, **overrides):
    """Adapter bytes or state dict -> a refiner of its kind. ``base``: the pre-trained R2SNet
    (model or path; None: the default weights) for the kinds that need one; ``overrides``:
    RefineConfig fields (``nms_iou``, ``precision``, ...), ignored where a kind has no such field."""
    # lazy: r2snet.recalibrated imports this module (an import cycle)
    from r2snet.recalibrated import Recalibration, RecalibratedTaskNet

    state = state_from_bytes(data) if isinstance(data, (bytes, bytearray, memoryview)) else data
    kind = adapter_kind(state)
    if kind == "recalibrated_tasknet":
        refiner = RecalibratedTaskNet.from_state(state, **overrides)
    elif kind == "r2snet_anchored":
        # lazy: loads numpy and torch, which importing this module does not
        from r2snet.anchored import AnchoredRefiner

        refiner = AnchoredRefiner.from_state(state, base, **overrides)
    else:
        # lazy: loads numpy, which importing this module does not
        from r2snet.refine import Refiner

        refiner = Refiner.from_state(state, base, **overrides)
    # every kind may carry the robot's recalibrated TaskNet, so the robot can report all three
    refiner.recalibration = Recalibration.from_state(state) if "recalibration.threshold" in state else None
    return refiner
