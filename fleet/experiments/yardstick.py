"""The honest yardstick on simulated target environments (`fleet experiments yardstick`).

Per environment: ``n_pool`` labelled pool frames (what a robot uploads, ~300) and ``n_test``
unseen test frames (>= 300), rendered with one seed; every method is fitted on the pool only
and scored on the test frames:

- ``tasknet_075``: the R2SNet paper's baseline, the TaskNet at confidence 0.75 (single label), and
  ``tasknet_dual``: the same proposals with the anchored adapter's dual decoding and nothing
  learnt (``r2snet.anchored_decode.decode_tasknet_dual``), threshold chosen on the pool;
- ``recalibrated``: the TaskNet with a per-robot class bias and F1 threshold fitted on the pool
  (``r2snet.recalibrated``), and ``recalibrated_dual``: the same bias with the dual decoding.
  These four are the nothing-learnt detectors: the floor of each metric is the best of them on
  it (``floors``); the gate's fallback is whichever recalibrated one wins on the pool's TP@BFD
  (``info.fallback``);
- ``anchored``: the shipped adapter, residual logits on the TaskNet (``r2snet.anchored``, dual
  decoding), ``anchored_argmax``: the same head with the single label, and ``anchored_small``:
  a third of the pool (the R2SNet paper's 25 % of the data against its 75 %);
- ``anchored_image``: the anchored adapter with its image branch (r2snet/image_branch.py): a
  small CNN over each proposal's crop corrects the class (and, where the pool's cross-validation
  picks it, the door score: ``door_epochs``); epochs and decoding (single / dual)
  chosen on the pool by cross-validated TP@BFD (r2snet/image_branch_training.py), the branch
  starting from ``image_branch_prior`` (pre-trained on randomised buildings), and
  ``anchored_image_small``: the same adapter (head and branch) on ``small_fraction`` of the pool;
- ``r2snet``: the R2SNet paper's R2SNet adaptation (argmax decoding, rho_c 0.5) on all of the pool;
- ``head_ft``: the TaskNet's detection head fine-tuned on the pool (recalibrated after);
- ``full_ft``: the whole TaskNet fine-tuned on the pool for ``full_ft_seconds`` of CPU time,
  about an adapter's budget;
- ``ceiling_ft`` (opt-in, minutes per environment): the whole TaskNet fine-tuned on the pool
  plus ``ceiling_frames`` more frames of the environment for ``ceiling_seconds``: a TaskNet
  that has seen plenty of the environment (a shortened form of training on general + target
  frames with the same recipe); each fine-tuned TaskNet also with the dual decoding
  (``head_ft_dual``, ``full_ft_dual``, ``ceiling_ft_dual``; trained once for both);
- ceilings: ``topk_recall`` (% of GT doors that some top-k proposal covers at IoU >= 0.5: no
  rescoring of the proposals can recall more) and ``oracle`` (the proposals rescored by their
  true IoU and labelled with the true class: the best a rescoring could reach over the curve).

Every method reports, on the test frames, the operating curve first (docs/adaptation.md):
``tp_at_bfd`` (TP@BFD, the mean best TP rate at BFD <= 0.5 / 1 / 2 / 4 / 8 % of GT doors) with
its bootstrap 95 % interval and its paired difference to ``recalibrated``, ``curve`` (the best
TP at each BFD of ``BFD_GRID``), ``door_ap`` (class-agnostic) and ``class_accuracy`` (on found
doors); then ``map_full`` with its interval and paired difference; an operating point chosen
on the pool (the F1 threshold; 0.75 for ``tasknet_075``, rho_c 0.5 for ``r2snet``) with TP /
FP / BFD there and ``map`` truncated at it (the R2SNet paper's thresholded mAP); and
``bfd_recal_at_tp``: the lowest BFD the recalibrated TaskNet reaches on the test frames with
at least the method's TP rate. The bootstrap samples (``yardstick_boot.npz``) hold
``ENV/METHOD`` (full-curve mAP), ``ENV/METHOD/tp_at_bfd``, ``ENV/METHOD/door_ap`` and
``ENV/METHOD/class_accuracy`` (its interval, per environment and on the mean); documents older than the curve
figures combine as before, without them.
"""
from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from cloud_tasknet.inference import ProposalModel
from fleet.experiments.environment_runs import EnvironmentRunConfig
from fleet.sim.dataset import load_or_render
from fleet.sim.environment import TARGET_ENVIRONMENTS, load_environment
from perception_common.boxes import cxcywh_norm_to_xyxy, nms, pairwise_iou
from perception_common.config import require, setting
from perception_common.yardstick import (
    CURVE_BFD_GRID,
    Scored,
    bootstrap_weights,
    curve_summary,
    interval,
    mean_interval,
)
from r2snet.anchored_decode import decode_tasknet_dual
from r2snet.evaluation import summary
from r2snet.recalibrated import fit_recalibration, recalibrated_detections
from r2snet.refine import RefineConfig, tasknet_baseline

__all__ = ["METHODS", "DEFAULT_METHODS", "NOTHING_LEARNT", "BFD_GRID", "CURVE_METRICS", "YardstickConfig",
           "oracle_predictions", "topk_recall", "curve_figures", "run_environment", "summarise", "floors",
           "run_yardstick", "load_run", "combine_runs", "markdown"]

Log = Callable[[str], None]
METHODS = ("tasknet_075", "tasknet_dual", "recalibrated", "recalibrated_dual", "anchored_argmax", "anchored", "anchored_small",
           "anchored_image", "anchored_image_small", "r2snet", "head_ft", "head_ft_dual", "full_ft", "full_ft_dual", "ceiling_ft", "ceiling_ft_dual", "oracle")
# the ceiling trains for minutes per environment
DEFAULT_METHODS = tuple(m for m in METHODS if not m.startswith("ceiling_ft"))
# detectors with nothing learnt beyond a class bias and a threshold: the floor of every metric
# is the best of them on that metric
NOTHING_LEARNT = ("tasknet_075", "tasknet_dual", "recalibrated", "recalibrated_dual")
BFD_GRID = CURVE_BFD_GRID  # % of GT doors: where the curve is reported
CURVE_METRICS = ("tp_at_bfd", "door_ap", "class_accuracy")


@dataclass
class YardstickConfig(EnvironmentRunConfig):
    n_pool: int = setting(300, "frames per environment the methods adapt on")
    n_test: int = setting(300, "held-out frames per environment every method is scored on")
    small_fraction: float = setting(1 / 3, "anchored_small, anchored_image_small: this share of the pool (25 % vs 75 % of the data)")
    seed: int = setting(0, "rendering, split, training and bootstrap seed")
    methods: tuple[str, ...] = setting(DEFAULT_METHODS, "methods to run (default: all but ceiling_ft)", choices=METHODS)
    ceiling_frames: int = setting(2000, "extra frames of the environment the ceiling fine-tune trains on")
    ceiling_seconds: float = setting(300.0, "training time of the ceiling fine-tune")
    r2snet_epochs: int = setting(60, "R2SNet adaptation epochs")
    head_ft_epochs: int = setting(30, "epochs of the head fine-tune baseline")
    full_ft_seconds: float = setting(90.0, "training time of the whole-TaskNet fine-tune on the pool")
    out: str = setting("runs/yardstick", "folder of the results")

    def __post_init__(self) -> None:
        super().__post_init__()
        self.methods = tuple(self.methods)
        require(self, "small_fraction", 0 < self.small_fraction <= 1, "must lie in (0, 1]")
        for name in ("n_pool", "n_test", "r2snet_epochs", "head_ft_epochs"):
            require(self, name, getattr(self, name) >= 1, "must be >= 1")


# ----------------------------------------------------------------------------- methods
def _as_preds(dets) -> list[tuple]:
    return [(d.boxes, d.scores, d.labels) for d in dets]


def oracle_predictions(proposals, samples, k: int) -> list[tuple]:
    """Top-k proposals scored by their IoU with the best GT and labelled with its class, NMS 0.5."""
    out = []
    for p, s in zip(proposals, samples):
        p = p[np.argsort(-p[:, 4], kind="stable")[:k]]
        boxes = cxcywh_norm_to_xyxy(p[:, :4], s.width, s.height)
        if len(s.boxes) and len(p):
            iou = pairwise_iou(boxes, s.boxes)
            best = iou.argmax(1)
            score, labels = iou.max(1).astype(np.float32), np.asarray(s.labels)[best].astype(np.int64)
        else:
            score, labels = np.zeros(len(p), np.float32), np.zeros(len(p), np.int64)
        keep = nms(boxes, score, 0.5)
        out.append((boxes[keep], score[keep], labels[keep]))
    return out


def topk_recall(proposals, samples, k: int) -> float:
    """% of non-difficult GT doors covered (IoU >= 0.5, any class) by some top-k proposal."""
    hit = total = 0
    for p, s in zip(proposals, samples):
        keep = ~np.asarray(s.difficult, bool) if getattr(s, "difficult", None) is not None else np.ones(len(s.boxes), bool)
        total += int(keep.sum())
        if not len(p) or not keep.any():
            continue
        p = p[np.argsort(-p[:, 4], kind="stable")[:k]]
        iou = pairwise_iou(cxcywh_norm_to_xyxy(p[:, :4], s.width, s.height), s.boxes[keep])
        hit += int((iou.max(0) >= 0.5).sum())
    return 100.0 * hit / max(total, 1)


# ------------------------------------------------------------------------- one environment
@dataclass
class _EnvRun:
    """One environment's frames and TaskNet proposals, and every method recorded on them."""

    cfg: YardstickConfig
    env: object
    pool: list
    test: list
    pool_props: list
    test_props: list
    weights: np.ndarray
    log: Log
    res: dict = field(default_factory=dict)
    boots: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)
    recal: Scored | None = None  # the reference every comparison is paired against
    recal_tp: tuple[float, np.ndarray] | None = None  # its TP@BFD, on the frames and per bootstrap row
    recalibration: tuple | None = None  # (Recalibration, fit info) of the TaskNet on the pool
    started: float = field(default_factory=time.monotonic)

    def sizes(self, samples) -> list[tuple[int, int]]:
        return [(s.width, s.height) for s in samples]

    def record(self, name: str, preds, threshold: float, seconds: float, **extra) -> Scored:
        """Score ``preds`` on the test frames: the full-curve figures (``summary``), the
        operating curve's (``curve_figures``), both paired against the recalibrated TaskNet."""
        m, scored = summary(preds, self.test, threshold, self.weights, self.recal)
        curve, tp_rows = curve_figures(scored, self.weights, self.recal_tp)
        m.update(curve, seconds=round(seconds, 1), **extra)
        door_rows = scored.door().map_full(self.weights)
        reference = self.boots.get("recalibrated/door_ap")
        if name != "recalibrated" and reference is not None:
            lo, hi = interval(door_rows - reference)
            m.update(vs_recal_door_ap=m["door_ap"] - self.res["recalibrated"]["door_ap"], vs_recal_door_ap_lo=lo, vs_recal_door_ap_hi=hi)
        self.res[name], self.boots[name], self.boots[f"{name}/tp_at_bfd"] = m, scored.map_full(self.weights), tp_rows
        self.boots[f"{name}/door_ap"] = door_rows
        self.boots[f"{name}/class_accuracy"] = scored.class_accuracy_rows(self.weights)
        self.log(_method_line(name, m, threshold, seconds))
        return scored


def curve_figures(scored: Scored, weights: np.ndarray,
                  reference: tuple[float, np.ndarray] | None = None) -> tuple[dict, np.ndarray]:
    """The operating-curve figures of one method on the test frames (``curve_summary``) ->
    (figures, its TP@BFD per bootstrap row [B]); with ``reference`` (the reference's TP@BFD on
    the frames and per row) also the paired difference to it."""
    m, rows = curve_summary(scored, weights, BFD_GRID)
    if reference is not None:
        d_lo, d_hi = interval(rows - reference[1])
        m.update(vs_recal_tp_at_bfd=m["tp_at_bfd"] - reference[0], vs_recal_tp_at_bfd_lo=d_lo, vs_recal_tp_at_bfd_hi=d_hi)
    return m, rows


def _method_line(name: str, m: dict, threshold: float, seconds: float) -> str:
    vs = lambda key: (f" vs recal {m[key]:+5.1f} [{m[key + '_lo']:+5.1f}, {m[key + '_hi']:+5.1f}]" if key in m else "")  # noqa: E731
    return (f"    {name:<17} TP@BFD {m['tp_at_bfd']:5.1f} [{m['tp_at_bfd_lo']:5.1f}, {m['tp_at_bfd_hi']:5.1f}]"
            + vs("vs_recal_tp_at_bfd") + f"  full {m['map_full']:5.1f}" + vs("vs_recal")
            + f"  door AP {m['door_ap']:5.1f}  class {m['class_accuracy']:5.1f} %"
            + (f" [{m['class_accuracy_lo']:5.1f}, {m['class_accuracy_hi']:5.1f}]" if "class_accuracy_lo" in m else "")
            + f"  @thr {threshold:.2f}: TP {m['tp']:5.1f} BFD {m['bfd']:5.1f}  [{seconds:.0f} s]")


def _dual(props, samples, k: int, class_bias: float, threshold: float | None = None) -> list[tuple]:
    """The TaskNet's (or a fine-tuned TaskNet's) proposals, dual-decoded with nothing learnt."""
    out = []
    for p, s in zip(props, samples):
        d = decode_tasknet_dual(p, s.width, s.height, k, 0.5, class_bias, threshold)
        out.append((d.boxes, d.scores, d.labels))
    return out


def _record_both_decodings(run: _EnvRun, name: str, pool_props, test_props, seconds: float, **extra) -> tuple:
    """A TaskNet's proposals with a class bias fitted on the pool: the single label as ``name``
    (threshold: the pool's F1) and the dual decoding as ``name``_dual (its own F1 threshold on
    the pool), where each is asked for -> (Recalibration, its fit info)."""
    cfg = run.cfg
    recal, info = fit_recalibration(pool_props, run.pool, cfg.k)
    if name in cfg.methods or name == "recalibrated":
        preds = recalibrated_detections(test_props, run.sizes(run.test), cfg.k, 0.5, recal.class_bias)
        scored = run.record(name, preds, recal.threshold, seconds, threshold_fitted=recal.threshold,
                            class_bias=recal.class_bias, **extra)
        if name == "recalibrated":
            run.recal, run.recal_tp = scored, (run.res[name]["tp_at_bfd"], run.boots[f"{name}/tp_at_bfd"])
    if f"{name}_dual" in cfg.methods:
        thr = Scored.of(_dual(pool_props, run.pool, cfg.k, recal.class_bias), run.pool).f1_threshold()
        run.record(f"{name}_dual", _dual(test_props, run.test, cfg.k, recal.class_bias, thr), thr, seconds,
                   class_bias=recal.class_bias, **extra)
    return recal, info


def _prepare(env_name: str, cfg: YardstickConfig, tasknet, log: Log) -> _EnvRun:
    """Render (or load) the frames, split them into pool and test, and ask the TaskNet."""
    env = load_environment(env_name)
    samples = load_or_render(env, cfg.n_pool + cfg.n_test, cfg.seed, cfg.cache_dir, cfg.workers)
    order = np.random.default_rng(cfg.seed).permutation(len(samples))
    pool = [samples[i] for i in order[:cfg.n_pool]]
    test = [samples[i] for i in order[cfg.n_pool:]]
    props = tasknet.propose_topk([s.image for s in pool + test], cfg.k)
    weights = bootstrap_weights(sum(1 for s in test if len(s.boxes)), cfg.n_boot, cfg.seed)
    return _EnvRun(cfg, env, pool, test, props[:cfg.n_pool], props[cfg.n_pool:], weights, log)


def _run_nothing_learnt(run: _EnvRun) -> None:
    """The recalibrated TaskNet (always: every comparison is paired against it) and the
    TaskNet itself, each with both decodings; which of the recalibrated ones wins on the pool's
    TP@BFD is the gate's fallback (fleet/services/fallback.py)."""
    cfg = run.cfg
    t = time.monotonic()
    run.recalibration = _record_both_decodings(run, "recalibrated", run.pool_props, run.test_props, time.monotonic() - t)
    if "tasknet_075" in cfg.methods:
        base = _as_preds([tasknet_baseline(p, s.width, s.height, cfg.k, 0.5, 0.0) for p, s in zip(run.test_props, run.test)])
        run.record("tasknet_075", base, 0.75, 0.0)
    if "tasknet_dual" in cfg.methods:
        # the untrained anchored head: P(door) is the TaskNet's confidence, no class bias
        thr = Scored.of(_dual(run.pool_props, run.pool, cfg.k, 0.0), run.pool).f1_threshold()
        run.record("tasknet_dual", _dual(run.test_props, run.test, cfg.k, 0.0, thr), thr, 0.0)


def _r2snet_inputs(run: _EnvRun, pretrained) -> dict:
    """BFNet features and the anchored head's inputs of the pool and the test frames."""
    from r2snet.anchored import build_anchored_data
    from r2snet.training import build_data, compute_features

    t = time.monotonic()
    mcfg = pretrained.config
    pool_data, test_data = build_data(run.pool, run.pool_props, run.cfg.k, mcfg), build_data(run.test, run.test_props, run.cfg.k, mcfg)
    f_pool = compute_features(pretrained.bfnet, pool_data.images)
    f_pool_flip = compute_features(pretrained.bfnet, pool_data.images, flip=True)
    f_test = compute_features(pretrained.bfnet, test_data.images)
    run.timing["features"] = time.monotonic() - t
    return {"pool_data": pool_data, "test_data": test_data, "f_pool": f_pool, "f_pool_flip": f_pool_flip, "f_test": f_test,
            "a_pool": build_anchored_data(pretrained, pool_data, f_pool, f_pool_flip),
            "a_test": build_anchored_data(pretrained, test_data, f_test)}


def _run_anchored(run: _EnvRun, x: dict) -> None:
    """The shipped adapter (dual decoding) on all of the pool, its single-label decoding, and
    the same on a third of the pool; the head fitted on all of the pool is kept in ``x["head"]``."""
    from r2snet.anchored import AnchoredTrainConfig, fit_anchored, predict

    cfg = run.cfg
    small = int(round(cfg.small_fraction * cfg.n_pool))
    if "anchored_image" in cfg.methods:
        t = time.monotonic()
        x["head"], x["head_info"] = fit_anchored(x["a_pool"], AnchoredTrainConfig(seed=cfg.seed))
        x["head_seconds"] = time.monotonic() - t
    for _name, n, decodings in (("anchored", cfg.n_pool, (("anchored", "dual"), ("anchored_argmax", "argmax"))),
                               ("anchored_small", small, (("anchored_small", "dual"),))):
        wanted = [(m, d) for m, d in decodings if m in cfg.methods]
        if not wanted:
            continue
        t = time.monotonic()
        train = x["a_pool"].subset(range(n))
        if "head" in x and n == cfg.n_pool:  # fitted once for anchored_image too
            head, info = x["head"], x["head_info"]
            t -= x["head_seconds"]
        else:
            head, info = fit_anchored(train, AnchoredTrainConfig(seed=cfg.seed))
        for method, decoding in wanted:
            # the dual threshold is chosen on the cross-validation's out-of-fold predictions,
            # the single label's on the training predictions (fit_anchored keeps only the first)
            thr = info["threshold"] if decoding == "dual" else Scored.of(
                predict(head, train, decoding="argmax"), train.samples).f1_threshold()
            preds = predict(head, x["a_test"], decoding=decoding, operating_threshold=thr if decoding == "dual" else None)
            run.record(method, preds, thr, time.monotonic() - t, n_train=n, epochs=info["epochs"],
                       cv_map_full=info.get("cv_map_full"))


def _run_anchored_image(run: _EnvRun, x: dict, method: str = "anchored_image") -> None:
    """The anchored head of ``_run_anchored`` plus the image branch trained on the pool
    (``anchored_image``), or both fitted on the first ``small_fraction`` of it
    (``anchored_image_small``; the pool is in random order)."""
    from r2snet.anchored import AnchoredTrainConfig, fit_anchored
    from r2snet.image_branch_training import branch_config, fit_image_adapter, predict_image_adapter

    t = time.monotonic()
    bcfg = branch_config(run.cfg.image_branch_prior, seed=run.cfg.seed)
    if method == "anchored_image":
        n, a_pool, images, head, head_info = run.cfg.n_pool, x["a_pool"], x["pool_data"].images, x["head"], x["head_info"]
        t -= x["head_seconds"]
    else:
        n = int(round(run.cfg.small_fraction * run.cfg.n_pool))
        a_pool, images = x["a_pool"].subset(range(n)), x["pool_data"].images[:n]
        head, head_info = fit_anchored(a_pool, AnchoredTrainConfig(seed=run.cfg.seed))
    branch, info = fit_image_adapter(a_pool, images, head, bcfg)
    thr = info["threshold"]
    preds = predict_image_adapter(head, branch, info, x["a_test"], x["test_data"].images, bcfg)
    run.record(method, preds, thr, time.monotonic() - t, n_train=n, epochs=info["epochs"], door_epochs=info.get("door_epochs"),
               decoding=info["decoding"], head_epochs=head_info["epochs"], cv_tp_at_bfd=info.get("cv_tp_at_bfd"),
               train_loss=info["history"][-1:] or None)


def _run_r2snet(run: _EnvRun, pretrained, x: dict) -> None:
    """The R2SNet paper's R2SNet adaptation on all of the pool (argmax decoding, rho_c 0.5)."""
    from r2snet.training import R2STrainConfig, detections_from_outputs, predict_outputs, train_r2snet

    cfg = run.cfg
    t = time.monotonic()
    model = copy.deepcopy(pretrained)
    hist = train_r2snet(model, x["pool_data"], R2STrainConfig(epochs=cfg.r2snet_epochs, batch_size=16, seed=cfg.seed),
                        features=(x["f_pool"], x["f_pool_flip"]))
    dets = detections_from_outputs(x["test_data"], predict_outputs(model, x["test_data"], x["f_test"]),
                                   RefineConfig(k=cfg.k, conf_threshold=0.0))
    run.record("r2snet", _as_preds(dets), 0.5, time.monotonic() - t, train_loss=[hist[0], hist[-1]])


def _run_finetuned(run: _EnvRun, tasknet) -> None:
    """TaskNets fine-tuned on the pool (head only; whole, about an adapter's budget) and the
    longer ceiling, each recalibrated on the pool, with both decodings."""
    from cloud_tasknet.head_finetune import finetune_tasknet_head
    from cloud_tasknet.training import finetune_tasknet

    cfg = run.cfg
    for name in ("head_ft", "full_ft", "ceiling_ft"):
        if name not in cfg.methods and f"{name}_dual" not in cfg.methods:
            continue
        t = time.monotonic()
        figs: dict = {}
        if name == "head_ft":
            model = finetune_tasknet_head(tasknet.model, run.pool, cfg.head_ft_epochs, seed=cfg.seed)
        elif name == "full_ft":
            model = finetune_tasknet(cfg.tasknet, run.pool, cfg.full_ft_seconds, cfg.seed)
        else:
            extra = load_or_render(run.env, cfg.ceiling_frames, cfg.seed + 7919, cfg.cache_dir, cfg.workers)
            figs["render_seconds"] = round(time.monotonic() - t, 1)
            model = finetune_tasknet(cfg.tasknet, run.pool + extra, cfg.ceiling_seconds, cfg.seed)
        # the budget ends at whichever of wall and CPU time runs out first: under load the
        # training got fewer CPU-seconds than its budget, so record what it did get
        trained = getattr(model, "train_info", None) or {}
        figs["train"] = {k: round(float(trained[k]), 2) for k in ("steps", "epochs", "train_seconds", "train_cpu_seconds", "n_train")
                         if k in trained} or None
        ft = ProposalModel(model, top_k=cfg.k)
        ft_pool, ft_test = ft.propose_topk([s.image for s in run.pool], cfg.k), ft.propose_topk([s.image for s in run.test], cfg.k)
        _record_both_decodings(run, name, ft_pool, ft_test, time.monotonic() - t, **figs)


def _fallback_choice(run: _EnvRun) -> dict:
    """Which recalibrated decoding the gate would fall back to: the better pool TP@BFD."""
    recal = run.recalibration[0]
    single = Scored.of(recalibrated_detections(run.pool_props, run.sizes(run.pool), run.cfg.k, 0.5, recal.class_bias), run.pool)
    thr = Scored.of(_dual(run.pool_props, run.pool, run.cfg.k, recal.class_bias), run.pool).f1_threshold()
    dual = Scored.of(_dual(run.pool_props, run.pool, run.cfg.k, recal.class_bias, thr), run.pool)
    figs = {"recalibrated": single.tp_at_bfd_summary(), "recalibrated_dual": dual.tp_at_bfd_summary()}
    return {"pool_tp_at_bfd": figs, "chosen": "recalibrated_dual" if figs["recalibrated_dual"] > figs["recalibrated"]
            else "recalibrated"}


def run_environment(env_name: str, cfg: YardstickConfig, tasknet, pretrained, log: Log = print) -> tuple[dict, dict]:
    """-> ({method: metrics} + "info", {method: bootstrap mAP samples [B], method/tp_at_bfd:
    bootstrap TP@BFD samples [B]})."""
    run = _prepare(env_name, cfg, tasknet, log)
    _run_nothing_learnt(run)
    if {"anchored", "anchored_argmax", "anchored_small", "anchored_image", "anchored_image_small", "r2snet"} & set(cfg.methods):
        x = _r2snet_inputs(run, pretrained)
        _run_anchored(run, x)
        for method in ("anchored_image", "anchored_image_small"):
            if method in cfg.methods:
                _run_anchored_image(run, x, method)
        if "r2snet" in cfg.methods:
            _run_r2snet(run, pretrained, x)
    _run_finetuned(run, tasknet)
    if "oracle" in cfg.methods:
        run.record("oracle", oracle_predictions(run.test_props, run.test, cfg.k), 0.5, 0.0)
    run.res["info"] = {"n_pool": len(run.pool), "n_test": len(run.test), "n_test_with_doors": int(run.weights.shape[1]),
                       "topk_recall": topk_recall(run.test_props, run.test, cfg.k), "fallback": _fallback_choice(run),
                       "recal_pool_map_full": run.recalibration[1]["pool_map_full"],
                       "seconds": round(time.monotonic() - run.started, 1),
                       "timing": {k: round(v, 1) for k, v in run.timing.items()},
                       "environment_file": str(getattr(run.env, "source", "") or env_name)}
    log(f"    top-{cfg.k} recall ceiling {run.res['info']['topk_recall']:.1f} %; fallback on the pool: "
        f"{run.res['info']['fallback']['chosen']}  [{run.res['info']['seconds']:.0f} s]")
    return run.res, run.boots


# ---------------------------------------------------------------------------- all of it
def summarise(per_env: dict, boots: dict) -> dict:
    """Means over the target environments (all environments when none of them ran) with
    bootstrap intervals, the targets checked on them, and every other environment's targets
    on its own (an environment file never tuned on)."""
    targets_run = [e for e in per_env if e in TARGET_ENVIRONMENTS] or list(per_env)
    out = _summarise({e: per_env[e] for e in targets_run}, boots)
    out["mean_over"] = targets_run
    out["others"] = {e: _summarise({e: per_env[e]}, boots)["targets"] for e in per_env if e not in targets_run}
    return out


def _mean_entry(m: str, per_env: dict, boots: dict) -> dict:
    """One method's means over ``per_env`` with their bootstrap intervals; the operating-curve
    figures only where every environment has them (a run older than them has none)."""
    rows = [per_env[e][m] for e in per_env]
    entry = {k: float(np.nanmean([r[k] for r in rows])) for k in ("map_full", "map", "tp", "fp", "bfd")}
    entry["map_full_lo"], entry["map_full_hi"] = mean_interval([boots[e][m] for e in per_env])
    if "vs_recal" in rows[0]:
        entry["vs_recal"] = float(np.nanmean([r["vs_recal"] for r in rows]))
        entry["vs_recal_lo"], entry["vs_recal_hi"] = mean_interval([boots[e][m] - boots[e]["recalibrated"] for e in per_env])
        with np.errstate(all="ignore"):
            entry["bfd_recal_at_tp"] = float(np.nanmean([r["bfd_recal_at_tp"] for r in rows])) if any(
                np.isfinite(r.get("bfd_recal_at_tp", np.nan)) for r in rows) else float("nan")
    if all("tp_at_bfd" in r for r in rows):
        for k in CURVE_METRICS:
            entry[k] = float(np.nanmean([r[k] for r in rows]))
        entry["curve"] = {"bfd": rows[0]["curve"]["bfd"], "tp": np.mean([r["curve"]["tp"] for r in rows], 0).tolist()}
        tp_boots = [boots[e].get(f"{m}/tp_at_bfd") for e in per_env]
        if all(b is not None for b in tp_boots):
            entry["tp_at_bfd_lo"], entry["tp_at_bfd_hi"] = mean_interval(tp_boots)
        class_boots = [boots[e].get(f"{m}/class_accuracy") for e in per_env]
        if all(b is not None for b in class_boots):  # runs older than the class-accuracy rows have none
            entry["class_accuracy_lo"], entry["class_accuracy_hi"] = mean_interval(class_boots)
        for k in ("tp_at_bfd", "door_ap"):
            entry.update(_paired_mean(m, "recalibrated", k, per_env, boots) if m != "recalibrated" else {})
    return entry


def _paired_mean(m: str, ref: str, key: str, per_env: dict, boots: dict) -> dict:
    """``m``'s mean over ``per_env`` of ``key`` minus ``ref``'s, with the interval of the mean of
    the paired bootstrap rows (``ENV/METHOD/key``): {"vs_recal_KEY", "_lo", "_hi"} against the
    recalibrated TaskNet, {"vs_REF_KEY", ...} otherwise; {} where a run has no rows for it."""
    mine, theirs = [boots[e].get(f"{m}/{key}") for e in per_env], [boots[e].get(f"{ref}/{key}") for e in per_env]
    if any(b is None for b in mine + theirs) or any(ref not in per_env[e] for e in per_env):
        return {}
    name = f"vs_{'recal' if ref == 'recalibrated' else ref}_{key}"
    diff = float(np.nanmean([per_env[e][m][key] for e in per_env]) - np.nanmean([per_env[e][ref][key] for e in per_env]))
    lo, hi = mean_interval([a - b for a, b in zip(mine, theirs)])
    return {name: diff, f"{name}_lo": lo, f"{name}_hi": hi}


def floors(mean: dict) -> dict:
    """Per metric, the best nothing-learnt detector on it: {metric: {"method", "value"}}."""
    out = {}
    for k in ("map_full", *CURVE_METRICS):
        cands = {m: mean[m][k] for m in NOTHING_LEARNT if m in mean and np.isfinite(mean[m].get(k, np.nan))}
        if cands:
            best = max(cands, key=cands.get)
            out[k] = {"method": best, "value": cands[best]}
    return out


def _below_floor(method: str, per_env: dict, boots: dict) -> list[str]:
    """Environments where ``method``'s TP@BFD is below that environment's floor (the best
    nothing-learnt TP@BFD there) beyond the noise: the upper end of the paired interval < 0."""
    below = []
    for e, rr in per_env.items():
        cands = [m for m in NOTHING_LEARNT if m in rr and "tp_at_bfd" in rr[m]]
        if method not in rr or "tp_at_bfd" not in rr[method] or not cands:
            continue
        floor = max(cands, key=lambda m: rr[m]["tp_at_bfd"])
        mine, ref = boots.get(e, {}).get(f"{method}/tp_at_bfd"), boots.get(e, {}).get(f"{floor}/tp_at_bfd")
        if mine is not None and ref is not None and interval(mine - ref)[1] < 0:
            below.append(e)
    return below


def _curve_targets(mean: dict, per_env: dict, boots: dict, adapter: str) -> dict:
    """The issue's operating-curve targets for the shipped adapter (``anchored_image`` where it
    ran, else ``anchored``); with ``{adapter}_small``, the gain kept on a third of the pool."""
    a, r = mean[adapter], mean["recalibrated"]
    if "tp_at_bfd" not in a or "tp_at_bfd" not in r:
        return {}
    t = {"mean TP@BFD >= recalibrated + 5, paired interval above 0": {
        "value": a["tp_at_bfd"], "recalibrated": r["tp_at_bfd"], "gain": a.get("vs_recal_tp_at_bfd"),
        "gain_lo": a.get("vs_recal_tp_at_bfd_lo"),
        "met": bool(a["tp_at_bfd"] >= r["tp_at_bfd"] + 5 and a.get("vs_recal_tp_at_bfd_lo", -1.0) > 0)}}
    ft = [mean[m]["tp_at_bfd"] for m in ("full_ft", "full_ft_dual") if m in mean and "tp_at_bfd" in mean[m]]
    if ft:
        t["TP@BFD >= the whole TaskNet fine-tuned on the pool"] = {"value": a["tp_at_bfd"], "full_ft": max(ft),
                                                                 "met": a["tp_at_bfd"] >= max(ft)}
    small = mean.get(f"{adapter}_small", {})
    if "tp_at_bfd" in small:
        gain, gain_small = a["tp_at_bfd"] - r["tp_at_bfd"], small["tp_at_bfd"] - r["tp_at_bfd"]
        t["a third of the pool keeps >= 70 % of the TP@BFD gain"] = {
            "gain": gain, "gain_small": gain_small, "share": gain_small / gain if gain > 0 else math.nan,
            "met": bool(gain > 0 and gain_small >= 0.7 * gain)}
    below = _below_floor(adapter, per_env, boots)
    t["TP@BFD not below the floor (outside the paired interval) on any environment"] = {"below_on": below, "met": not below}
    t["class accuracy on found doors >= 85 % on the mean"] = {"value": a["class_accuracy"], "lo": a.get("class_accuracy_lo"),
                                                           "hi": a.get("class_accuracy_hi"), "met": a["class_accuracy"] >= 85}
    if "tasknet_075" in mean:
        t["door AP no lower than the TaskNet's"] = {"value": a["door_ap"], "tasknet": mean["tasknet_075"]["door_ap"],
                                                    "met": a["door_ap"] >= mean["tasknet_075"]["door_ap"],
                                                    **_paired_mean(adapter, "tasknet_075", "door_ap", per_env, boots)}
    return t


def _summarise(per_env: dict, boots: dict) -> dict:
    names = [m for m in METHODS if all(m in r for r in per_env.values())]
    mean = {m: _mean_entry(m, per_env, boots) for m in names}
    targets = {}
    adapter = next((m for m in ("anchored_image", "anchored") if m in mean), None)
    if adapter is not None:
        targets.update(_curve_targets(mean, per_env, boots, adapter))
    if "anchored" in mean:
        a, r = mean["anchored"], mean["recalibrated"]
        # the floor is the better of the recalibrated and the plain TaskNet over the full curve:
        # a class bias fitted on the pool can lower the full curve on unseen frames
        floor = max(r["map_full"], mean.get("tasknet_075", r)["map_full"])
        targets["mean full-curve mAP >= floor (recalibrated or plain TaskNet) + 5"] = {
            "value": a["map_full"], "floor": floor, "gain": a["map_full"] - floor, "met": a["map_full"] >= floor + 5}
        worse = [e for e, rr in per_env.items()
                 if rr["anchored"]["vs_recal_hi"] < 0 or ("tasknet_075" in rr and rr["anchored"]["map_full"] < rr["tasknet_075"]["map_full_lo"])]
        targets["not below the floor (outside the interval) on any environment"] = {"below_on": worse, "met": not worse}
        bfd_ok = [e for e, rr in per_env.items() if rr["anchored"]["bfd_ok"]]
        targets["BFD <= recalibrated's at the same TP rate, or TP higher at the same BFD"] = {
            "ok_on": bfd_ok, "met": len(bfd_ok) == len(per_env)}
        if "anchored_small" in mean:
            gain, gain_small = a["map_full"] - floor, mean["anchored_small"]["map_full"] - floor
            targets["25 % of the data reaches >= 85 % of the 75 % gain"] = {
                "gain": gain, "gain_small": gain_small, "met": gain > 0 and gain_small >= 0.85 * gain}
        if "tasknet_075" in mean:
            t = mean["tasknet_075"]["map"]
            targets["thresholded mAP >= 1.3x the TaskNet at 0.75"] = {"ratio": a["map"] / t if t else math.nan,
                                                                      "met": bool(t and a["map"] / t >= 1.3)}
        if "oracle" in mean:
            targets["gap to the oracle ceiling"] = {"oracle": mean["oracle"]["map_full"], "gap": mean["oracle"]["map_full"] - a["map_full"]}
        if "tasknet_dual" in mean:
            targets["of which the decoding alone (tasknet_dual - floor)"] = {"gain": mean["tasknet_dual"]["map_full"] - floor}
    return {"mean": mean, "floors": floors(mean), "targets": targets}


def run_yardstick(cfg: YardstickConfig, log: Log = print) -> dict:
    """Every environment -> the JSON document (also written to ``cfg.out``/yardstick.json)."""
    t0 = time.monotonic()
    envs = list(cfg.environments())
    from r2snet.model import load_pretrained

    tasknet = ProposalModel.from_weights(cfg.tasknet, top_k=cfg.k)
    pretrained = load_pretrained(cfg.pretrained)
    per_env, boots = {}, {}
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in envs:
        key = Path(name).stem if name.endswith(".json") else name
        log(f"  {key}:")
        per_env[key], boots[key] = run_environment(name, cfg, tasknet, pretrained, log)
        _write(out / "yardstick.json", {"config": asdict(cfg), "environments": per_env, "partial": True})
    np.savez_compressed(out / "yardstick_boot.npz", **{f"{e}/{m}": v for e, r in boots.items() for m, v in r.items()})
    doc = {"config": asdict(cfg), "environments": per_env, **summarise(per_env, boots),
           "tasknet": {"path": cfg.tasknet, "model_version": tasknet.model_version},
           "seconds": round(time.monotonic() - t0, 1)}
    _write(out / "yardstick.json", doc)
    for name, t in doc["targets"].items():
        log(f"  target: {name}: {t}")
    return doc


def load_run(folder: str | Path) -> tuple[dict, dict, dict]:
    """A finished run's (config, per-environment figures, bootstrap samples) from its folder."""
    folder = Path(folder)
    doc = json.loads((folder / "yardstick.json").read_text())
    boots: dict = {}
    with np.load(folder / "yardstick_boot.npz") as z:
        for key in z.files:
            env, method = key.split("/", 1)
            boots.setdefault(env, {})[method] = z[key]
    return doc["config"], doc["environments"], boots


def combine_runs(folders: list[str | Path], out: str | Path) -> dict:
    """Per-environment figures of several runs on the same frames (later runs override a
    method they also ran) -> one summarised document in ``out``/yardstick.json (and .md, and
    the bootstrap samples in yardstick_boot.npz)."""
    per_env: dict = {}
    boots: dict = {}
    configs = []
    for f in folders:
        cfg, envs, b = load_run(f)
        configs.append(cfg)
        for e, methods in envs.items():
            per_env.setdefault(e, {}).update({m: v for m, v in methods.items() if m != "info"})
            per_env[e]["info"] = methods.get("info", per_env[e].get("info"))
            boots.setdefault(e, {}).update(b.get(e, {}))
    doc = {"config": configs[0], "configs": configs, "combined_from": [str(f) for f in folders], "environments": per_env,
           **summarise(per_env, boots)}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _write(out / "yardstick.json", doc)
    (out / "yardstick.md").write_text(markdown(doc) + "\n")
    # the combined samples too, so a combined folder can itself be combined again (load_run)
    np.savez_compressed(out / "yardstick_boot.npz", **{f"{e}/{m}": v for e, r in boots.items() for m, v in r.items()})
    return doc


def _write(path: Path, doc: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=_json_default))
    tmp.replace(path)


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.bool_):
        return bool(v)
    return str(v)


def _fmt(v, sign: str = "") -> str:
    return "-" if not isinstance(v, (int, float)) or not math.isfinite(v) else f"{v:{sign}.1f}"


def _ci(row: dict, key: str, sign: str = "") -> str:
    return (f"{_fmt(row.get(key), sign)} [{_fmt(row.get(key + '_lo'), sign)}, {_fmt(row.get(key + '_hi'), sign)}]"
            if key in row else "-")


def markdown(doc: dict) -> str:
    """The tables of a yardstick document: the operating curve (TP@BFD per environment, its
    mean and paired difference to the recalibrated TaskNet, door AP and class accuracy; the
    mean curve at each BFD), the floors, and full-curve mAP."""
    envs = list(doc.get("mean_over") or doc["environments"])
    others = [e for e in doc["environments"] if e not in envs]
    cell = lambda e, m, k: _fmt(doc["environments"][e].get(m, {}).get(k))  # noqa: E731
    lines = [] if not any("tp_at_bfd" in row for row in doc["mean"].values()) else _curve_tables(doc, envs, others, cell)
    if doc.get("floors"):
        lines += ["", "Floors (the best nothing-learnt detector per metric): " + "; ".join(
            f"{k} {_fmt(f['value'])} ({f['method']})" for k, f in doc["floors"].items()) + "."]
    lines += ["", "Full-curve mAP:", "",
              "| method | " + " | ".join(envs) + " | mean [95 % CI] | mean vs recalibrated [95 % CI] | TP / FP / BFD (mean) |"
              + "".join(f" {e} (not in the mean) |" for e in others),
              "|---|" + "---|" * (len(envs) + 3 + len(others))]
    for m, row in doc["mean"].items():
        vs = _ci(row, "vs_recal", "+") if m != "recalibrated" else "-"
        lines.append(f"| {m} | " + " | ".join(cell(e, m, "map_full") for e in envs) + f" | {_ci(row, 'map_full')} | {vs} | "
                     f"{row['tp']:.1f} / {row['fp']:.1f} / {row['bfd']:.1f} |" + "".join(f" {cell(e, m, 'map_full')} |" for e in others))
    return "\n".join(lines).lstrip("\n")


def _curve_tables(doc: dict, envs: list, others: list, cell) -> list[str]:
    lines = ["TP@BFD: the mean over BFD <= 0.5 / 1 / 2 / 4 / 8 % of the best TP rate (correct class, % of GT doors).", "",
             "| method | " + " | ".join(envs) + " | mean [95 % CI] | mean vs recalibrated [paired 95 % CI] | door AP | "
             "door AP vs recalibrated [paired 95 % CI] | class accuracy [95 % CI] | " + "".join(f" {e} (not in the mean) |" for e in others),
             "|---|" + "---|" * (len(envs) + 5 + len(others))]
    for m, row in doc["mean"].items():
        lines.append(f"| {m} | " + " | ".join(cell(e, m, "tp_at_bfd") for e in envs)
                     + f" | {_ci(row, 'tp_at_bfd')} | {_ci(row, 'vs_recal_tp_at_bfd', '+') if m != 'recalibrated' else '-'} | "
                     f"{_fmt(row.get('door_ap'))} | {_ci(row, 'vs_recal_door_ap', '+') if m != 'recalibrated' else '-'} | "
                     f"{_ci(row, 'class_accuracy') if 'class_accuracy_lo' in row else _fmt(row.get('class_accuracy'))} |"
                     + "".join(f" {cell(e, m, 'tp_at_bfd')} |" for e in others))
    grid = next((row["curve"]["bfd"] for row in doc["mean"].values() if "curve" in row), None)
    if grid:
        lines += ["", "The operating curve (mean): the best TP rate at BFD <= x % of GT doors.", "",
                  "| method | " + " | ".join(f"BFD <= {_fmt(b)}" for b in grid) + " |", "|---|" + "---|" * len(grid)]
        lines += [f"| {m} | " + " | ".join(_fmt(v) for v in row["curve"]["tp"]) + " |"
                  for m, row in doc["mean"].items() if "curve" in row]
    return lines
