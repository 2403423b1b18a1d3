"""The gate's rules on hand-built detections (fleet/services/gate.py)."""
import numpy as np

from fleet.services.gate import ADAPTER, RECALIBRATED, Contender, decide
from perception_common.metrics import evaluate
from perception_common.yardstick import Scored, bootstrap_weights

DOOR = np.array([[10, 10, 30, 60]], np.float32)
BG = np.array([[100, 10, 120, 60]], np.float32)
N = 20
GT = [(DOOR, np.array([0])) for _ in range(N)]


def _dets(rows):
    """rows: per image a list of (box, score, label)."""
    out = []
    for r in rows:
        if not r:
            out.append((np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64)))
            continue
        b, s, lab = zip(*r)
        out.append((np.concatenate(b), np.array(s, np.float32), np.array(lab)))
    return out


# the recalibrated TaskNet: every door, correct, at 0.6, and a phantom door at 0.7 in 5 frames
RECAL = _dets([[(DOOR, 0.6, 0), (BG, 0.7, 0)]] * 5 + [[(DOOR, 0.6, 0)]] * (N - 5))
# an adapter that is sure of half the doors and blind to the others
SURE_OF_HALF = _dets([[(DOOR, 0.9, 0)]] * (N // 2) + [[]] * (N // 2))
PERFECT = _dets([[(DOOR, 0.9, 0)]] * N)


def test_gate_refuses_a_threshold_winner_that_loses_over_the_full_curve():
    # under the paper's thresholds (TaskNet 0.75, adapter 0.5) the adapter wins 50 to 0 ...
    assert evaluate(SURE_OF_HALF, GT, 0.5)["map"] == 50.0 and evaluate(RECAL, GT, 0.75)["map"] == 0.0
    # ... over the full curve it loses 50 to 80
    adapter, recal = Scored.of(SURE_OF_HALF, GT), Scored.of(RECAL, GT)
    assert adapter.map_full() == 50.0 and recal.map_full() == 80.0
    d = decide(Contender(adapter, 0.5, "r2snet"), Contender(recal, 0.6, "recalibrated_tasknet"), None,
               bootstrap_weights(N, 200))
    assert d.register == RECALIBRATED and d.promote
    assert "recalibrated TaskNet" in d.reason and any("within the noise or worse" in r for r in d.reasons)
    assert d.figures["adapter"]["vs_recal"]["diff"] == -30.0


def test_gate_promotes_a_clear_full_curve_winner_and_checks_phantom_doors():
    perfect = Scored.of(PERFECT, GT)
    recal = Contender(Scored.of(RECAL, GT), 0.6, "recalibrated_tasknet")
    w = bootstrap_weights(N, 200)
    d = decide(Contender(perfect, 0.5, "r2snet_anchored"), recal, None, w)
    assert d.register == ADAPTER and d.promote
    # the same ranking with a phantom door above every true one: beats the floor over the
    # curve on no resample, and at its threshold it adds BFD the recalibrated TaskNet avoids
    phantom = Scored.of(_dets([[(DOOR, 0.8, 0), (BG, 0.95, 0)]] * N), GT)
    d = decide(Contender(phantom, 0.5, "r2snet_anchored"), recal, None, w)
    assert d.register == RECALIBRATED and any("too many phantom doors" in r for r in d.reasons)


def test_gate_keeps_a_champion_that_still_clears_the_bar():
    perfect = Contender(Scored.of(PERFECT, GT), 0.5, "r2snet_anchored", version=1)
    recal = Contender(Scored.of(RECAL, GT), 0.6, "recalibrated_tasknet")
    w = bootstrap_weights(N, 200)
    same = Contender(Scored.of(PERFECT, GT), 0.5, "r2snet_anchored")
    d = decide(same, recal, perfect, w)  # as good as the champion: not better, so the champion stays
    assert d.register == ADAPTER and not d.promote and "champion v1 stays" in d.reason
    worse = Contender(Scored.of(SURE_OF_HALF, GT), 0.5, "r2snet_anchored")
    d = decide(worse, recal, perfect, w)
    assert d.register == ADAPTER and not d.promote and "still beats" in d.reason
