"""The honest yardstick for a robot's detector: full-curve mAP with a bootstrap interval, an
operating point chosen on the robot's own data, and BFD compared at the same TP rate.

Why: a fixed confidence threshold (the R2SNet paper's TaskNet at 0.75) caps the TaskNet's recall
under domain shift, so any rescoring method looks better against it. The comparison that
matters to a robot is against the TaskNet with its own per-robot operating point, over the
whole precision-recall curve, on enough frames to tell the methods apart.

- ``Scored.of(predictions, ground_truth)``: the VOC / indicator match outcome of every
  detection, computed once (``perception_common.metrics``); everything below reuses it.
- ``Scored.map_full(weights)``: mAP x100 over the whole curve, for one image set or for B
  bootstrap resamples at once (``weights`` [B, n_images] = how often each image is drawn).
- ``bootstrap_weights``: seeded resamples of the test images (with replacement).
- ``interval`` / ``paired_difference``: 95 % percentile intervals of one method's mAP and of
  the difference of two methods on the SAME resamples (paired: the frame-to-frame variation
  both methods share cancels).
- ``operating_threshold``: the confidence threshold that maximises F1 (precision: TP over all
  kept detections; recall: TP over GT doors; TP needs the right class) on the robot's own data.
- ``Scored.indicators(threshold)``: TP / FP / BFD in % of GT doors at a threshold, and
  ``Scored.bfd_at_tp(tp)``: the lowest BFD this detector reaches with at least that TP rate.
- The operating curve, the primary figure for a robot (it acts on the detections above its
  threshold): ``Scored.operating_curve()`` sweeps the confidence threshold and gives at every
  cut TP (right class, IoU >= 0.5, the indicators' greedy matching) and BFD (detections on
  background, "phantom doors"), both in % of GT doors. ``Scored.tp_at_bfd_summary(weights)``:
  **TP@BFD**, the mean over the BFD budgets ``BFD_BUDGETS`` of the best TP rate reached with
  BFD <= the budget (the FROC "competition performance metric" of medical detection, LUNA16:
  mean sensitivity at fixed false-positive budgets), for the set itself or per bootstrap row;
  ``paired_tp_at_bfd`` its paired difference (``paired_door_ap``: that of the door AP). A
  detection's outcome does not depend on the threshold, so one matching pass serves every
  threshold and every resample.
- ``door_scored``: the same detections class-agnostic, one per box (the copies of a box that
  the dual decoding emits once per class collapse to the best-scored one): its ``map_full`` is
  the door AP, how well the detector ranks doors against background whatever the label.
- ``Scored.class_accuracy()``: % of the doors found (a detection at IoU >= 0.5, whatever its
  score) whose first-ranked detection carries the right class; ``class_accuracy_rows(weights)``
  the same per bootstrap row (its interval: ``curve_summary``'s ``class_accuracy_lo`` / ``_hi``).

Predictions are per image ``(boxes, scores, labels)`` after NMS (pixel xyxy), ground truth as
in ``perception_common.metrics``; images without GT doors are dropped, as there.
"""
from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import overload

import numpy as np

from perception_common import NUM_CLASSES
from perception_common.metrics import (
    IOU_THRESHOLD,
    ClassFlags,
    IndicatorFlags,
    as_ground_truth,
    class_match_flags,
    indicator_flags,
    prepare,
)

N_BOOT = 1000
CI_LEVEL = 0.95
BFD_BUDGETS = (0.5, 1.0, 2.0, 4.0, 8.0)  # % of GT doors: the budgets TP@BFD averages over
CURVE_BFD_GRID = (0.0, *BFD_BUDGETS, 12.0, 16.0, 24.0, 32.0)  # % of GT doors: where a curve is reported
ROW_CHUNK = 128  # bootstrap rows per cumulative-sum pass (bounds the memory to chunk x detections)


def bootstrap_weights(n_images: int, n_boot: int = N_BOOT, seed: int = 0) -> np.ndarray:
    """float64 [n_boot, n_images]: row b counts how often each image is drawn in resample b."""
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, n_images, size=(n_boot, n_images))
    w = np.zeros((n_boot, n_images))
    np.add.at(w, (np.repeat(np.arange(n_boot), n_images), draws.reshape(-1)), 1.0)
    return w


def _ap_rows(flags: ClassFlags, weights: np.ndarray) -> np.ndarray:
    """VOC all-point AP (0-1) of one class for every weight row [B, n] -> [B] (NaN: no positive)."""
    order = np.argsort(-flags.scores, kind="stable")
    w = weights[:, flags.image[order]]  # [B, d]
    ctp = np.cumsum(w * flags.tp[order], axis=1)
    cfp = np.cumsum(w * flags.fp[order], axis=1)
    n_pos = weights @ flags.n_pos_per_image.astype(np.float64)  # [B]
    rec = ctp / np.maximum(n_pos, 1.0)[:, None]
    prec = ctp / np.maximum(ctp + cfp, np.finfo(np.float64).eps)
    b = weights.shape[0]
    mrec = np.concatenate([np.zeros((b, 1)), rec, np.ones((b, 1))], axis=1)
    mpre = np.concatenate([np.zeros((b, 1)), prec, np.zeros((b, 1))], axis=1)
    env = np.maximum.accumulate(mpre[:, ::-1], axis=1)[:, ::-1]
    ap = np.sum((mrec[:, 1:] - mrec[:, :-1]) * env[:, 1:], axis=1)
    return np.where(n_pos > 0, ap, np.nan)


@dataclass
class Scored:
    """One detector's match outcomes on one image set (see the module docstring)."""

    classes: list[ClassFlags]
    indicator: IndicatorFlags
    n_images: int
    # the prepared detections and GT, kept for ``door()`` (class-agnostic matching on demand)
    prepared: tuple | None = field(default=None, repr=False, compare=False)

    @classmethod
    def of(cls, predictions: Sequence, ground_truth: Sequence, iou_threshold: float = IOU_THRESHOLD) -> Scored:
        dets, gts = prepare(predictions, ground_truth, drop_images_without_gt=True)
        return cls([class_match_flags(dets, gts, c, iou_threshold) for c in range(NUM_CLASSES)],
                   indicator_flags(dets, gts, iou_threshold), len(gts), (dets, gts, iou_threshold))

    def door(self) -> Scored:
        """These detections class-agnostic, one per box (``door_scored``), on the same images;
        ``.door().map_full()`` is the door AP."""
        if self.prepared is None:
            raise ValueError("door(): this Scored was built without its detections (use Scored.of)")
        dets, gts, iou = self.prepared
        return door_scored([(d.boxes, d.scores, d.labels) for d in dets], [(g.boxes, g.labels, g.difficult) for g in gts], iou)

    @overload
    def map_full(self, weights: None = None) -> float: ...

    @overload
    def map_full(self, weights: np.ndarray) -> np.ndarray: ...

    def map_full(self, weights: np.ndarray | None = None) -> np.ndarray | float:
        """mAP x100 over the whole curve: a float for the image set itself (``weights`` None), or
        [B] for weight rows [B, n_images]. Classes without GT in a row are left out of its mean."""
        w = np.ones((1, self.n_images)) if weights is None else np.asarray(weights, np.float64)
        aps = np.stack([_ap_rows(f, w) for f in self.classes])  # [C, B]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a row without any class: NaN is intended
            m = np.nanmean(aps, axis=0) * 100.0
        return float(m[0]) if weights is None else m

    def indicators(self, threshold: float) -> dict[str, float]:
        """TP / FP / BFD in % of GT doors among detections with score >= ``threshold``."""
        c = self.indicator.counts(threshold)
        n = self.indicator.n_gt
        pct = (lambda v: 100.0 * v / n) if n else (lambda v: float("nan"))
        return {"tp": pct(c["tp"]), "fp": pct(c["fp"]), "bfd": pct(c["bfd"]), "threshold": float(threshold)}

    def _cuts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every distinct threshold (descending) -> (thresholds, TP, BFD, kept) cumulative counts."""
        s, is_tp, is_bfd, _, last = self._ranked()
        tp, bfd, kept = np.cumsum(is_tp), np.cumsum(is_bfd), np.arange(1, len(s) + 1)
        return s[last], tp[last], bfd[last], kept[last]

    def f1_threshold(self) -> float:
        """The threshold with the highest F1 on this image set (the highest such threshold on ties);
        1.0 + a tiny margin (keep nothing) when there is no TP at all."""
        thr, tp, _, kept = self._cuts()
        n = self.indicator.n_gt
        if not len(thr) or n == 0 or tp[-1] == 0:
            return float(np.nextafter(1.0, 2.0))
        f1 = 2.0 * tp / (kept + n)
        return float(thr[int(np.argmax(f1))])

    def bfd_at_tp(self, tp_percent: float) -> float:
        """The lowest BFD (% of GT doors) over thresholds whose TP rate is >= ``tp_percent``;
        NaN if this detector never reaches that TP rate."""
        _, tp, bfd, _ = self._cuts()
        n = self.indicator.n_gt
        if n == 0:
            return float("nan")
        ok = 100.0 * tp / n >= tp_percent - 1e-9
        if tp_percent <= 0:
            return 0.0
        return float(100.0 * bfd[ok].min() / n) if ok.any() else float("nan")


    def tp_at_bfd(self, bfd_percent: float) -> float:
        """The highest TP rate (% of GT doors) over thresholds whose BFD is <= ``bfd_percent``
        (0 when even the highest threshold has more BFD)."""
        _, tp, bfd, _ = self._cuts()
        n = self.indicator.n_gt
        if n == 0:
            return float("nan")
        ok = 100.0 * bfd / n <= bfd_percent + 1e-9
        return float(100.0 * tp[ok].max() / n) if ok.any() else 0.0

    def _ranked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Counted detections in descending score -> (scores, is TP, is BFD, image), and the
        mask of the last detection of every tie (a threshold keeps all of a tie or none)."""
        flags = self.indicator
        counted = flags.kind != 4  # ignored (difficult) detections count nowhere
        order = np.argsort(-flags.scores[counted], kind="stable")
        s, k, img = flags.scores[counted][order], flags.kind[counted][order], flags.image[counted][order]
        last = np.r_[s[1:] != s[:-1], True] if len(s) else np.zeros(0, bool)
        return s, k == 0, k == 2, img, last

    def operating_curve(self) -> dict[str, np.ndarray]:
        """The curve over every distinct threshold, highest first, starting from "keep nothing"
        (threshold +inf, TP 0, BFD 0): {"threshold", "tp", "bfd"} (TP and BFD in % of GT doors)."""
        thr, tp, bfd, _ = self._cuts()
        n = max(self.indicator.n_gt, 1)
        return {"threshold": np.r_[np.inf, thr], "tp": 100.0 * np.r_[0, tp] / n, "bfd": 100.0 * np.r_[0, bfd] / n}

    def tp_at_bfd_rows(self, budgets: Sequence[float] = BFD_BUDGETS, weights: np.ndarray | None = None,
                       chunk: int = ROW_CHUNK) -> np.ndarray:
        """The best TP rate (% of GT doors) reached with BFD <= each budget (% of GT doors):
        [len(budgets)] for the set itself (``weights`` None), [B, len(budgets)] per weight row.
        Both counts only grow as the threshold falls, so the best TP under a budget is the TP
        of the last cut still within it. NaN for a row without GT doors."""
        _, is_tp, is_bfd, img, last = self._ranked()
        w_all = np.ones((1, self.n_images)) if weights is None else np.asarray(weights, np.float64)
        grid = np.asarray(budgets, np.float64)
        n_gt = w_all @ self.indicator.n_gt_per_image.astype(np.float64)  # [B]
        out = np.full((len(w_all), len(grid)), np.nan)
        for a in range(0, len(w_all), chunk):
            w = w_all[a:a + chunk][:, img]  # [b, d]
            ctp, cbfd = np.cumsum(w * is_tp, 1)[:, last], np.cumsum(w * is_bfd, 1)[:, last]  # [b, cuts]
            n = np.maximum(n_gt[a:a + chunk], 1e-12)[:, None]
            bfd_pct, tp_pct = 100.0 * cbfd / n, 100.0 * ctp / n
            # cuts within each budget: a prefix, since BFD never falls as the threshold does
            within = (bfd_pct[:, None, :] <= grid[None, :, None] + 1e-9).sum(2)  # [b, budgets]
            best = np.take_along_axis(np.c_[np.zeros(len(w)), tp_pct], within, 1)
            out[a:a + chunk] = np.where(n_gt[a:a + chunk, None] > 0, best, np.nan)
        return out[0] if weights is None else out

    def tp_at_bfd_summary(self, weights: np.ndarray | None = None, budgets: Sequence[float] = BFD_BUDGETS):
        """TP@BFD: the mean over ``budgets`` of the best TP rate at BFD <= the budget: a float
        for the set itself, [B] per weight row."""
        rows = self.tp_at_bfd_rows(budgets, weights)
        return float(rows.mean()) if weights is None else rows.mean(1)

    def class_accuracy(self) -> float:
        """% of the doors found (first detection at IoU >= 0.5, any score) with the right class."""
        c = self.indicator.counts()
        found = c["tp"] + c["fp"]
        return 100.0 * c["tp"] / found if found else float("nan")

    def class_accuracy_rows(self, weights: np.ndarray) -> np.ndarray:
        """``class_accuracy`` per bootstrap row [B] of weight rows [B, n_images]: each image's
        found doors and right labels counted as often as the row draws it (NaN: none found)."""
        flags = self.indicator
        per_image = lambda kind: np.bincount(flags.image[flags.kind == kind], minlength=self.n_images).astype(np.float64)  # noqa: E731
        right, wrong = per_image(0), per_image(1)
        w = np.asarray(weights, np.float64)
        found = w @ (right + wrong)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(found > 0, 100.0 * (w @ right) / found, np.nan)

    def bfd_no_worse_than(self, other: Scored, threshold: float, weights: np.ndarray | None = None) -> tuple[bool, dict]:
        """This detector's BFD at ``threshold`` against ``other`` at the same TP rate.

        Without ``weights``: no higher than the lowest BFD ``other`` reaches with at least this
        TP rate, or a higher TP rate than ``other`` reaches with at most this BFD. With bootstrap
        ``weights`` the same comparison is made on every resample, and the detector is worse
        only if its BFD excess is above 0 beyond the noise (the interval's lower end > 0).
        -> (ok, the figures)."""
        op = self.indicators(threshold)
        other_bfd, other_tp = other.bfd_at_tp(op["tp"]), other.tp_at_bfd(op["bfd"])
        figs = {"tp": op["tp"], "bfd": op["bfd"], "other_bfd_at_tp": other_bfd, "other_tp_at_bfd": other_tp}
        point_ok = bool(not np.isfinite(other_bfd) or op["bfd"] <= other_bfd + 1e-9 or op["tp"] > other_tp + 1e-9)
        if weights is None:
            return point_ok, figs
        excess = self.bfd_excess(other, threshold, weights)
        lo, hi = interval(excess)
        figs.update({"bfd_excess": op["bfd"] - other_bfd if np.isfinite(other_bfd) else float("nan"),
                     "bfd_excess_lo": lo, "bfd_excess_hi": hi})
        return bool(point_ok or not (lo > 0)), figs

    def bfd_excess(self, other: Scored, threshold: float, weights: np.ndarray, chunk: int = 100) -> np.ndarray:
        """Per bootstrap row: this detector's BFD at ``threshold`` minus the lowest BFD ``other``
        reaches with at least the same TP count, in % of that row's GT doors (NaN where ``other``
        never reaches it) -> [B]."""
        mine = self.indicator
        keep = mine.scores >= threshold
        w_img = np.asarray(weights, np.float64)
        tp_b = w_img[:, mine.image[keep & (mine.kind == 0)]].sum(1)
        bfd_b = w_img[:, mine.image[keep & (mine.kind == 2)]].sum(1)
        o = other.indicator
        counted = o.kind != 4
        order = np.argsort(-o.scores[counted], kind="stable")
        img, kind = o.image[counted][order], o.kind[counted][order]
        n_gt = w_img @ mine.n_gt_per_image.astype(np.float64)
        out = np.full(len(w_img), np.nan)
        for a in range(0, len(w_img), chunk):
            w = w_img[a:a + chunk][:, img]  # [b, d]
            ctp, cbfd = np.cumsum(w * (kind == 0), 1), np.cumsum(w * (kind == 2), 1)
            reach = ctp >= tp_b[a:a + chunk, None] - 1e-9
            first = reach.argmax(1)
            ok = reach.any(1) | (tp_b[a:a + chunk] <= 0)
            other_bfd = np.where(tp_b[a:a + chunk] <= 0, 0.0, cbfd[np.arange(len(w)), first])
            out[a:a + chunk] = np.where(ok, bfd_b[a:a + chunk] - other_bfd, np.nan)
        return 100.0 * out / np.maximum(n_gt, 1.0)


def interval(samples: np.ndarray, level: float = CI_LEVEL) -> tuple[float, float]:
    """Percentile interval of bootstrap samples [B] (NaN rows ignored)."""
    s = np.asarray(samples, np.float64)
    s = s[np.isfinite(s)]
    if not len(s):
        return float("nan"), float("nan")
    a = (1.0 - level) / 2.0
    return float(np.quantile(s, a)), float(np.quantile(s, 1.0 - a))


def map_with_interval(scored: Scored, weights: np.ndarray) -> dict[str, float]:
    """{"map_full", "lo", "hi"}: mAP on the set itself and its bootstrap interval."""
    lo, hi = interval(scored.map_full(weights))
    return {"map_full": scored.map_full(), "lo": lo, "hi": hi}


def paired_difference(a: Scored, b: Scored, weights: np.ndarray) -> dict[str, float]:
    """mAP(a) - mAP(b) on the set itself and its paired bootstrap interval ({"diff", "lo", "hi"}).
    ``a`` and ``b`` must be scored on the same images."""
    if a.n_images != b.n_images:
        raise ValueError(f"paired comparison needs the same images ({a.n_images} vs {b.n_images})")
    lo, hi = interval(a.map_full(weights) - b.map_full(weights))
    return {"diff": a.map_full() - b.map_full(), "lo": lo, "hi": hi}


def paired_tp_at_bfd(a: Scored, b: Scored, weights: np.ndarray) -> dict[str, float]:
    """TP@BFD(a) - TP@BFD(b) on the set itself and its paired bootstrap interval ({"diff",
    "lo", "hi"}); ``a`` and ``b`` scored on the same images."""
    if a.n_images != b.n_images:
        raise ValueError(f"paired comparison needs the same images ({a.n_images} vs {b.n_images})")
    lo, hi = interval(a.tp_at_bfd_summary(weights) - b.tp_at_bfd_summary(weights))
    return {"diff": a.tp_at_bfd_summary() - b.tp_at_bfd_summary(), "lo": lo, "hi": hi}


def paired_door_ap(a: Scored, b: Scored, weights: np.ndarray) -> dict[str, float]:
    """Door AP(a) - door AP(b) (class-agnostic, ``Scored.door``) on the set itself and its
    paired bootstrap interval ({"diff", "lo", "hi"}); ``a`` and ``b`` scored on the same images."""
    if a.n_images != b.n_images:
        raise ValueError(f"paired comparison needs the same images ({a.n_images} vs {b.n_images})")
    da, db = a.door(), b.door()
    lo, hi = interval(da.map_full(weights) - db.map_full(weights))
    return {"diff": da.map_full() - db.map_full(), "lo": lo, "hi": hi}


def tp_at_bfd_with_interval(scored: Scored, weights: np.ndarray) -> dict[str, float]:
    """{"tp_at_bfd", "lo", "hi"}: TP@BFD on the set itself and its bootstrap interval."""
    lo, hi = interval(scored.tp_at_bfd_summary(weights))
    return {"tp_at_bfd": scored.tp_at_bfd_summary(), "lo": lo, "hi": hi}


def curve_summary(scored: Scored, weights: np.ndarray, grid: Sequence[float] = CURVE_BFD_GRID) -> tuple[dict, np.ndarray]:
    """One detector's operating-curve figures -> ({"tp_at_bfd", "tp_at_bfd_lo", "tp_at_bfd_hi",
    "curve": {"bfd": grid, "tp": best TP at BFD <= each}, "door_ap", "class_accuracy"}, its TP@BFD
    per bootstrap row [B]) (the rows let a caller pair it with another detector)."""
    rows = scored.tp_at_bfd_summary(weights)
    lo, hi = interval(rows)
    c_lo, c_hi = interval(scored.class_accuracy_rows(weights))
    figs = {"tp_at_bfd": scored.tp_at_bfd_summary(), "tp_at_bfd_lo": lo, "tp_at_bfd_hi": hi,
            "curve": {"bfd": [float(b) for b in grid], "tp": scored.tp_at_bfd_rows(grid).tolist()},
            "door_ap": scored.door().map_full() if scored.prepared is not None else float("nan"),
            "class_accuracy": scored.class_accuracy(), "class_accuracy_lo": c_lo, "class_accuracy_hi": c_hi}
    return figs, rows


def _one_per_box(boxes: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Identical boxes (a box emitted once per class) -> each box once, with its best score."""
    boxes, scores = np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(scores, np.float32).reshape(-1)
    if not len(boxes):
        return boxes, scores
    uniq, inverse = np.unique(boxes, axis=0, return_inverse=True)
    best = np.full(len(uniq), -np.inf, np.float32)
    np.maximum.at(best, inverse.reshape(-1), scores)
    return uniq, best


def door_scored(predictions: Sequence, ground_truth: Sequence, iou_threshold: float = IOU_THRESHOLD) -> Scored:
    """The detections class-agnostic, one per box (see the module docstring): every label, of
    the detections and of the GT, set to one class. ``.map_full()`` is the door AP."""
    preds = []
    for p in predictions:
        boxes, scores = _one_per_box(p[0], p[1])
        preds.append((boxes, scores, np.zeros(len(boxes), np.int64)))
    gts = []
    for i, g in enumerate(ground_truth):
        gt = as_ground_truth(g, f"image {i}")
        gts.append((gt.boxes, np.zeros(len(gt.boxes), np.int64), gt.difficult))
    return Scored.of(preds, gts, iou_threshold)


def mean_interval(per_env_samples: Sequence[np.ndarray], level: float = CI_LEVEL) -> tuple[float, float]:
    """Interval of the mean over environments: each environment resampled on its own, row b of
    the mean = the mean of the environments' rows b."""
    return interval(np.nanmean(np.stack([np.asarray(s, np.float64) for s in per_env_samples]), axis=0), level)


__all__ = ["N_BOOT", "CI_LEVEL", "BFD_BUDGETS", "CURVE_BFD_GRID", "Scored", "curve_summary", "bootstrap_weights", "interval", "map_with_interval",
           "paired_difference", "paired_tp_at_bfd", "paired_door_ap", "tp_at_bfd_with_interval", "door_scored", "mean_interval"]
