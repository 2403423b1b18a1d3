"""The fallback is chosen on the pool by TP@BFD (fleet/services/fallback.py)."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from fleet.services.fallback import DUAL, SINGLE, choose_fallback, dual_detections, dual_state
from r2snet.anchored import N_FEATURES, head_from_state
from r2snet.recalibrated import RecalibratedTaskNet, Recalibration

W = H = 100
DOOR = np.array([[10, 10, 30, 60]], np.float32)


def _frame(phantom_class: tuple[float, float]):
    """A frame with a closed door and a phantom door ranked above it. Proposals are
    (cx, cy, w, h normalised, conf, p_closed, p_open)."""
    door = [0.2, 0.35, 0.2, 0.5, 0.8, 0.95, 0.05]
    phantom = [0.7, 0.35, 0.2, 0.5, 0.9, *phantom_class]
    sample = SimpleNamespace(boxes=DOOR, labels=np.array([0]), difficult=None, width=W, height=H,
                             image=np.zeros((H, W, 3), np.uint8))
    return sample, np.array([door, phantom], np.float32)


def _pool(phantom_class, n=20):
    frames = [_frame(phantom_class) for _ in range(n)]
    return [f[0] for f in frames], [f[1] for f in frames]


def test_the_dual_decoding_wins_when_it_ranks_unsure_phantom_doors_below_the_doors():
    # the phantom door's class is a coin toss: the single label ranks it first (conf 0.9), the
    # dual decoding scores it 0.9 x 0.5, below the door's 0.8 x 0.95
    pool, pool_props = _pool((0.5, 0.5))
    test, test_props = _pool((0.5, 0.5), 8)
    recal = RecalibratedTaskNet(Recalibration(threshold=0.5))
    fb = choose_fallback(recal, pool, pool_props, test, test_props)
    assert fb.name == DUAL and fb.pool_tp_at_bfd == {SINGLE: 0.0, DUAL: 100.0}
    assert fb.contender.scored.tp_at_bfd_summary() == 100.0 and fb.contender.kind == "r2snet_anchored"
    assert fb.describe()["label"] == "recalibrated TaskNet (dual decoding)"


def test_a_tie_keeps_the_single_label():
    pool, pool_props = _pool((0.95, 0.05))  # the phantom door is as sure of its class as the door
    recal_state = Recalibration(threshold=0.5).to_state()
    fb = choose_fallback(RecalibratedTaskNet(Recalibration(threshold=0.5)), pool, pool_props, pool[:5], pool_props[:5])
    assert fb.name == SINGLE and fb.pool_tp_at_bfd[SINGLE] == fb.pool_tp_at_bfd[DUAL] == 0.0
    assert fb.state(recal_state) is recal_state and fb.contender.label == "recalibrated TaskNet"


def test_dual_detections_emit_every_box_once_per_class():
    (sample, props) = _frame((0.5, 0.5))
    [(boxes, scores, labels)] = dual_detections([props], [sample], Recalibration(class_bias=0.0))
    assert len(boxes) == 4 and sorted(labels.tolist()) == [0, 0, 1, 1]
    assert scores[0] == pytest.approx(0.8 * 0.95, rel=1e-5) and labels[0] == 0


def test_the_dual_fallback_is_an_anchored_adapter_that_adds_only_the_class_bias():
    recal = Recalibration(threshold=0.4, class_bias=-0.75)
    state = dual_state(recal, 0.33, recal.to_state())
    head, settings = head_from_state(state)
    assert settings["decoding"] == "dual" and settings["threshold"] == pytest.approx(0.33) and settings["k"] == recal.k
    with torch.no_grad():
        r = head(torch.randn(3, 5, N_FEATURES))
    assert torch.equal(r[..., 0], torch.zeros(3, 5)) and torch.allclose(r[..., 1], torch.full((3, 5), -0.75))
    assert float(state["recalibration.class_bias"][0]) == -0.75  # the robot's recalibration rides along
