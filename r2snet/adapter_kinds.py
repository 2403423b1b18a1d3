"""Adapter kinds: the codes an adapter file's ``adapter.kind`` tensor (int64 [1]) holds, and
their names. A file without the tensor is a plain R2SNet adapter (kind ``r2snet``).

| kind | code | holds | runs as |
|---|---|---|---|
| ``r2snet`` | 0 | R2SNet MLPs + heads (or the whole model) | ``r2snet.refine.R2SNetRefiner`` |
| ``recalibrated_tasknet`` | 1 | threshold, class bias, k | ``r2snet.recalibrated.RecalibratedTaskNet`` |
| ``r2snet_anchored`` | 2 | the residual head + its threshold (+ optionally the image branch, ``anchored.image.*``) | ``r2snet.anchored.AnchoredRefiner`` (pre-trained R2SNet base) |

Imports nothing of ``r2snet``: every kind's module and the loader (``r2snet.adapters``) read
the codes from here.
"""
from __future__ import annotations

__all__ = ["KIND_R2SNET", "KIND_RECALIBRATED", "KIND_ANCHORED", "KIND_NAMES", "adapter_kind"]

KIND_R2SNET, KIND_RECALIBRATED, KIND_ANCHORED = 0, 1, 2
KIND_NAMES = {KIND_R2SNET: "r2snet", KIND_RECALIBRATED: "recalibrated_tasknet", KIND_ANCHORED: "r2snet_anchored"}


def adapter_kind(state: dict) -> str:
    """The kind name of an adapter state dict ("r2snet" when it carries no ``adapter.kind``)."""
    t = state.get("adapter.kind")
    code = int(t.reshape(-1)[0]) if t is not None else KIND_R2SNET
    if code not in KIND_NAMES:
        raise ValueError(f"unknown adapter kind {code}")
    return KIND_NAMES[code]
