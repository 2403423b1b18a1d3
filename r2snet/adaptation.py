"""Adaptation to one robot's labelled samples (what the fleet worker runs for an onboarding job).

    adapt(samples, proposals_fn, config, progress, cancel) -> AdaptationResult

1. Split the robot's samples (seeded) into a training share (the pool) and a held-out share (25 %).
2. Ask the TaskNet (``proposals_fn(images) -> list of [N, 7]``, a Zenoh client call in the
   worker or an in-process ``ProposalModel``) for the raw proposals of every image.
3. Fit the recalibrated TaskNet on the pool (class bias + F1 threshold, ``r2snet.recalibrated``):
   the floor every adapter must beat, and the detector the robot runs when none does.
4. Adapt, by ``method``:
   - ``"anchored"``: the anchored residual head on the frozen pre-trained R2SNet
     (``r2snet.anchored``), epochs chosen by cross-validation on the pool, dual decoding,
     operating threshold chosen on the pool's out-of-fold predictions; seconds of CPU;
   - ``"anchored_image"`` (default): the same head plus its image branch (``r2snet.image_branch``), a
     small CNN over each proposal's crop that corrects the class (and, where the pool's
     cross-validation picks it, the door score), starting from the branch pre-trained on
     randomised buildings (``image_branch_prior``); its epochs, the door output's and the
     decoding (single / dual) chosen on the pool by cross-validated TP@BFD; its candidates about
     double the branch's cross-validation (docs/experiments/yardstick_round5/README.md);
   - ``"r2snet"``: the R2SNet paper's R2SNet adaptation with L_R2S from the pre-trained weights
     (BFNet frozen and its IF cached by default; ``train_bfnet=True`` is the R2SNet paper's recipe).
5. Evaluate on the held-out share with the yardstick (``r2snet.evaluation``): the TaskNet at
   0.75, the recalibrated TaskNet and the adapter, each with full-curve mAP and its bootstrap
   interval, TP / FP / BFD at its operating point, and the adapter's paired difference to the
   recalibrated TaskNet.

The result's ``state_dict`` is the adapter (its kind in ``adapter.kind``, r2snet/adapter_kinds.py;
an anchored adapter also carries its robot's recalibration, so the robot can report all three
detectors); ``recalibrated_state`` is the recalibrated TaskNet as an adapter of its own.

Imports: torch, the model and the anchored head load inside the functions that train, because
``AdaptationConfig`` is read without them (`fleet r2snet`'s flag parser).
"""
from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from perception_common.config import check_types, require, setting
from perception_common.samples import Sample, validate_sample
from perception_common.yardstick import bootstrap_weights
from r2snet.adapters import load_refiner
from r2snet.evaluation import detections, summary
from r2snet.recalibrated import RecalibratedTaskNet, fit_recalibration
from r2snet.refine import check_proposals, tasknet_baseline

__all__ = ["ProgressFn", "ProposalsFn", "AdaptationCancelled", "METHODS", "AdaptationConfig", "AdaptationResult",
           "split_indices", "collect_proposals", "adapter_state", "evaluate_split", "adapt_split", "adapt",
           "save_adapter", "result_summary"]

ProgressFn = Callable[[float, str], None]
ProposalsFn = Callable[[list[np.ndarray]], list[np.ndarray]]


class AdaptationCancelled(RuntimeError):
    """The ``cancel`` event was set; nothing was produced."""


METHODS = ("anchored", "anchored_image", "r2snet")


@dataclass
class AdaptationConfig:
    method: str = setting("anchored_image", "what is fitted (the module docstring)", choices=METHODS)
    k: int = setting(30, "TaskNet proposals per image")
    holdout: float = setting(0.25, "share of the robot's samples held out for the metrics and the gate")
    split_seed: int = setting(0, "seed of the held-out split")
    epochs: int = setting(60, "R2SNet training epochs (method r2snet)")
    batch_size: int | None = setting(None, "images per step (none: the reference's 8 below 120 training images, else 16)")
    lr: float = setting(1e-3, "learning rate (method r2snet)")
    flip: bool = setting(True, "mirrored copies of the training images")
    heads: tuple[str, ...] = setting(("relabel", "rescore", "suppress"), "R2SNet heads trained (method r2snet)",
                                     choices=("relabel", "rescore", "suppress"))
    rescore_loss: str = setting("l1", "rescore head loss: l1, or over (the reference's over-prediction-only)",
                                choices=("l1", "over"))
    suppress_rule: str = setting("paper", 'suppress target: paper, or cover (a GT covers >= 50 % of the box)',
                                 choices=("paper", "cover"))
    train_bfnet: bool = setting(False, "also train BFNet: the R2SNet paper's full recipe (slow on a CPU)")
    conf_threshold: float = setting(0.5, "R2SNet rho_c (method r2snet)")
    confidence: str = setting("argmax", "R2SNet detection score: argmax or expected", choices=("argmax", "expected"))
    tasknet_conf_threshold: float = setting(0.75, "the TaskNet baseline's threshold (the R2SNet paper's rho_c)")
    nms_iou: float = setting(0.5, "IoU above which non-maximum suppression drops the lower-scored box")
    proposal_batch: int = setting(16, "images per TaskNet proposals call")
    seed: int = setting(0, "training seed")
    # 1 by default: on the shared 2-core machines 2 threads measured 2-9x more CPU time per step
    # under load (threads spin-waiting).
    threads: int | None = setting(1, "torch threads, set by the entry point of one adaptation (`fleet r2snet adapt`, "
                                     "the benchmarks; a worker uses its --torch-threads); none: torch's setting")
    n_boot: int = setting(1000, "bootstrap resamples of the held-out share (intervals, the gate's noise)")
    anchored: dict = setting(factory=dict, help_text="AnchoredTrainConfig overrides")
    image_branch: dict = setting(factory=dict, help_text="ImageBranchTrainConfig overrides (method anchored_image)")
    image_branch_prior: str | None = setting("weights/image_branch_prior.safetensors", "the pre-trained image branch the adapter starts from "
                                                   "(`fleet experiments image-branch-prior`; none: a fresh branch)")

    def __post_init__(self) -> None:
        check_types(self)
        self.heads = tuple(self.heads)
        require(self, "holdout", 0.0 < self.holdout < 1.0, "must lie in (0, 1)")
        for name in ("k", "epochs", "proposal_batch", "n_boot"):
            require(self, name, getattr(self, name) >= 1, "must be >= 1")
        require(self, "batch_size", self.batch_size is None or self.batch_size >= 1, "must be >= 1 or none")
        require(self, "threads", self.threads is None or self.threads >= 1, "must be >= 1 or none")


@dataclass
class AdaptationResult:
    state_dict: dict  # str -> torch.Tensor (safetensors-ready): the adapter
    metrics: dict  # {"tasknet": {...}, "recalibrated": {...}, "adapted": {...}, "recalibration": {...}, "n_train", "n_test"}
    config: AdaptationConfig
    seconds: float
    history: list[float] = field(default_factory=list)  # mean training loss per epoch
    timings: dict = field(default_factory=dict)  # seconds per phase
    recalibrated_state: dict = field(default_factory=dict)  # the recalibrated TaskNet as an adapter
    # {"recalibrated" / "adapted": (Scored, threshold, kind)} on the held-out share (not JSON)
    heldout: dict = field(default_factory=dict)


def split_indices(n: int, holdout: float, seed: int) -> tuple[list[int], list[int]]:
    """Seeded shuffle -> (train indices, held-out indices); at least one of each when n >= 2."""
    perm = np.random.default_rng(seed).permutation(n).tolist()
    n_test = int(round(n * holdout))
    n_test = min(max(n_test, 1 if n >= 2 else 0), n - 1) if n >= 2 else 0
    return sorted(perm[n_test:]), sorted(perm[:n_test])


def collect_proposals(images: Sequence[np.ndarray], proposals_fn: ProposalsFn, batch: int = 16,
                      progress: ProgressFn | None = None, cancel: threading.Event | None = None,
                      span: tuple[float, float] = (0.0, 1.0)) -> list[np.ndarray]:
    """proposals_fn over ``images`` in chunks, validating every answer."""
    out: list[np.ndarray] = []
    n = len(images)
    for a in range(0, n, batch):
        if cancel is not None and cancel.is_set():
            raise AdaptationCancelled("cancelled while collecting proposals")
        chunk = list(images[a:a + batch])
        got = list(proposals_fn(chunk))
        if len(got) != len(chunk):
            raise ValueError(f"proposals_fn returned {len(got)} proposal sets for {len(chunk)} images")
        out += [check_proposals(p, f"proposals of image {a + i}") for i, p in enumerate(got)]
        if progress is not None:
            progress(span[0] + (span[1] - span[0]) * min(n, a + batch) / max(n, 1), f"TaskNet proposals {min(n, a + batch)}/{n}")
    return out


def adapter_state(model, config: AdaptationConfig) -> dict:
    """What adaptation changed (+ ``adapter.k``): MLPs and heads, or everything."""
    import torch

    state = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()
             if config.train_bfnet or not k.startswith("bfnet.")}
    state = {k: v for k, v in state.items() if not k.startswith("bfnet.seg_head.")}
    state["adapter.k"] = torch.tensor([config.k], dtype=torch.int64)
    # the BFNet input size, so a full adapter rebuilds the same architecture without a base
    state["adapter.image_height"] = torch.tensor([model.config.image_size[0]], dtype=torch.int64)
    state["adapter.image_width"] = torch.tensor([model.config.image_size[1]], dtype=torch.int64)
    state["adapter.grid"] = torch.tensor([model.config.grid], dtype=torch.int64)
    return state


def evaluate_split(test_samples: Sequence[Sample], test_proposals: Sequence[np.ndarray], refiners: dict,
                   config: AdaptationConfig) -> tuple[dict, dict]:
    """The yardstick on the held-out share -> (metrics {"tasknet": .., "recalibrated": ..,
    "adapted": .., ...}, scored {"recalibrated" / "adapted": (Scored, threshold, kind)}) (see
    the module docstring); ``refiners``: {"recalibrated": .., "adapted": ..} of any kind. The
    scored detectors let the gate compare a champion on the same share without refining again."""
    weights = bootstrap_weights(sum(1 for s in test_samples if len(s.boxes)), config.n_boot, config.split_seed)
    scored = {}
    metrics = {}
    for name in ("recalibrated", "adapted"):
        r = refiners[name]
        thr = r.operating_threshold if r.operating_threshold is not None else config.conf_threshold
        reference = scored["recalibrated"][0] if name == "adapted" else None
        metrics[name], s = summary(detections(r, test_samples, test_proposals), test_samples, thr, weights, reference)
        scored[name] = (s, float(thr), r.kind)
    base = [tasknet_baseline(p, s.width, s.height, config.k, config.nms_iou, 0.0) for p, s in zip(test_proposals, test_samples)]
    metrics["tasknet"], _ = summary([(d.boxes, d.scores, d.labels) for d in base], test_samples,
                                    config.tasknet_conf_threshold, weights, scored["recalibrated"][0])
    metrics["n_gt"] = sum(int((~np.asarray(s.difficult, bool)).sum()) if s.difficult is not None else len(s.boxes)
                          for s in test_samples)
    metrics["n_images_with_doors"] = int(weights.shape[1])
    return metrics, scored


def _adapt_anchored(model, train, config: AdaptationConfig, prog, cancel) -> tuple[dict, dict, list[float], dict]:
    """Anchored head on the frozen ``model`` -> (head state, info, history, timings)."""
    from r2snet.anchored import AnchoredTrainConfig, build_anchored_data, fit_anchored, head_state
    from r2snet.training import compute_features

    timings = {}
    t = time.monotonic()
    prog(0.0, "caching BFNet features")
    f = compute_features(model.bfnet, train.images, cancel=cancel, progress=lambda x, m: prog(0.5 * x, m))
    ff = compute_features(model.bfnet, train.images, flip=True, cancel=cancel) if config.flip else None
    data = build_anchored_data(model, train, f, ff)
    timings["features"] = time.monotonic() - t
    t = time.monotonic()
    prog(0.6, "fitting the anchored head (cross-validated epochs)")
    acfg = AnchoredTrainConfig(**{"nms_iou": config.nms_iou, "flip": config.flip, "seed": config.seed, **config.anchored})
    head, info = fit_anchored(data, acfg)
    timings["train"] = time.monotonic() - t
    if config.method != "anchored_image":
        return head_state(head, config.k, info["threshold"], config.nms_iou, acfg.decoding), info, [], timings
    from r2snet.image_branch import branch_state
    from r2snet.image_branch_training import branch_config, fit_image_adapter

    t = time.monotonic()
    prog(0.75, "training the image branch (cross-validated epochs and decoding)")
    bcfg = branch_config(config.image_branch_prior,
                         **{"nms_iou": config.nms_iou, "flip": config.flip, "seed": config.seed, **config.image_branch})
    branch, binfo = fit_image_adapter(data, train.images, head, bcfg)
    timings["train_image_branch"] = time.monotonic() - t
    info.update(threshold=binfo["threshold"], image_branch={k: binfo[k] for k in ("epochs", "door_epochs", "decoding", "cv_tp_at_bfd") if k in binfo})
    state = head_state(head, config.k, binfo["threshold"], config.nms_iou, binfo["decoding"])
    return {**state, **branch_state(branch)}, info, binfo["history"], timings


def adapt_split(train_samples: Sequence[Sample], train_proposals: Sequence[np.ndarray],
                test_samples: Sequence[Sample], test_proposals: Sequence[np.ndarray],
                config: AdaptationConfig, progress: ProgressFn | None = None, cancel: threading.Event | None = None,
                pretrained: Any = None, span: tuple[float, float] = (0.0, 1.0)) -> AdaptationResult:
    """Adapt on a given train / test split whose proposals are already known (the experiments
    use this directly; ``adapt`` splits and asks the TaskNet first)."""
    from r2snet.model import load_pretrained
    from r2snet.training import TrainingCancelled, build_data

    t0 = time.monotonic()
    lo, hi = span

    def prog(f: float, msg: str) -> None:
        if progress is not None:
            progress(lo + (hi - lo) * f, msg)

    model = load_pretrained(pretrained)
    timings: dict[str, float] = {}
    t = time.monotonic()
    recal, recal_info = fit_recalibration(train_proposals, train_samples, config.k, config.nms_iou)
    timings["recalibration"] = time.monotonic() - t
    info: dict = {}
    try:
        train = build_data(train_samples, train_proposals, config.k, model.config, suppress_rule=config.suppress_rule)
        if config.method in ("anchored", "anchored_image"):
            state, info, history, more = _adapt_anchored(model, train, config, lambda f, m: prog(0.9 * f, m), cancel)
            timings.update(more)
        else:
            state, history, more = _adapt_r2snet(model, train, config, prog, cancel)
            timings.update(more)
        state.update({k: v for k, v in recal.to_state().items() if k.startswith("recalibration.")})
        t = time.monotonic()
        prog(0.9, "evaluating on the held-out share")
        base = model if config.method != "r2snet" else pretrained  # r2snet: trained in place, the state holds it
        refiners = {"recalibrated": RecalibratedTaskNet(recal), "adapted": load_refiner(state, base, nms_iou=config.nms_iou)}
        metrics, scored = evaluate_split(test_samples, test_proposals, refiners, config) if len(test_samples) else ({}, {})
        timings["evaluate"] = time.monotonic() - t
    except TrainingCancelled as e:
        raise AdaptationCancelled(str(e)) from None
    metrics["recalibration"] = {"threshold": recal.threshold, "class_bias": recal.class_bias,
                                "pool_map_full": recal_info["pool_map_full"]}
    if info:
        metrics["anchored"] = {"epochs": info["epochs"], "threshold": info["threshold"],
                               "cv_map_full": info.get("cv_map_full"), **({"image_branch": info["image_branch"]} if "image_branch" in info else {})}
    metrics["kind"] = "r2snet" if config.method == "r2snet" else "r2snet_anchored"
    metrics["n_train"], metrics["n_test"] = len(train), len(test_samples)
    prog(1.0, "done")
    return AdaptationResult(state, metrics, config, time.monotonic() - t0, history, timings, recal.to_state(), scored)


def _adapt_r2snet(model, train, config: AdaptationConfig, prog, cancel) -> tuple[dict, list[float], dict]:
    """The R2SNet paper's R2SNet adaptation of ``model`` (in place) -> (adapter state, history, timings)."""
    from r2snet.training import R2STrainConfig, compute_features, train_r2snet

    timings = {}
    features = None
    t = time.monotonic()
    if not config.train_bfnet:
        prog(0.0, "caching BFNet features")
        f = compute_features(model.bfnet, train.images, cancel=cancel, progress=lambda x, m: prog(0.3 * x, m))
        ff = compute_features(model.bfnet, train.images, flip=True, cancel=cancel) if config.flip else None
        features = (f, ff)
    timings["features"] = time.monotonic() - t
    bs = config.batch_size or (8 if len(train) < 120 else 16)
    tcfg = R2STrainConfig(epochs=config.epochs, batch_size=bs, lr=config.lr, flip=config.flip, heads=config.heads,
                          rescore_loss=config.rescore_loss, train_bfnet=config.train_bfnet, seed=config.seed)
    t = time.monotonic()
    history = train_r2snet(model, train, tcfg, progress=lambda x, m: prog(0.3 + 0.6 * x, m), cancel=cancel, features=features)
    timings["train"] = time.monotonic() - t
    return adapter_state(model, config), history, timings


def adapt(samples: list[Sample], proposals_fn: ProposalsFn, config: AdaptationConfig | None = None,
          progress: ProgressFn | None = None, cancel: threading.Event | None = None,
          pretrained: Any = None, split: tuple[list[int], list[int]] | None = None) -> AdaptationResult:
    """Adapt R2SNet to ``samples`` (see the module docstring). ``pretrained``: an R2SNet, a
    weights path, or None for weights/r2snet_pretrained.safetensors; ``split``: (train, held-out)
    indices into ``samples`` (None: ``split_indices``; samples in neither are proposed, not
    used). Raises AdaptationCancelled when ``cancel`` is set, ValueError on unusable input."""
    cfg = config or AdaptationConfig()
    t0 = time.monotonic()
    samples = list(samples)
    if len(samples) < 2:
        raise ValueError(f"adaptation needs at least 2 labelled samples, got {len(samples)}")
    for i, s in enumerate(samples):
        validate_sample(s, f"sample {i}")
    train_idx, test_idx = split or split_indices(len(samples), cfg.holdout, cfg.split_seed)
    if not train_idx or (split is not None and set(train_idx) & set(test_idx)):
        raise ValueError(f"adaptation needs training samples apart from the held-out ones ({len(train_idx)} given)")
    if progress is not None:
        progress(0.0, f"{len(train_idx)} training / {len(test_idx)} held-out samples")
    proposals = collect_proposals([s.image for s in samples], proposals_fn, cfg.proposal_batch, progress, cancel, (0.0, 0.1))
    t_props = time.monotonic() - t0
    res = adapt_split([samples[i] for i in train_idx], [proposals[i] for i in train_idx],
                      [samples[i] for i in test_idx], [proposals[i] for i in test_idx],
                      cfg, progress, cancel, pretrained, span=(0.1, 1.0))
    res.timings["proposals"] = t_props
    res.seconds = time.monotonic() - t0
    return res


# ------------------------------------------------------------------------ adapter files
def save_adapter(state_dict: dict, path: str | Path, metadata: dict | None = None) -> Path:
    """Adapter state dict -> ``path`` (safetensors, metadata in the header and in a JSON file
    beside it), written atomically."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {str(k): (v if isinstance(v, str) else json.dumps(v, default=str)) for k, v in (metadata or {}).items()}
    meta.setdefault("format", "r2snet-adapter-v1")
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().contiguous().cpu() for k, v in state_dict.items()}, str(tmp), metadata=meta)
    tmp.replace(path)
    side = path.with_suffix(".json")
    tmp_json = side.with_name(side.name + ".tmp")
    tmp_json.write_text(json.dumps(metadata or {}, indent=2, default=str))
    tmp_json.replace(side)
    return path


def result_summary(res: AdaptationResult) -> dict:
    """JSON-able summary of an AdaptationResult (no tensors)."""
    return {"metrics": res.metrics, "config": asdict(res.config), "seconds": res.seconds, "timings": res.timings,
            "history": res.history}
