"""The gate's rules on hand-built detections (fleet/services/gate.py)."""
import numpy as np
import pytest

from fleet.services.gate import ADAPTER, RECALIBRATED, Contender, Trusted, decide, floor_failure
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


def _recal(rows=RECAL, gt=GT):
    return Contender(Scored.of(rows, gt), 0.6, "recalibrated_tasknet")


def test_gate_refuses_a_threshold_winner_whose_full_curve_is_worse_beyond_the_noise():
    # under the R2SNet paper's thresholds (TaskNet 0.75, adapter 0.5) the adapter wins 50 to 0 ...
    assert evaluate(SURE_OF_HALF, GT, 0.5)["map"] == 50.0 and evaluate(RECAL, GT, 0.75)["map"] == 0.0
    # ... and on the curve (TP@BFD 50 against 0: every door of the recalibrated TaskNet comes
    # after a phantom door in a quarter of the frames), but over the full curve it loses 50 to 80
    adapter, recal = Scored.of(SURE_OF_HALF, GT), Scored.of(RECAL, GT)
    assert adapter.map_full() == 50.0 and recal.map_full() == 80.0
    assert adapter.tp_at_bfd_summary() == 50.0 and recal.tp_at_bfd_summary() == 0.0
    d = decide(Contender(adapter, 0.5, "r2snet"), _recal(), None, bootstrap_weights(N, 200))
    assert d.register == RECALIBRATED and d.promote
    assert "no adapter beats the recalibrated TaskNet" in d.reason and "full-curve mAP worse beyond the noise" in d.reason
    assert d.figures["adapter_vs_fallback"]["map_full"]["diff"] == -30.0
    assert d.figures["adapter_vs_fallback"]["tp_at_bfd"]["diff"] == 50.0


# 40 frames, one door each; the fallback finds half the doors first with the right class, the
# other half with the wrong one (TP@BFD 50, mAP 50)
N2 = 40
GT2 = [(DOOR, np.array([0])) for _ in range(N2)]
HALF_RIGHT = _dets([[(DOOR, 0.9, 0)]] * (N2 // 2) + [[(DOOR, 0.8, 1)]] * (N2 // 2))
# every door with the right class, but a phantom door above them in a quarter of the frames:
# mAP 80 (10 false before 40 true), while no threshold keeps a door with BFD <= 8 %: TP@BFD 0
PHANTOM_FIRST = _dets([[(DOOR, 0.9, 0), (BG, 0.95, 0)]] * (N2 // 4) + [[(DOOR, 0.9, 0)]] * (N2 - N2 // 4))


def test_gate_refuses_a_full_curve_winner_that_loses_on_the_operating_curve_and_says_why():
    adapter, fallback = Scored.of(PHANTOM_FIRST, GT2), Scored.of(HALF_RIGHT, GT2)
    assert adapter.map_full() == pytest.approx(80.0) and fallback.map_full() == pytest.approx(50.0)
    assert adapter.tp_at_bfd_summary() == 0.0 and fallback.tp_at_bfd_summary() == 50.0
    d = decide(Contender(adapter, 0.5, "r2snet_anchored"), _recal(HALF_RIGHT, GT2), None, bootstrap_weights(N2, 300))
    assert d.register == RECALIBRATED and d.promote
    paired = d.figures["adapter_vs_fallback"]
    assert paired["map_full"]["lo"] > 0 and paired["tp_at_bfd"]["hi"] < 0  # wins over the curve, loses at the threshold
    assert "TP@BFD within the noise or worse" in d.reason and "full-curve mAP higher" in d.reason
    assert "TP@BFD 0.0 vs 50.0" in d.reason


def test_gate_promotes_an_operating_curve_winner_and_records_its_figures():
    adapter = Scored.of(_dets([[(DOOR, 0.9, 0)]] * N2), GT2)  # every door, right class, no phantom door
    d = decide(Contender(adapter, 0.5, "r2snet_anchored"), _recal(HALF_RIGHT, GT2), None, bootstrap_weights(N2, 300))
    assert d.register == ADAPTER and d.promote and "at the operating curve (TP@BFD)" in d.reason
    a, f = d.figures["adapter"], d.figures["fallback"]
    assert a["tp_at_bfd"] == 100.0 and a["tp_at_bfd_lo"] == 100.0 and f["tp_at_bfd"] == 50.0
    assert f["tp_at_bfd_lo"] < 50.0 < f["tp_at_bfd_hi"]
    assert a["tp_at_budget"] == {"0.5": 100.0, "1.0": 100.0, "2.0": 100.0, "4.0": 100.0, "8.0": 100.0}
    assert a["door_ap"] == 100.0 and f["door_ap"] == 100.0  # class-agnostic, the fallback finds every door too
    assert f["map_full"] == pytest.approx(50.0) and f["class_accuracy"] == 50.0
    assert d.figures["adapter_vs_fallback"]["tp_at_bfd"]["lo"] > 0


def test_gate_keeps_a_champion_that_still_clears_the_bar():
    perfect = Contender(Scored.of(PERFECT, GT), 0.5, "r2snet_anchored", version=1)
    w = bootstrap_weights(N, 200)
    same = Contender(Scored.of(PERFECT, GT), 0.5, "r2snet_anchored")
    d = decide(same, _recal(), perfect, w)  # as good as the champion: not better, so the champion stays
    assert d.register == ADAPTER and not d.promote and "champion v1 stays" in d.reason
    assert d.figures["champion"]["version"] == 1 and d.figures["champion_vs_fallback"]["wins"]
    worse = Contender(Scored.of(_dets([[(DOOR, 0.9, 0), (BG, 0.95, 0)]] * N), GT), 0.5, "r2snet_anchored")
    d = decide(worse, _recal(), perfect, w)
    assert d.register == ADAPTER and not d.promote and "still beats" in d.reason and "adapter refused" in d.reason


def test_decide_leaves_the_callers_contenders_unchanged():
    adapter = Contender(Scored.of(PERFECT, GT), 0.5, "r2snet_anchored")
    decide(adapter, _recal(), None, bootstrap_weights(N, 50))
    assert adapter.label == ""


# issue #21: a garbage upload (its "doors" on the background) made the old champion look
# worthless on its own held-out share; the detectors fitted on it kept nothing
GARBAGE_GT = [(BG, np.array([0])) for _ in range(N)]
ON_BG = _dets([[(BG, 0.9, 0)]] * N)  # what an adapter learns from the garbage
KEEPS_NOTHING = float(np.nextafter(1.0, 2.0))  # Scored.f1_threshold() with no true positive


def _champion(rows=PERFECT, gt=GT):
    return Contender(Scored.of(rows, gt), 0.5, "r2snet_anchored", version=1)


def _trusted(adapter_rows, fallback_rows=RECAL, fallback_threshold=0.6):
    """The contenders on the robot's trusted frames (the real doors of its first upload)."""
    return Trusted(Contender(Scored.of(adapter_rows, GT), 0.5, "r2snet_anchored"),
                   Contender(Scored.of(fallback_rows, GT), fallback_threshold, "recalibrated_tasknet"),
                   _champion(), bootstrap_weights(N, 200, 1))


def test_the_quality_floor_refuses_a_detector_that_keeps_nothing():
    assert floor_failure(_recal()) is None
    assert "keeps no detection" in floor_failure(Contender(Scored.of(RECAL, GT), KEEPS_NOTHING, "recalibrated_tasknet"))
    assert "keeps no detection" in floor_failure(Contender(Scored.of(RECAL, GT), 0.95, "recalibrated_tasknet"))
    assert "keeps no door" in floor_failure(Contender(Scored.of(ON_BG, GT), 0.5, "r2snet_anchored"))
    wrong_class = _dets([[(DOOR, 0.9, 1)]] * N)  # where the doors are, if not what they are
    assert floor_failure(Contender(Scored.of(wrong_class, GT), 0.5, "recalibrated_tasknet")) is None
    # TP@BFD 0 alone is not below the floor: every door found, a phantom door in a quarter of the frames
    assert Scored.of(RECAL, GT).tp_at_bfd_summary() == 0.0 and floor_failure(_recal()) is None


def test_a_fallback_that_keeps_nothing_never_replaces_the_champion():
    w = bootstrap_weights(N, 200)
    blind = Contender(Scored.of(RECAL, GARBAGE_GT), KEEPS_NOTHING, "recalibrated_tasknet")
    adapter = Contender(Scored.of(ON_BG, GARBAGE_GT), KEEPS_NOTHING, "r2snet_anchored")
    d = decide(adapter, blind, _champion(PERFECT, GARBAGE_GT), w)  # no trusted frames: the floor alone
    assert not d.promote and d.register == ADAPTER and "champion v1 stays" in d.reason
    assert "keeps no detection" in d.figures["floor"][RECALIBRATED] and "keeps no detection" in d.figures["floor"][ADAPTER]
    d = decide(adapter, blind, None, w)  # nothing to keep: nothing is promoted
    assert not d.promote and "no detector clears the quality floor" in d.reason


def test_a_garbage_upload_does_not_replace_a_better_champion():
    # on the garbage share the adapter that learnt the background "beats" everything ...
    w = bootstrap_weights(N, 200)
    adapter = Contender(Scored.of(ON_BG, GARBAGE_GT), 0.5, "r2snet_anchored")
    fallback = Contender(Scored.of(RECAL, GARBAGE_GT), 0.6, "recalibrated_tasknet")
    champion = _champion(PERFECT, GARBAGE_GT)
    assert decide(adapter, fallback, champion, w).promote  # judged on the new share alone: promoted
    # ... but on the trusted frames it finds no door: the champion stays
    d = decide(adapter, fallback, champion, w, _trusted(ON_BG))
    assert not d.promote and "champion v1 stays" in d.reason
    assert d.figures["trusted"]["n_images"] == N and not d.figures["trusted"]["adapter_vs_champion"]["holds"]
    assert any("trusted frames" in r and "below the quality floor" in r for r in d.reasons)


def test_the_gate_keeps_a_better_champion_against_a_worse_second_round():
    # the second round's adapter wins on its own share, but on the trusted frames it is
    # sure of only half the doors the champion finds: worse beyond the noise
    w = bootstrap_weights(N, 200)
    adapter = Contender(Scored.of(PERFECT, GT), 0.5, "r2snet_anchored")
    champion = _champion(SURE_OF_HALF, GT)  # how the champion looks on the new share
    assert decide(adapter, _recal(), champion, w).promote
    d = decide(adapter, _recal(), champion, w, _trusted(SURE_OF_HALF))
    assert not d.promote and "champion v1 stays" in d.reason
    assert d.figures["trusted"]["adapter_vs_champion"]["tp_at_bfd"]["hi"] < 0


def test_a_candidate_that_holds_on_the_trusted_frames_is_promoted():
    w = bootstrap_weights(N, 200)
    d = decide(Contender(Scored.of(PERFECT, GT), 0.5, "r2snet_anchored"), _recal(), _champion(SURE_OF_HALF, GT), w,
               _trusted(PERFECT))
    assert d.promote and d.register == ADAPTER and "holds on the trusted frames" in d.reason
    assert d.figures["trusted"]["adapter_vs_champion"]["holds"]
