"""The operating curve, TP@BFD, door AP and class accuracy on hand-built detections with known
answers, and their bootstrap rows (perception_common/yardstick.py)."""
import numpy as np
import pytest

from perception_common.yardstick import (
    BFD_BUDGETS,
    Scored,
    bootstrap_weights,
    curve_summary,
    door_scored,
    interval,
    paired_door_ap,
    paired_tp_at_bfd,
    tp_at_bfd_with_interval,
)

N_DOORS = 100  # one closed door per image: one detection = 1 % of GT doors
DOOR = np.array([10, 10, 30, 60], np.float32)
BACKGROUND = np.array([100, 10, 120, 60], np.float32)  # overlaps no door


def _hand_built():
    """Per image one closed door; detections, in descending score (TP / BFD in % of doors):

    0.90  40 right-class doors (images 0-39)      TP 40, BFD 0
    0.85  1 phantom door                          TP 40, BFD 1
    0.80  10 right-class doors (40-49)            TP 50, BFD 1
    0.75  1 phantom door                          TP 50, BFD 2
    0.70  10 wrong-class doors (50-59): FP        TP 50, BFD 2
    0.65  2 phantom doors                         TP 50, BFD 4
    0.60  10 right-class doors (60-69)            TP 60, BFD 4
    0.58  a second box on door 0: a duplicate     (counts nowhere)
    0.55  5 phantom doors                         TP 60, BFD 9
    0.50  20 right-class doors (70-89)            TP 80, BFD 9

    Best TP at BFD <= 0.5 / 1 / 2 / 4 / 8 %: 40 / 50 / 50 / 60 / 60 -> TP@BFD 52."""
    rows = [[] for _ in range(N_DOORS)]
    for lo, hi, score, label in ((0, 40, 0.9, 0), (40, 50, 0.8, 0), (50, 60, 0.7, 1), (60, 70, 0.6, 0), (70, 90, 0.5, 0)):
        for i in range(lo, hi):
            rows[i].append((DOOR, score, label))
    for image, score in ((90, 0.85), (91, 0.75), (92, 0.65), (93, 0.65), *((94 + j, 0.55) for j in range(5))):
        rows[image].append((BACKGROUND, score, 0))
    rows[0].append((DOOR + 1, 0.58, 0))
    preds = []
    for r in rows:
        boxes = np.array([b for b, _, _ in r], np.float32).reshape(-1, 4)
        preds.append((boxes, np.array([s for _, s, _ in r], np.float32), np.array([lab for _, _, lab in r], np.int64)))
    gts = [(DOOR[None], np.array([0])) for _ in range(N_DOORS)]
    return preds, gts


def test_tp_at_bfd_hand_built():
    s = Scored.of(*_hand_built())
    assert s.tp_at_bfd_rows() == pytest.approx([40, 50, 50, 60, 60])
    assert s.tp_at_bfd_summary() == pytest.approx(52.0)
    # the same as the per-budget look-up the BFD rule uses
    assert [s.tp_at_bfd(b) for b in BFD_BUDGETS] == pytest.approx([40, 50, 50, 60, 60])
    assert s.tp_at_bfd_rows([0.0, 9.0, 100.0]) == pytest.approx([40, 80, 80])


def test_operating_curve_points():
    c = Scored.of(*_hand_built()).operating_curve()
    assert c["threshold"][0] == np.inf and c["tp"][0] == 0 and c["bfd"][0] == 0
    # one point per distinct threshold: the two phantom doors at 0.65 are one cut
    assert c["threshold"][1:] == pytest.approx([0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.6, 0.58, 0.55, 0.5])
    assert c["tp"][1:] == pytest.approx([40, 40, 50, 50, 50, 50, 60, 60, 60, 80])
    assert c["bfd"][1:] == pytest.approx([0, 1, 1, 2, 2, 4, 4, 4, 9, 9])


def test_a_tie_between_a_door_and_a_phantom_door_is_kept_together():
    preds, gts = _hand_built()
    # the phantom door at 0.85 moves to 0.9, tied with the first 40 doors: no threshold keeps
    # those doors without it, so at BFD 0 nothing is found
    preds[90] = (preds[90][0], np.array([0.9], np.float32), preds[90][2])
    assert Scored.of(preds, gts).tp_at_bfd_rows() == pytest.approx([0, 50, 50, 60, 60])


def test_class_accuracy_and_door_ap_hand_built():
    preds, gts = _hand_built()
    s = Scored.of(preds, gts)
    # 90 doors found (80 right, 10 wrong class); the duplicate on door 0 is not a second find
    assert s.class_accuracy() == pytest.approx(100.0 * 80 / 90)
    door = door_scored(preds, gts)
    # class-agnostic, the wrong-class doors are found too: 90 doors; the duplicate is an FP
    assert door.indicator.counts()["tp"] == 90 and door.class_accuracy() == 100.0
    assert 80.0 < door.map_full() < 90.0


def test_class_accuracy_rows_hand_built():
    """Per bootstrap row, each image's found doors and right labels counted as often as the
    row draws it: images 0-49 and 60-89 have the right class, 50-59 the wrong one, 90-99 no
    door found."""
    s = Scored.of(*_hand_built())
    w = np.zeros((5, N_DOORS))
    w[0] = 1.0  # the set itself: 80 of 90
    w[1, 0:10] = w[1, 50:60] = 1.0  # 10 right, 10 wrong: 50 %
    w[2, 0], w[2, 50] = 3.0, 1.0  # a right one drawn three times: 75 %
    w[3, 90:] = 1.0  # only images where no door is found: no accuracy
    w[4, 55] = 2.0  # only a wrong one: 0 %
    got = s.class_accuracy_rows(w)
    assert got[[0, 1, 2, 4]] == pytest.approx([100.0 * 80 / 90, 50.0, 75.0, 0.0]) and np.isnan(got[3])
    assert got[0] == pytest.approx(s.class_accuracy())
    figs, _ = curve_summary(s, bootstrap_weights(N_DOORS, 200, seed=0))
    assert figs["class_accuracy_lo"] < figs["class_accuracy"] < figs["class_accuracy_hi"]


def test_door_ap_counts_a_box_emitted_once_per_class_once():
    """The dual decoding emits a box twice (once per class): door AP keeps its best copy."""
    g = [(DOOR[None], np.array([1]))]
    twice = [(np.stack([DOOR, DOOR]), np.array([0.6, 0.3], np.float32), np.array([0, 1]))]
    assert door_scored(twice, g).map_full() == pytest.approx(100.0)
    assert door_scored(twice, g).indicator.counts() == {"tp": 1, "fp": 0, "bfd": 0, "duplicate": 0, "ignored": 0}
    # with the labels, the first copy takes the door with the wrong class: TP needs the class
    assert Scored.of(twice, g).tp_at_bfd_summary() == 0.0


def test_bootstrap_rows_equal_duplicated_images():
    preds, gts = _hand_built()
    s = Scored.of(preds, gts)
    rng = np.random.default_rng(3)
    w = np.zeros((1, N_DOORS))
    np.add.at(w[0], rng.integers(0, N_DOORS, N_DOORS), 1.0)
    dup_p = [preds[i] for i in range(N_DOORS) for _ in range(int(w[0, i]))]
    dup_g = [gts[i] for i in range(N_DOORS) for _ in range(int(w[0, i]))]
    assert s.tp_at_bfd_rows(weights=w)[0] == pytest.approx(Scored.of(dup_p, dup_g).tp_at_bfd_rows())
    assert s.tp_at_bfd_summary(np.ones((2, N_DOORS))) == pytest.approx([52.0, 52.0])


def test_bootstrap_interval_contains_the_estimate_and_chunks_agree():
    s = Scored.of(*_hand_built())
    w = bootstrap_weights(N_DOORS, 300, seed=1)
    figs = tp_at_bfd_with_interval(s, w)
    assert figs["tp_at_bfd"] == pytest.approx(52.0) and figs["lo"] < 52.0 < figs["hi"]
    assert s.tp_at_bfd_rows(weights=w, chunk=7) == pytest.approx(s.tp_at_bfd_rows(weights=w))


def test_paired_tp_at_bfd():
    preds, gts = _hand_built()
    a = Scored.of(preds, gts)
    w = bootstrap_weights(N_DOORS, 300, seed=2)
    assert paired_tp_at_bfd(a, a, w) == {"diff": 0.0, "lo": 0.0, "hi": 0.0}
    # b: the same detections with the wrong-class doors given the right class, ranked first:
    # it finds 10 more doors at every budget, so it is better on every resample that draws one
    better = [(p[0], np.where(p[2] == 1, 0.95, p[1]).astype(np.float32), np.zeros_like(p[2])) for p in preds]
    b = Scored.of(better, gts)
    assert b.tp_at_bfd_summary() == pytest.approx(62.0)
    d = paired_tp_at_bfd(b, a, w)
    assert d["diff"] == pytest.approx(10.0) and 0 < d["lo"] <= 10.0 <= d["hi"]
    # unpaired, the two intervals overlap: pairing is what tells them apart
    lo_b, _ = interval(b.tp_at_bfd_summary(w))
    _, hi_a = interval(a.tp_at_bfd_summary(w))
    assert lo_b < hi_a


def test_paired_door_ap_known_answers():
    """Door AP ignores the label; a detector that finds only the doors of images 0-49 (no
    phantom) has door AP = the share of the drawn doors that lie there, on every resample."""
    gts = [(DOOR[None], np.array([0])) for _ in range(N_DOORS)]
    every = [(DOOR[None], np.array([1.0 - 0.001 * i], np.float32), np.array([0])) for i in range(N_DOORS)]
    half = [p if i < 50 else (np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64))
            for i, p in enumerate(every)]
    a, b = Scored.of(every, gts), Scored.of(half, gts)
    w = bootstrap_weights(N_DOORS, 300, seed=4)
    d = paired_door_ap(a, b, w)
    # per resample: 100 - 100 x (draws of images 0-49) / (all draws)
    expected = 100.0 * w[:, 50:].sum(1) / w.sum(1)
    assert d["diff"] == pytest.approx(50.0)
    assert (d["lo"], d["hi"]) == pytest.approx(interval(expected))
    assert 0 < d["lo"] < 50.0 < d["hi"] < 100.0
    # the wrong class on every door: TP@BFD falls to 0, the door AP does not move on any resample
    relabelled = Scored.of([(p[0], p[1], 1 - p[2]) for p in every], gts)
    assert paired_door_ap(relabelled, a, w) == {"diff": 0.0, "lo": 0.0, "hi": 0.0}
    assert paired_tp_at_bfd(relabelled, a, w)["hi"] < 0


@pytest.mark.parametrize("paired", [paired_tp_at_bfd, paired_door_ap])
def test_paired_needs_the_same_images(paired):
    preds, gts = _hand_built()
    with pytest.raises(ValueError, match="same images"):
        paired(Scored.of(preds, gts), Scored.of(preds[:50], gts[:50]), bootstrap_weights(50, 10))


def test_many_resamples_over_300_frames_stay_within_memory_bounds():
    """300 frames x 40 detections, 1,000 resamples: every row finite, within [0, 100]."""
    rng = np.random.default_rng(0)
    preds, gts = [], []
    for _ in range(300):
        g = np.array([[10, 10, 30, 60], [60, 10, 80, 60]], np.float32)
        gts.append((g, np.array([0, 1])))
        xy = rng.uniform(100, 200, (38, 2))
        boxes = np.concatenate([g + rng.normal(0, 3, g.shape), np.concatenate([xy, xy + [20, 40]], 1)])
        preds.append((boxes.astype(np.float32), rng.uniform(0, 1, 40).astype(np.float32), rng.integers(0, 2, 40)))
    s = Scored.of(preds, gts)
    rows = s.tp_at_bfd_summary(bootstrap_weights(300, 1000))
    assert rows.shape == (1000,) and np.isfinite(rows).all() and (0 <= rows).all() and (rows <= 100).all()
