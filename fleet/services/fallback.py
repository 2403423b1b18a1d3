"""The fallback: what a robot runs when no adapter clears the gate (fleet/services/gate.py).

It is the best nothing-learnt detector, chosen on the robot's own pool by TP@BFD
(perception_common/yardstick.py): the recalibrated TaskNet (r2snet/recalibrated.py) with its
single label, or the same TaskNet with the anchored adapter's dual decoding
(r2snet/anchored_decode.py: class-agnostic NMS on the TaskNet's confidence, every kept box once
per class, scored conf x P(class)) and the recalibration's class bias, when that reaches a
higher TP@BFD there. Nothing is fitted on the held-out share, so the gate judges the adapter
against it honestly.

The dual-decoded fallback is registered as an anchored adapter whose head is untrained except
for its last bias, (0, class bias): it decodes exactly as above on the robot, with the
recalibration carried beside it as in every anchored adapter.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from fleet.services.gate import Contender
from perception_common.yardstick import Scored
from r2snet.anchored_decode import decode_tasknet_dual
from r2snet.evaluation import detections
from r2snet.recalibrated import Recalibration
from r2snet.refiner_protocol import Refiner

__all__ = ["SINGLE", "DUAL", "LABELS", "dual_detections", "dual_state", "Fallback", "choose_fallback"]

SINGLE, DUAL = "recalibrated", "recalibrated_dual"
LABELS = {SINGLE: "recalibrated TaskNet", DUAL: "recalibrated TaskNet (dual decoding)"}


def dual_detections(proposals: Sequence[np.ndarray], samples: Sequence, recal: Recalibration,
                    operating_threshold: float | None = None) -> list[tuple]:
    """The TaskNet's top-k proposals, dual-decoded with the recalibration's class bias, nothing
    thresholded: (boxes, scores, labels) per frame (``decode_tasknet_dual``)."""
    out = []
    for p, s in zip(proposals, samples):
        d = decode_tasknet_dual(p, s.width, s.height, recal.k, recal.nms_iou, recal.class_bias, operating_threshold)
        out.append((d.boxes, d.scores, d.labels))
    return out


def dual_state(recal: Recalibration, threshold: float, recalibrated_state: dict) -> dict:
    """The dual-decoded fallback as an adapter file's tensors (see the module docstring)."""
    import torch

    from r2snet.anchored import AnchoredHead, head_state

    head = AnchoredHead()
    with torch.no_grad():
        head.out.bias.copy_(torch.tensor([0.0, recal.class_bias]))
    state = head_state(head, recal.k, threshold, recal.nms_iou, "dual")
    state.update({k: v for k, v in recalibrated_state.items() if k.startswith("recalibration.")})
    return state


@dataclass
class Fallback:
    """The chosen fallback: its held-out contender, the pool's TP@BFD of every candidate, and
    how to make its adapter file."""

    name: str  # SINGLE or DUAL
    contender: Contender
    pool_tp_at_bfd: dict[str, float] = field(default_factory=dict)
    make_state: Callable[[dict], dict] = field(default=lambda recalibrated_state: recalibrated_state, repr=False)
    # (samples, their proposals) -> its detections: to score it on other frames (the trusted ones)
    predict: Callable[[Sequence, Sequence[np.ndarray]], list] | None = field(default=None, repr=False)

    def contender_on(self, samples: Sequence, proposals: Sequence[np.ndarray]) -> Contender:
        """The same detector, at the same threshold, scored on other frames."""
        if self.predict is None:
            raise ValueError(f"fallback {self.name} cannot detect on other frames")
        return replace(self.contender, scored=Scored.of(self.predict(samples, proposals), samples))

    def state(self, recalibrated_state: dict) -> dict:
        """The fallback's adapter tensors, from the job's recalibrated TaskNet file."""
        return self.make_state(recalibrated_state)

    def describe(self) -> dict:
        return {"name": self.name, "label": LABELS[self.name], "pool_tp_at_bfd": self.pool_tp_at_bfd}


def choose_fallback(recal_refiner: Refiner, pool: Sequence, pool_props: Sequence[np.ndarray], test: Sequence,
                    test_props: Sequence[np.ndarray], single_heldout: Contender | None = None) -> Fallback:
    """The best nothing-learnt detector on the pool (see the module docstring) and its
    contender on the held-out share. ``recal_refiner``: the job's recalibrated TaskNet (its
    ``recalibration`` settings make the dual candidate; without them only the single label is
    a candidate); ``single_heldout``: its held-out contender when already scored."""
    single_pool = Scored.of(detections(recal_refiner, pool, pool_props), pool)
    pool_figs = {SINGLE: single_pool.tp_at_bfd_summary()}
    single = single_heldout or Contender(Scored.of(detections(recal_refiner, test, test_props), test),
                                         float(recal_refiner.operating_threshold), recal_refiner.kind)
    single = replace(single, label=LABELS[SINGLE])
    recal = recal_refiner.recalibration
    single_predict = lambda samples, props: detections(recal_refiner, samples, props)  # noqa: E731
    if recal is None or not len(pool):
        return Fallback(SINGLE, single, pool_figs, predict=single_predict)
    # as deployed: the second-class copies ranked just below the operating (F1) threshold
    thr = Scored.of(dual_detections(pool_props, pool, recal), pool).f1_threshold()
    pool_figs[DUAL] = Scored.of(dual_detections(pool_props, pool, recal, operating_threshold=thr), pool).tp_at_bfd_summary()
    if not pool_figs[DUAL] > pool_figs[SINGLE]:  # a tie keeps the simpler detector
        return Fallback(SINGLE, single, pool_figs, predict=single_predict)
    dual = Contender(Scored.of(dual_detections(test_props, test, recal, operating_threshold=thr), test), thr,
                     "r2snet_anchored", label=LABELS[DUAL])
    return Fallback(DUAL, dual, pool_figs, lambda recalibrated_state: dual_state(recal, thr, recalibrated_state),
                    lambda samples, props: dual_detections(props, samples, recal, operating_threshold=thr))
