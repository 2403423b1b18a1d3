"""The yardstick: bootstrap mAP, operating point, BFD at the same TP rate."""
import numpy as np
import pytest

from perception_common.metrics import average_precision, tp_fp_bfd
from perception_common.yardstick import Scored, bootstrap_weights, interval, mean_interval, paired_difference


def _random_case(seed: int, n_images: int = 12):
    rng = np.random.default_rng(seed)
    preds, gts = [], []
    for _ in range(n_images):
        m = int(rng.integers(1, 4))
        xy = rng.uniform(0, 200, (m, 2))
        g = np.concatenate([xy, xy + rng.uniform(20, 60, (m, 2))], 1).astype(np.float32)
        gl = rng.integers(0, 2, m)
        n = int(rng.integers(0, 6))
        src = g[rng.integers(0, m, n)] + rng.normal(0, 8, (n, 4)).astype(np.float32)
        preds.append((src, rng.uniform(0, 1, n).astype(np.float32), rng.integers(0, 2, n)))
        gts.append((g, gl))
    return preds, gts


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_map_and_indicators_agree_with_metrics(seed):
    preds, gts = _random_case(seed)
    s = Scored.of(preds, gts)
    assert s.map_full() == pytest.approx(average_precision(preds, gts)["map"], abs=1e-9)
    ref = tp_fp_bfd(preds, gts, 0.4)
    got = s.indicators(0.4)
    assert (got["tp"], got["fp"], got["bfd"]) == pytest.approx((ref["tp"], ref["fp"], ref["bfd"]))


def test_bootstrap_row_equals_duplicated_images():
    """A weight row is the same as evaluating the resample with its images repeated."""
    preds, gts = _random_case(3, 8)
    s = Scored.of(preds, gts)
    w = np.array([[2, 0, 1, 0, 3, 1, 0, 1]], float)
    dup_p = [preds[i] for i in range(8) for _ in range(int(w[0, i]))]
    dup_g = [gts[i] for i in range(8) for _ in range(int(w[0, i]))]
    assert s.map_full(w)[0] == pytest.approx(average_precision(dup_p, dup_g)["map"], abs=1e-9)
    ones = np.ones((1, 8))
    assert s.map_full(ones)[0] == pytest.approx(s.map_full())


def test_bootstrap_interval_hand_case():
    """Hand-built: every image holds one door of each class; the detector finds them all on half
    the images (AP 1 there) and finds nothing on the other half. The full set's mAP is 50; the
    interval must contain it, be strictly inside (0, 100) and shrink with more images."""
    def case(n):
        preds, gts = [], []
        for i in range(n):
            g = np.array([[0, 0, 10, 20], [50, 0, 60, 20]], np.float32)
            gts.append((g, np.array([0, 1])))
            preds.append((g, np.array([0.9, 0.8], np.float32), np.array([0, 1])) if i % 2 == 0
                         else (np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64)))
        return Scored.of(preds, gts)

    small, large = case(20), case(200)
    assert small.map_full() == pytest.approx(50.0)
    lo_s, hi_s = interval(small.map_full(bootstrap_weights(20, 500, seed=1)))
    lo_l, hi_l = interval(large.map_full(bootstrap_weights(200, 500, seed=1)))
    assert 0 < lo_s < 50 < hi_s < 100
    assert lo_s < lo_l < 50 < hi_l < hi_s
    # recall on a resample = the share of drawn images that are "found": binomial, sd 50/sqrt(n)
    assert hi_l - lo_l == pytest.approx(2 * 1.96 * 50 / np.sqrt(200), rel=0.25)


def test_paired_difference_of_identical_detectors_is_zero():
    preds, gts = _random_case(4)
    a = Scored.of(preds, gts)
    d = paired_difference(a, a, bootstrap_weights(a.n_images, 100))
    assert d == {"diff": 0.0, "lo": 0.0, "hi": 0.0}


def test_mean_interval_of_constant_envs():
    assert mean_interval([np.full(10, 40.0), np.full(10, 60.0)]) == (50.0, 50.0)


def test_f1_threshold_and_bfd_at_tp_hand_built():
    # one image, two doors; detections: TP 0.9, BFD 0.8, TP 0.7, BFD 0.6
    g = np.array([[0, 0, 10, 20], [50, 0, 60, 20]], np.float32)
    far = np.array([[100, 100, 110, 120]], np.float32)
    boxes = np.concatenate([g[:1], far, g[1:], far + 30])
    preds = [(boxes, np.array([0.9, 0.8, 0.7, 0.6], np.float32), np.array([0, 0, 1, 0]))]
    s = Scored.of(preds, [(g, np.array([0, 1]))])
    # F1 per cut: 0.9 -> 2/3, 0.8 -> 1/2, 0.7 -> 4/5, 0.6 -> 2/3
    thr = s.f1_threshold()
    assert thr == pytest.approx(0.7)
    assert s.indicators(thr) == pytest.approx({"tp": 100.0, "fp": 0.0, "bfd": 50.0, "threshold": 0.7})
    assert s.bfd_at_tp(50.0) == pytest.approx(0.0)  # the 0.9 cut: one TP, no BFD
    assert s.bfd_at_tp(100.0) == pytest.approx(50.0)
    assert np.isnan(s.bfd_at_tp(150.0))


def test_tp_at_bfd_and_the_bfd_rule():
    g = np.array([[0, 0, 10, 20], [50, 0, 60, 20]], np.float32)
    far = np.array([[100, 100, 110, 120]], np.float32)
    gt = [(g, np.array([0, 1]))]
    boxes = np.concatenate([g[:1], far, g[1:], far + 30])
    a = Scored.of([(boxes, np.array([0.9, 0.8, 0.7, 0.6], np.float32), np.array([0, 0, 1, 0]))], gt)
    assert a.tp_at_bfd(0.0) == pytest.approx(50.0)
    assert a.tp_at_bfd(50.0) == pytest.approx(100.0)
    # b finds both doors before any background box: no higher BFD at a's TP, so a is refused
    b = Scored.of([(boxes, np.array([0.9, 0.5, 0.8, 0.4], np.float32), np.array([0, 0, 1, 0]))], gt)
    ok, figs = a.bfd_no_worse_than(b, a.f1_threshold())
    assert not ok and figs["other_bfd_at_tp"] == pytest.approx(0.0)
    ok, _ = b.bfd_no_worse_than(a, b.f1_threshold())
    assert ok
