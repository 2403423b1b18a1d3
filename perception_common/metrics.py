"""Detection metrics of the R2SNet paper, in one module used by every part of the fleet.

- ``average_precision``: Pascal VOC all-point interpolated AP at IoU 0.5, per class; mAP is
  the mean over {closed, open} x 100. Difficult ground truth is ignored VOC-style: a detection
  whose best match is a difficult box is neither a true nor a false positive, and difficult
  boxes do not count in the recall denominator.
- ``tp_fp_bfd``: the R2SNet paper's indicators, as percent of all (non-difficult) ground-truth doors.
  Predictions above the threshold, in descending confidence, each go to their highest-IoU GT
  in the image, class ignored. IoU >= 0.5 and GT unmatched: TP if the class agrees, FP (wrong
  label) otherwise, and the GT becomes matched; IoU >= 0.5 and GT already matched: duplicate,
  not reported; IoU < 0.5 (or no GT): BFD (background false detection).
- ``evaluate``: both of the above on one set of detections.
- ``detection_metrics``: the R2SNet paper's protocol on detections or raw proposals: class-agnostic
  NMS (``perception_common.boxes.nms``) then ``map_full`` over the whole curve and ``map`` /
  TP / FP / BFD on the detections with confidence >= the threshold (a truncated curve, as the
  reference evaluation does).

Inputs. ``predictions``: one entry per image, ``(boxes, scores, labels)`` with boxes pixel xyxy
float [n, 4], scores [n], labels int [n] (0 closed, 1 open). ``ground_truth``: one entry per
image, a ``perception_common.samples.Sample`` or a tuple ``(boxes, labels)`` /
``(boxes, labels, difficult)``.

Images without GT doors are dropped by default (``drop_images_without_gt=True``), as the
reference evaluation does: their detections then count nowhere. Pass False to keep them, so
their detections become false positives in AP and BFD in the indicators.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from perception_common import CLASS_NAMES, NUM_CLASSES
from perception_common.boxes import cxcywh_norm_to_xyxy, nms, pairwise_iou

IOU_THRESHOLD = 0.5
NMS_IOU = 0.5
TASKNET_CONF_THRESHOLD = 0.75  # the R2SNet paper's rho_c for the TaskNet baseline


@dataclass
class _Det:
    boxes: np.ndarray  # float32 [n, 4]
    scores: np.ndarray  # float32 [n]
    labels: np.ndarray  # int64 [n]


@dataclass
class _GT:
    boxes: np.ndarray  # float32 [m, 4]
    labels: np.ndarray  # int64 [m]
    difficult: np.ndarray  # bool [m]


def _as_det(p: Any, where: str) -> _Det:
    try:
        boxes, scores, labels = p
    except (TypeError, ValueError):
        raise ValueError(f"{where}: a prediction must be (boxes, scores, labels)") from None
    d = _Det(np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(scores, np.float32).reshape(-1),
             np.asarray(labels, np.int64).reshape(-1))
    if not (len(d.boxes) == len(d.scores) == len(d.labels)):
        raise ValueError(f"{where}: {len(d.boxes)} boxes, {len(d.scores)} scores, {len(d.labels)} labels")
    if not (np.isfinite(d.boxes).all() and np.isfinite(d.scores).all()):
        raise ValueError(f"{where}: prediction boxes and scores must be finite")
    return d


def as_ground_truth(g: Any, where: str) -> _GT:
    """A Sample or (boxes, labels[, difficult]) -> checked arrays (boxes [n, 4], labels [n],
    difficult [n]); ValueError naming ``where``."""
    if hasattr(g, "boxes") and hasattr(g, "labels"):
        boxes, labels, difficult = g.boxes, g.labels, getattr(g, "difficult", None)
    elif isinstance(g, (tuple, list)) and len(g) in (2, 3):
        boxes, labels = g[0], g[1]
        difficult = g[2] if len(g) == 3 else None
    else:
        raise ValueError(f"{where}: ground truth must be a Sample or (boxes, labels[, difficult])")
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    labels = np.asarray(labels, np.int64).reshape(-1)
    difficult = np.zeros(len(labels), bool) if difficult is None else np.asarray(difficult, bool).reshape(-1)
    if not (len(boxes) == len(labels) == len(difficult)):
        raise ValueError(f"{where}: {len(boxes)} GT boxes, {len(labels)} labels, {len(difficult)} difficult flags")
    return _GT(boxes, labels, difficult)


def prepare(predictions: Sequence, ground_truth: Sequence, drop_images_without_gt: bool) -> tuple[list[_Det], list[_GT]]:
    if len(predictions) != len(ground_truth):
        raise ValueError(f"{len(predictions)} prediction entries but {len(ground_truth)} ground-truth images")
    dets = [_as_det(p, f"image {i}") for i, p in enumerate(predictions)]
    gts = [as_ground_truth(g, f"image {i}") for i, g in enumerate(ground_truth)]
    if drop_images_without_gt:
        keep = [i for i, g in enumerate(gts) if len(g.labels) > 0]
        dets, gts = [dets[i] for i in keep], [gts[i] for i in keep]
    return dets, gts


# ------------------------------------------------------------------------------ VOC AP
def voc_ap_all_point(recall: np.ndarray, precision: np.ndarray) -> float:
    """All-point interpolated AP (VOC 2010+): area under the precision envelope, where the
    envelope at recall r is the highest precision at any recall >= r. Inputs: the cumulative
    recall / precision after each detection in descending score order."""
    mrec = np.concatenate([[0.0], np.asarray(recall, np.float64), [1.0]])
    mpre = np.concatenate([[0.0], np.asarray(precision, np.float64), [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.where(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))


def coco_ap_101_point(recall: np.ndarray, precision: np.ndarray) -> float:
    """COCO-style AP from the same curve: mean of the precision envelope sampled at recall
    0, 0.01, ..., 1 (a recall level not reached contributes 0). pycocotools computes this;
    it differs from the VOC all-point area by the sampling (used to cross-check the curve)."""
    rc = np.asarray(recall, np.float64)
    pr = np.asarray(precision, np.float64)
    if pr.size == 0:
        return 0.0
    pr = np.maximum.accumulate(pr[::-1])[::-1]
    idx = np.searchsorted(rc, np.linspace(0.0, 1.0, 101), side="left")
    q = np.where(idx < pr.size, pr[np.minimum(idx, pr.size - 1)], 0.0)
    return float(np.mean(q))


def precision_recall_curve(predictions: Sequence, ground_truth: Sequence, cls: int, iou_threshold: float = IOU_THRESHOLD,
                           drop_images_without_gt: bool = True) -> tuple[np.ndarray, np.ndarray, int]:
    """(recall [d], precision [d], n positives) of class ``cls`` with VOC matching."""
    dets, gts = prepare(predictions, ground_truth, drop_images_without_gt)
    return _pr_curve(dets, gts, cls, iou_threshold)


def _pr_curve(dets: list[_Det], gts: list[_GT], cls: int, iou_threshold: float = IOU_THRESHOLD) -> tuple[np.ndarray, np.ndarray, int]:
    """VOC matching for class ``cls`` -> (recall [d], precision [d], n positives).

    Detections of the class from all images, in descending score (stable, so ties keep image
    order), each goes to the highest-IoU GT box of the same class in its image: IoU >= the
    threshold and not difficult -> TP if that GT is unmatched, else FP; difficult -> ignored;
    lower IoU -> FP. Matching only depends on the order of detections inside one image, so it
    is done per image (``class_match_flags``) and the curve merges the images."""
    flags = class_match_flags(dets, gts, cls, iou_threshold)
    order = np.argsort(-flags.scores, kind="stable")
    tp, fp = np.cumsum(flags.tp[order]), np.cumsum(flags.fp[order])
    recall = tp / max(flags.n_pos, 1)
    precision = tp / np.maximum(tp + fp, np.finfo(np.float64).eps)
    return recall, precision, flags.n_pos


@dataclass
class ClassFlags:
    """VOC match outcome of every counted detection of one class over a set of images (the
    detections matched to difficult GT are left out): ``scores`` [d], ``tp`` / ``fp`` [d] 0/1,
    ``image`` [d] (index into the image list), ``n_pos_per_image`` [n_images]."""

    scores: np.ndarray
    tp: np.ndarray
    fp: np.ndarray
    image: np.ndarray
    n_pos_per_image: np.ndarray

    @property
    def n_pos(self) -> int:
        return int(self.n_pos_per_image.sum())


def class_match_flags(dets: list[_Det], gts: list[_GT], cls: int, iou_threshold: float = IOU_THRESHOLD) -> ClassFlags:
    """Per-image VOC matching of class ``cls`` (see ``_pr_curve``) -> ClassFlags, images in order,
    detections of one image in descending score (stable)."""
    scores, tps, fps, imgs, n_pos = [], [], [], [], []
    for i, (d, g) in enumerate(zip(dets, gts)):
        gt_boxes, gt_diff = g.boxes[g.labels == cls], g.difficult[g.labels == cls]
        n_pos.append(int((~gt_diff).sum()))
        sel = np.where(d.labels == cls)[0]
        sel = sel[np.argsort(-d.scores[sel], kind="stable")]
        tp, fp, counted = np.zeros(len(sel)), np.zeros(len(sel)), np.ones(len(sel), bool)
        iou = pairwise_iou(d.boxes[sel], gt_boxes)
        matched = np.zeros(len(gt_boxes), bool)
        for r in range(len(sel)):
            if iou.shape[1] == 0:
                fp[r] = 1
                continue
            best = int(np.argmax(iou[r]))
            if iou[r, best] < iou_threshold:
                fp[r] = 1
            elif gt_diff[best]:
                counted[r] = False  # difficult: neither TP nor FP
            elif matched[best]:
                fp[r] = 1
            else:
                tp[r], matched[best] = 1, True
        scores.append(d.scores[sel][counted])
        tps.append(tp[counted])
        fps.append(fp[counted])
        imgs.append(np.full(int(counted.sum()), i))
    cat = lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt)  # noqa: E731
    return ClassFlags(cat(scores, np.float64), cat(tps, np.float64), cat(fps, np.float64), cat(imgs, np.int64),
                      np.asarray(n_pos, np.int64))


def average_precision(predictions: Sequence, ground_truth: Sequence, iou_threshold: float = IOU_THRESHOLD,
                      drop_images_without_gt: bool = True) -> dict[str, float]:
    """VOC all-point AP per class and their mean, x100. A class without any (non-difficult)
    GT has AP NaN and is left out of the mean (NaN if no class has GT).
    -> {"map", "ap_closed", "ap_open"}"""
    dets, gts = prepare(predictions, ground_truth, drop_images_without_gt)
    return _average_precision(dets, gts, iou_threshold)


def _average_precision(dets: list[_Det], gts: list[_GT], iou_threshold: float) -> dict[str, float]:
    out = {}
    aps = []
    for c, name in enumerate(CLASS_NAMES):
        rec, prec, n_pos = _pr_curve(dets, gts, c, iou_threshold)
        ap = voc_ap_all_point(rec, prec) * 100.0 if n_pos > 0 else float("nan")
        out[f"ap_{name}"] = ap
        if n_pos > 0:
            aps.append(ap)
    out["map"] = float(np.mean(aps)) if aps else float("nan")
    return out


# ------------------------------------------------------------------------ TP / FP / BFD
def tp_fp_bfd(predictions: Sequence, ground_truth: Sequence, conf_threshold: float | None = None,
              iou_threshold: float = IOU_THRESHOLD, drop_images_without_gt: bool = True) -> dict[str, float]:
    """The R2SNet paper's TP / FP / BFD in percent of GT doors (see the module docstring).
    ``conf_threshold`` keeps predictions with score >= it (None keeps all). Predictions whose
    best GT (IoU >= threshold) is difficult are not counted, and difficult GT is not in n_gt.
    -> {"tp", "fp", "bfd", "duplicates", "n_gt"} (duplicates and n_gt are counts)."""
    dets, gts = prepare(predictions, ground_truth, drop_images_without_gt)
    return _tp_fp_bfd(dets, gts, conf_threshold, iou_threshold)


INDICATOR_KINDS = ("tp", "fp", "bfd", "duplicate", "ignored")


@dataclass
class IndicatorFlags:
    """The R2SNet paper's indicator outcome of every detection over a set of images: ``scores`` [d],
    ``kind`` [d] (index into INDICATOR_KINDS), ``image`` [d], ``n_gt`` (non-difficult GT doors).
    A detection's outcome does not depend on any threshold: thresholding only removes
    detections ranked after it in its image."""

    scores: np.ndarray
    kind: np.ndarray
    image: np.ndarray
    n_gt: int
    n_gt_per_image: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def counts(self, conf_threshold: float | None = None) -> dict[str, int]:
        keep = np.ones(len(self.scores), bool) if conf_threshold is None else self.scores >= conf_threshold
        c = np.bincount(self.kind[keep], minlength=len(INDICATOR_KINDS))
        return dict(zip(INDICATOR_KINDS, (int(v) for v in c)))


def indicator_flags(dets: list[_Det], gts: list[_GT], iou_threshold: float = IOU_THRESHOLD) -> IndicatorFlags:
    """Class-agnostic greedy matching of every detection (see ``tp_fp_bfd``) -> IndicatorFlags."""
    tp, fp, bfd, dup, ign = range(len(INDICATOR_KINDS))
    scores, kinds, imgs = [], [], []
    for i, (d, g) in enumerate(zip(dets, gts)):
        order = np.argsort(-d.scores, kind="stable")
        kind = np.full(len(order), bfd, np.int64)
        if len(g.labels):
            iou = pairwise_iou(d.boxes[order], g.boxes)
            matched = np.zeros(len(g.labels), bool)
            for r, j in enumerate(order):
                best = int(np.argmax(iou[r]))
                if iou[r, best] < iou_threshold:
                    continue
                if g.difficult[best]:
                    kind[r] = ign
                elif matched[best]:
                    kind[r] = dup
                else:
                    matched[best] = True
                    kind[r] = tp if d.labels[j] == g.labels[best] else fp
        scores.append(d.scores[order])
        kinds.append(kind)
        imgs.append(np.full(len(order), i))
    cat = lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt)  # noqa: E731
    per_image = np.array([int((~g.difficult).sum()) for g in gts], np.int64)
    return IndicatorFlags(cat(scores, np.float64), cat(kinds, np.int64), cat(imgs, np.int64), int(per_image.sum()), per_image)


def _tp_fp_bfd(dets: list[_Det], gts: list[_GT], conf_threshold: float | None, iou_threshold: float) -> dict[str, float]:
    flags = indicator_flags(dets, gts, iou_threshold)
    c = flags.counts(conf_threshold)
    n_gt = flags.n_gt
    pct = (lambda v: 100.0 * v / n_gt) if n_gt > 0 else (lambda v: float("nan"))
    return {"tp": pct(c["tp"]), "fp": pct(c["fp"]), "bfd": pct(c["bfd"]), "duplicates": c["duplicate"], "n_gt": n_gt}


# -------------------------------------------------------------------------- combined
def evaluate(predictions: Sequence, ground_truth: Sequence, conf_threshold: float | None = None,
             iou_threshold: float = IOU_THRESHOLD, drop_images_without_gt: bool = True) -> dict[str, float]:
    """AP and TP / FP / BFD of ``predictions`` as given (no NMS here), keeping only scores >=
    ``conf_threshold`` when it is set (AP then covers a truncated curve).
    -> {"map", "ap_closed", "ap_open", "tp", "fp", "bfd", "duplicates", "n_gt", "n_images"}"""
    dets, gts = prepare(predictions, ground_truth, drop_images_without_gt)
    if conf_threshold is not None:
        dets = [_Det(d.boxes[m], d.scores[m], d.labels[m]) for d in dets for m in [d.scores >= conf_threshold]]
    out = _average_precision(dets, gts, iou_threshold)
    out.update(_tp_fp_bfd(dets, gts, None, iou_threshold))
    out["n_images"] = len(gts)
    return out


def apply_nms(predictions: Sequence, nms_iou: float = NMS_IOU) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Class-agnostic NMS on every image's (boxes, scores, labels)."""
    out = []
    for i, p in enumerate(predictions):
        d = _as_det(p, f"image {i}")
        keep = nms(d.boxes, d.scores, nms_iou)
        out.append((d.boxes[keep], d.scores[keep], d.labels[keep]))
    return out


def detections_from_proposals(proposals: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Proposal rows [N, 7] ``[cx, cy, w, h, conf, p_closed, p_open]`` (normalised) ->
    (pixel xyxy [N, 4], conf [N], label [N] = argmax of the class scores)."""
    p = np.asarray(proposals, np.float32).reshape(-1, 7)
    return cxcywh_norm_to_xyxy(p[:, :4], width, height), p[:, 4].copy(), np.argmax(p[:, 5:7], axis=1).astype(np.int64)


def detection_metrics(predictions: Sequence, ground_truth: Sequence, conf_threshold: float = TASKNET_CONF_THRESHOLD,
                      nms_iou: float | None = NMS_IOU, iou_threshold: float = IOU_THRESHOLD,
                      drop_images_without_gt: bool = True) -> dict[str, float]:
    """The R2SNet paper's protocol: class-agnostic NMS (skipped if ``nms_iou`` is None), then
    ``map_full`` on all remaining detections and ``map`` / ``tp`` / ``fp`` / ``bfd`` on those
    with score >= ``conf_threshold``.
    -> {"map", "map_full", "ap_closed", "ap_open", "ap_closed_full", "ap_open_full", "tp",
        "fp", "bfd", "duplicates", "n_gt", "n_images", "conf_threshold"}"""
    dets = apply_nms(predictions, nms_iou) if nms_iou is not None else list(predictions)
    full = evaluate(dets, ground_truth, None, iou_threshold, drop_images_without_gt)
    out = evaluate(dets, ground_truth, conf_threshold, iou_threshold, drop_images_without_gt)
    out["map_full"] = full["map"]
    out["ap_closed_full"] = full["ap_closed"]
    out["ap_open_full"] = full["ap_open"]
    out["conf_threshold"] = conf_threshold
    return out


def proposal_metrics(proposals: Sequence[np.ndarray], samples: Sequence, conf_threshold: float = TASKNET_CONF_THRESHOLD,
                     nms_iou: float | None = NMS_IOU, drop_images_without_gt: bool = True) -> dict[str, float]:
    """``detection_metrics`` on raw TaskNet proposals ([N, 7] per image) against Samples
    (their image size converts the normalised boxes back to pixels)."""
    if len(proposals) != len(samples):
        raise ValueError(f"{len(proposals)} proposal arrays but {len(samples)} samples")
    preds = [detections_from_proposals(p, s.width, s.height) for p, s in zip(proposals, samples)]
    return detection_metrics(preds, samples, conf_threshold, nms_iou, drop_images_without_gt=drop_images_without_gt)


__all__ = [
    "IOU_THRESHOLD", "NMS_IOU", "TASKNET_CONF_THRESHOLD", "NUM_CLASSES",
    "voc_ap_all_point", "coco_ap_101_point", "precision_recall_curve", "average_precision", "tp_fp_bfd", "evaluate",
    "as_ground_truth", "apply_nms", "detections_from_proposals", "detection_metrics", "proposal_metrics",
    "ClassFlags", "class_match_flags", "IndicatorFlags", "indicator_flags", "INDICATOR_KINDS", "prepare",
]
