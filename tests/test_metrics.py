"""Metrics: VOC all-point AP against hand-computed cases and against pycocotools, the R2SNet paper's
TP / FP / BFD indicators on hand-built cases, NMS against hand cases and torchvision.

Conventions that differ between VOC and COCO (and how the cross-check handles them):
- interpolation: VOC all-point area under the precision envelope vs COCO's mean of the
  envelope at 101 recall levels. The test computes the 101-point value from *our* PR curve
  (``coco_ap_101_point``) and compares it exactly with pycocotools, which checks the matching
  and the curve; the VOC all-point value is compared with a tolerance only.
- matching: VOC takes the highest-IoU GT and calls the detection FP if that GT is already
  taken; COCO takes the best still-unmatched GT. They agree when no detection overlaps two GT
  boxes at IoU >= 0.5, which the random cases guarantee by spacing the GT boxes apart.
- area ranges / maxDets: the 'all' range and a maxDets above any image's detections.
- difficult boxes: COCO has only iscrowd (with a different IoU), so difficult GT is tested on
  hand-built cases here, not against pycocotools.
"""
from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest

from perception_common import metrics
from perception_common.boxes import nms
from perception_common.samples import Sample


def _gt(boxes, labels, difficult=None):
    return (np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labels, np.int64), difficult)


def _pred(boxes, scores, labels):
    return (np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(scores, np.float32), np.asarray(labels, np.int64))


def _gt3(boxes, labels, difficult=None):
    b, lab, d = _gt(boxes, labels, difficult)
    return (b, lab) if d is None else (b, lab, np.asarray(d, bool))


# ------------------------------------------------------------------------------ VOC AP
def test_all_point_ap_hand_curve():
    # 3 GT, detections TP, FP, TP (desc score): recall 1/3, 1/3, 2/3; precision 1, 1/2, 2/3.
    # Envelope: 1 on (0, 1/3], 2/3 on (1/3, 2/3], 0 after -> AP = 1/3 + 2/9 = 5/9.
    rec = np.array([1 / 3, 1 / 3, 2 / 3])
    prec = np.array([1.0, 0.5, 2 / 3])
    assert metrics.voc_ap_all_point(rec, prec) == pytest.approx(5 / 9)
    assert metrics.voc_ap_all_point(np.zeros(0), np.zeros(0)) == 0.0


def test_average_precision_hand_built():
    gt = [_gt3([[0, 0, 10, 20], [50, 0, 60, 20]], [0, 0]), _gt3([[0, 0, 10, 20]], [1])]
    preds = [
        _pred([[0, 0, 10, 20], [50, 0, 60, 21], [100, 100, 110, 120]], [0.9, 0.8, 0.95], [0, 0, 0]),
        _pred([[0, 0, 10, 20], [0, 0, 10, 20]], [0.7, 0.6], [1, 1]),  # second one: duplicate -> FP
    ]
    out = metrics.average_precision(preds, gt)
    # closed: FP(0.95), TP, TP -> recall 0, .5, 1 precision 0, .5, 2/3 -> envelope 2/3 over all
    assert out["ap_closed"] == pytest.approx(100 * 2 / 3)
    # open: TP then FP -> AP 1
    assert out["ap_open"] == pytest.approx(100.0)
    assert out["map"] == pytest.approx((100 * 2 / 3 + 100) / 2)


def test_perfect_and_empty_predictions():
    gt = [_gt3([[0, 0, 10, 30]], [0]), _gt3([[5, 5, 15, 40]], [1])]
    perfect = [_pred(g[0], [0.9], g[1]) for g in gt]
    assert metrics.average_precision(perfect, gt)["map"] == pytest.approx(100.0)
    empty = [_pred(np.zeros((0, 4)), [], []) for _ in gt]
    assert metrics.average_precision(empty, gt)["map"] == 0.0
    # a class with no GT at all is NaN and left out of the mean
    only_closed = [_gt3([[0, 0, 10, 30]], [0])]
    out = metrics.average_precision([_pred([[0, 0, 10, 30]], [0.5], [0])], only_closed)
    assert np.isnan(out["ap_open"]) and out["map"] == pytest.approx(100.0)


def test_difficult_gt_is_ignored_voc_style():
    gt = [_gt3([[0, 0, 10, 30], [40, 0, 50, 30]], [0, 0], [False, True])]
    # a detection on the difficult door (highest score) is neither TP nor FP
    preds = [_pred([[40, 0, 50, 30], [0, 0, 10, 30]], [0.9, 0.8], [0, 0])]
    assert metrics.average_precision(preds, gt)["ap_closed"] == pytest.approx(100.0)
    ind = metrics.tp_fp_bfd(preds, gt)
    assert ind["n_gt"] == 1 and ind["tp"] == pytest.approx(100.0) and ind["bfd"] == 0.0
    # missing the difficult door costs nothing either
    assert metrics.average_precision([_pred([[0, 0, 10, 30]], [0.8], [0])], gt)["ap_closed"] == pytest.approx(100.0)


def test_images_without_gt_option():
    gt = [_gt3([[0, 0, 10, 30]], [0]), _gt3(np.zeros((0, 4)), [])]
    preds = [_pred([[0, 0, 10, 30]], [0.5], [0]), _pred([[0, 0, 10, 30]], [0.9], [0])]
    dropped = metrics.evaluate(preds, gt)
    kept = metrics.evaluate(preds, gt, drop_images_without_gt=False)
    assert dropped["map"] == pytest.approx(100.0) and dropped["bfd"] == 0.0 and dropped["n_images"] == 1
    # kept: an FP ranked first -> closed precision 1/2 at recall 1 -> AP 50; one BFD = 100 %
    assert kept["ap_closed"] == pytest.approx(50.0) and kept["bfd"] == pytest.approx(100.0)


def test_samples_are_accepted_as_ground_truth():
    img = np.zeros((40, 60, 3), np.uint8)
    s = Sample(img, [[0, 0, 10, 30]], [1])
    out = metrics.evaluate([_pred([[0, 0, 10, 30]], [0.9], [1])], [s])
    assert out["map"] == pytest.approx(100.0) and out["tp"] == pytest.approx(100.0)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="prediction entries"):
        metrics.evaluate([], [_gt3([[0, 0, 1, 1]], [0])])
    with pytest.raises(ValueError, match="finite"):
        metrics.evaluate([_pred([[0, 0, np.nan, 1]], [0.5], [0])], [_gt3([[0, 0, 1, 1]], [0])])
    with pytest.raises(ValueError, match="boxes"):
        metrics.evaluate([_pred([[0, 0, 1, 1]], [0.5, 0.4], [0])], [_gt3([[0, 0, 1, 1]], [0])])


# ------------------------------------------------------------------------ TP / FP / BFD
def test_tp_fp_bfd_hand_built():
    gt = [_gt3([[0, 0, 10, 30], [40, 0, 50, 30], [80, 0, 90, 30], [120, 0, 130, 30]], [0, 1, 0, 1])]
    preds = [_pred(
        [[0, 0, 10, 30],      # TP (closed on closed)
         [0, 0, 10, 29],      # duplicate of a matched GT: not reported
         [40, 0, 50, 30],     # FP: says closed, GT open
         [200, 0, 210, 30],   # BFD: no overlap
         [80, 0, 90, 12],     # BFD: IoU 0.4 < 0.5 with its best GT
         [120, 0, 130, 30]],  # below threshold: not counted
        [0.95, 0.9, 0.85, 0.8, 0.78, 0.5], [0, 0, 0, 1, 0, 1])]
    out = metrics.tp_fp_bfd(preds, gt, conf_threshold=0.75)
    assert out["n_gt"] == 4
    assert out["tp"] == pytest.approx(25.0)
    assert out["fp"] == pytest.approx(25.0)
    assert out["bfd"] == pytest.approx(50.0)
    assert out["duplicates"] == 1
    # without threshold the last one is a TP
    assert metrics.tp_fp_bfd(preds, gt)["tp"] == pytest.approx(50.0)


def test_tp_fp_bfd_best_gt_is_class_agnostic_and_greedy_by_confidence():
    # one GT open; the lower-scoring prediction has the right class but comes second
    gt = [_gt3([[0, 0, 10, 30]], [1])]
    preds = [_pred([[0, 0, 10, 30], [0, 0, 10, 30]], [0.6, 0.9], [1, 0])]
    out = metrics.tp_fp_bfd(preds, gt)
    assert out["fp"] == pytest.approx(100.0) and out["tp"] == 0.0 and out["duplicates"] == 1


# --------------------------------------------------------------------------- NMS
def test_nms_hand_cases():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30], [0, 0, 10, 10.5]], np.float32)
    scores = np.array([0.9, 0.8, 0.7, 0.95], np.float32)
    keep = nms(boxes, scores, 0.5)
    assert keep.tolist() == [3, 2]
    assert nms(boxes, scores, 1.0).tolist() == [3, 0, 1, 2]  # 1.0 suppresses nothing
    assert nms(np.zeros((0, 4)), np.zeros(0)).tolist() == []


def test_apply_nms_keeps_labels_aligned():
    preds = [_pred([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30]], [0.5, 0.9, 0.7], [0, 1, 0])]
    (b, s, lab), = metrics.apply_nms(preds)
    assert s.tolist() == pytest.approx([0.9, 0.7]) and lab.tolist() == [1, 0]


def test_nms_matches_torchvision():
    tv = pytest.importorskip("torchvision")
    import torch  # lazy: the only torch user here, and only where torchvision is installed

    rng = np.random.default_rng(3)
    for _ in range(20):
        n = int(rng.integers(1, 200))
        xy = rng.uniform(0, 300, (n, 2))
        wh = rng.uniform(2, 80, (n, 2))
        boxes = np.concatenate([xy, xy + wh], 1).astype(np.float32)
        scores = rng.permutation(n).astype(np.float32) / n  # distinct scores: no tie ambiguity
        for thr in (0.3, 0.5, 0.7):
            ref = tv.ops.nms(torch.from_numpy(boxes), torch.from_numpy(scores), thr).numpy()
            assert nms(boxes, scores, thr).tolist() == ref.tolist()


def test_proposal_metrics_from_normalised_rows():
    img = np.zeros((100, 200, 3), np.uint8)
    s = Sample(img, [[20, 10, 40, 90]], [0])
    # cx, cy, w, h normalised; a near copy with lower conf is suppressed by NMS
    rows = np.array([[30 / 200, 50 / 100, 20 / 200, 80 / 100, 0.9, 0.8, 0.1],
                     [31 / 200, 50 / 100, 20 / 200, 80 / 100, 0.8, 0.1, 0.7],
                     [150 / 200, 50 / 100, 20 / 200, 80 / 100, 0.5, 0.1, 0.4]], np.float32)
    out = metrics.proposal_metrics([rows], [s])
    assert out["map"] == pytest.approx(100.0) and out["map_full"] == pytest.approx(100.0)
    assert out["tp"] == pytest.approx(100.0) and out["bfd"] == 0.0  # the 0.5 one is below 0.75
    no_nms = metrics.proposal_metrics([rows], [s], nms_iou=None, conf_threshold=0.0)
    assert no_nms["duplicates"] == 1 and no_nms["bfd"] == pytest.approx(100.0)


# ------------------------------------------------------------------- vs pycocotools
def _random_case(rng, n_images=30, spaced=True):
    """GT boxes on a grid of separated cells (no detection can reach IoU 0.5 with two GTs),
    detections: jittered copies of GT (some with the wrong class) plus random clutter."""
    gts, preds = [], []
    for _ in range(n_images):
        n_gt = int(rng.integers(0, 5))
        cells = rng.choice(12, n_gt, replace=False)
        boxes = []
        for c in cells:
            x0, y0 = (c % 4) * 80 + rng.uniform(0, 20), (c // 4) * 80 + rng.uniform(0, 20)
            boxes.append([x0, y0, x0 + rng.uniform(10, 40), y0 + rng.uniform(20, 55)])
        boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
        labels = rng.integers(0, 2, n_gt)
        gts.append((boxes, labels))
        pb, ps, pl = [], [], []
        for b, lab in zip(boxes, labels):
            for _ in range(int(rng.integers(0, 4))):
                w, h = b[2] - b[0], b[3] - b[1]
                j = rng.normal(0, 0.2, 4) * np.array([w, h, w, h])
                pb.append(b + j)
                ps.append(rng.uniform())
                pl.append(lab if rng.uniform() < 0.8 else 1 - lab)
        for _ in range(int(rng.integers(0, 6))):
            xy = rng.uniform(0, 300, 2)
            pb.append(np.concatenate([xy, xy + rng.uniform(5, 50, 2)]))
            ps.append(rng.uniform())
            pl.append(int(rng.integers(0, 2)))
        preds.append(_pred(np.asarray(pb, np.float32).reshape(-1, 4), ps, pl))
    return preds, gts


def _coco_ap50(preds, gts):
    """pycocotools AP@0.5 per category, area 'all', maxDets above any image's count."""
    # lazy: pycocotools is optional (its callers pytest.importorskip it)
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, anns, dets = [], [], []
    for i, ((gb, gl), (pb, ps, pl)) in enumerate(zip(gts, preds), start=1):
        images.append({"id": i, "width": 400, "height": 400})
        for b, lab in zip(gb, gl):
            w, h = float(b[2] - b[0]), float(b[3] - b[1])
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": int(lab) + 1,
                         "bbox": [float(b[0]), float(b[1]), w, h], "area": w * h, "iscrowd": 0})
        for b, s, lab in zip(pb, ps, pl):
            dets.append({"image_id": i, "category_id": int(lab) + 1, "score": float(s),
                         "bbox": [float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])]})
    with contextlib.redirect_stdout(io.StringIO()):
        coco = COCO()
        coco.dataset = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "closed"}, {"id": 2, "name": "open"}]}
        coco.createIndex()
        res = coco.loadRes(dets) if dets else None
        ev = COCOeval(coco, res, "bbox")
        ev.params.iouThrs = np.array([0.5])
        ev.params.maxDets = [1000]
        ev.params.areaRng = [[0, 1e10]]
        ev.params.areaRngLbl = ["all"]
        ev.evaluate()
        ev.accumulate()
    prec = ev.eval["precision"][0, :, :, 0, 0]  # [recall thr, category]
    return [float(np.mean(prec[:, k])) if (prec[:, k] > -1).all() else float("nan") for k in range(2)]


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_curve_matches_pycocotools(seed):
    pytest.importorskip("pycocotools")
    rng = np.random.default_rng(seed)
    preds, gts = _random_case(rng)
    # keep the images without GT: COCO counts their detections as false positives too
    coco = _coco_ap50(preds, gts)
    voc = metrics.average_precision(preds, gts, drop_images_without_gt=False)
    for c, name in enumerate(("closed", "open")):
        rec, prec, n_pos = metrics.precision_recall_curve(preds, gts, c, drop_images_without_gt=False)
        assert n_pos > 0
        # same matching and curve: the 101-point value from our curve equals pycocotools'
        assert metrics.coco_ap_101_point(rec, prec) == pytest.approx(coco[c], abs=1e-9)
        # different interpolation: close, not equal
        assert voc[f"ap_{name}"] / 100 == pytest.approx(coco[c], abs=0.03)


def test_hand_case_matches_pycocotools():
    pytest.importorskip("pycocotools")
    gts = [(np.array([[0, 0, 10, 20], [50, 0, 60, 20]], np.float32), np.array([0, 0])),
           (np.array([[0, 0, 10, 20]], np.float32), np.array([1]))]
    preds = [_pred([[0, 0, 10, 20], [50, 0, 60, 21], [100, 100, 110, 120]], [0.9, 0.8, 0.95], [0, 0, 0]),
             _pred([[0, 0, 10, 20], [0, 0, 10, 20]], [0.7, 0.6], [1, 1])]
    coco = _coco_ap50(preds, gts)
    # closed envelope 2/3 from recall 0 to 1: 101-point = all-point = 2/3; open: 1
    assert coco == pytest.approx([2 / 3, 1.0])
    voc = metrics.average_precision(preds, gts)
    assert [voc["ap_closed"] / 100, voc["ap_open"] / 100] == pytest.approx(coco)
