"""Can the anchored head learn to rank doors above background better than the TaskNet does?
(`fleet experiments anchored-prior`)

The anchored adapter's BFD at a given TP rate depends only on how it ranks door boxes against
background boxes. Adapted on a robot's ~300 frames its residual barely moves that ranking
(docs/results.md). This experiment asks whether plenty of data would help: it pre-trains the
same head (same 21 features: the frozen pre-trained R2SNet's head outputs, the TaskNet's
confidence and class log-ratio, the box) on the deployed TaskNet's proposals over many
domain-randomised buildings (fleet/sim/randomise.py; no target or evaluation environment),
and scores it on held-out randomised buildings against the untrained head (which is the
TaskNet with the dual decoding).

Door targets compared: ``binary`` (IoU >= 0.5 with a GT), ``soft``
((IoU - 0.3) / 0.4 clipped to [0, 1]), ``iou`` (the IoU itself on boxes that match a door) and
``keeper`` (only each door's best proposal is a positive; the door's other boxes, which NMS
removes anyway, are left out of the door term; the shipped target, ``r2snet.anchored.door_keepers``).
Reported per epoch: the held-out loss and full-curve mAP with a bootstrap 95 % interval, the
BFD at fixed TP rates (``bfd_curve``) next to the untrained head's, and ``door_ap``: the
class-agnostic AP of the door score alone (one box per proposal, classes ignored), i.e. how
well the head separates doors from background, whatever their class.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from types import SimpleNamespace

import numpy as np
import torch

from cloud_tasknet.inference import ProposalModel
from fleet.experiments.buildings import BuildingsConfig, Log, render_buildings
from perception_common.config import require, setting
from perception_common.yardstick import Scored, bootstrap_weights, interval, paired_difference
from r2snet.anchored import (
    DOOR_TARGETS,
    AnchoredData,
    AnchoredHead,
    AnchoredTrainConfig,
    build_anchored_data,
    door_keepers,
    door_targets,
    fit_standardisation,
    head_loss,
    predict,
    train_head,
)
from r2snet.evaluation import TP_GRID
from r2snet.model import load_pretrained
from r2snet.training import compute_features

__all__ = ["AnchoredPriorConfig", "build_buildings", "train_prior", "run_anchored_prior"]


@dataclass
class AnchoredPriorConfig(BuildingsConfig):
    n_buildings: int = setting(160, "domain-randomised buildings rendered")
    val_buildings: int = setting(30, "buildings held out for scoring, the last ones: held out by building, not by frame")
    epochs: int = setting(6, "training epochs of the anchored head")
    lr: float = setting(1e-3, "learning rate")
    weight_decay: float = setting(0.01, "weight decay")
    batch_size: int = setting(16, "images per training batch")
    targets: tuple[str, ...] = setting(("binary", "soft", "iou", "keeper"), "door targets compared (r2snet.anchored.door_targets)", choices=DOOR_TARGETS)
    n_boot: int = setting(1000, "bootstrap resamples of the held-out frames (the intervals)")
    pretrained: str | None = setting(None, "pre-trained R2SNet weights (none: weights/r2snet_pretrained.safetensors)")

    def __post_init__(self) -> None:
        super().__post_init__()
        self.targets = tuple(self.targets)
        require(self, "val_buildings", 0 < self.val_buildings < self.n_buildings, f"must lie in 1..n_buildings-1 ({self.n_buildings - 1})")
        for name in ("epochs", "batch_size", "n_boot"):
            require(self, name, getattr(self, name) >= 1, "must be >= 1")


def build_buildings(cfg: AnchoredPriorConfig, tasknet, pretrained, log: Log = print) -> tuple[AnchoredData, np.ndarray]:
    """Render every randomised building, propose, and build the head's data (mirrored too)
    -> (AnchoredData of all frames, building index of each frame)."""

    parts, building = [], []
    for a in range(0, cfg.n_buildings, 10):  # ten buildings at a time bound the memory of the images
        data, of_frame = render_buildings(cfg, range(a, min(cfg.n_buildings, a + 10)), tasknet, pretrained.config)
        building += of_frame
        feats = compute_features(pretrained.bfnet, data.images)
        feats_flip = compute_features(pretrained.bfnet, data.images, flip=True)
        parts.append(build_anchored_data(pretrained, data, feats, feats_flip))
        log(f"  buildings {a}..{min(cfg.n_buildings, a + 10) - 1}: {len(of_frame)} frames")
    cat = lambda name: torch.cat([getattr(p, name) for p in parts])  # noqa: E731
    return (AnchoredData(cat("x"), cat("x_flip"), cat("proposals"), cat("valid"), cat("relabel"),
                         [s for p in parts for s in p.samples]), np.asarray(building))


def _class_agnostic(predictions: list, samples: list) -> tuple[list, list]:
    """Every label (predicted and GT) set to 0: door or not, whatever the class."""
    preds = [(b, sc, np.zeros(len(lab), np.int64)) for b, sc, lab in predictions]
    gts = [SimpleNamespace(boxes=s.boxes, labels=np.zeros(len(s.labels), np.int64), difficult=s.difficult,
                           width=s.width, height=s.height) for s in samples]
    return preds, gts


def _evaluate(head: AnchoredHead, val: AnchoredData, weights: np.ndarray,
              reference: Scored | None = None) -> tuple[Scored, dict]:
    scored = Scored.of(predict(head, val), val.samples)
    lo, hi = interval(scored.map_full(weights))
    door = Scored.of(*_class_agnostic(predict(head, val, decoding="argmax"), val.samples))
    figs = {"map_full": scored.map_full(), "map_full_lo": lo, "map_full_hi": hi,
            "bfd_curve": {str(t): scored.bfd_at_tp(t) for t in TP_GRID}, "door_ap": door.map_full()}
    if reference is not None:
        d = paired_difference(scored, reference, weights)
        figs.update(vs_untrained=d["diff"], vs_untrained_lo=d["lo"], vs_untrained_hi=d["hi"])
    return scored, figs


def train_prior(train: AnchoredData, val: AnchoredData, target: str, cfg: AnchoredPriorConfig, weights: np.ndarray,
                reference: Scored, log: Log = print) -> list[dict]:
    """Train a fresh head on ``train`` with door target ``target`` (the adapter's own
    ``train_head``); held-out figures per epoch."""
    epochs = range(1, cfg.epochs + 1)
    tcfg = AnchoredTrainConfig(lr=cfg.lr, weight_decay=cfg.weight_decay, batch_size=cfg.batch_size, door_target=target,
                               seed=cfg.seed)
    _, states = train_head(train, cfg.epochs, tcfg, checkpoints=epochs)
    t_val, w_val = door_targets(target, val.relabel, *door_keepers(val))
    history = []
    for epoch in epochs:
        head = AnchoredHead(tcfg.hidden, tcfg.dropout)
        head.load_state_dict(states[epoch])
        head.eval()
        with torch.no_grad():
            val_loss = float(head_loss(head, val.x, val.proposals, val.valid, val.relabel, t_val, w_val))
        _, figs = _evaluate(head, val, weights, reference)
        history.append({"epoch": epoch, "val_loss": val_loss, **figs})
        log(f"    {target:<6} epoch {epoch}: val loss {val_loss:.4f}, full-curve mAP {figs['map_full']:.1f} "
            f"[{figs['map_full_lo']:.1f}, {figs['map_full_hi']:.1f}], vs untrained {figs['vs_untrained']:+.1f} "
            f"[{figs['vs_untrained_lo']:+.1f}, {figs['vs_untrained_hi']:+.1f}], door AP {figs['door_ap']:.1f}")
    return history


def run_anchored_prior(cfg: AnchoredPriorConfig, log: Log = print) -> dict:
    """-> {"config", "untrained", "targets": {target: [per-epoch figures]}, "best", "seconds"}."""

    t0 = time.monotonic()
    tasknet = ProposalModel.from_weights(cfg.tasknet, top_k=cfg.k)
    pretrained = load_pretrained(cfg.pretrained)
    log(f"anchored prior: {cfg.n_buildings} randomised buildings x {cfg.frames_per_building} frames "
        f"({cfg.val_buildings} held out)")
    data, building = build_buildings(cfg, tasknet, pretrained, log)
    held = building >= cfg.n_buildings - cfg.val_buildings
    train, val = data.subset(np.where(~held)[0].tolist()), data.subset(np.where(held)[0].tolist())
    weights = bootstrap_weights(sum(1 for s in val.samples if len(s.boxes)), cfg.n_boot, cfg.seed)
    untrained = AnchoredHead()
    fit_standardisation(untrained, train)
    untrained_scored, untrained_figs = _evaluate(untrained.eval(), val, weights)
    log(f"    untrained head (the TaskNet, dual decoding): full-curve mAP {untrained_figs['map_full']:.1f} "
        f"[{untrained_figs['map_full_lo']:.1f}, {untrained_figs['map_full_hi']:.1f}], door AP {untrained_figs['door_ap']:.1f}")
    histories = {t: train_prior(train, val, t, cfg, weights, untrained_scored, log) for t in cfg.targets}
    best = {t: max(h, key=lambda r: r["map_full"]) for t, h in histories.items()}
    return {"config": asdict(cfg), "n_train_frames": len(train), "n_val_frames": len(val),
            "untrained": untrained_figs, "targets": histories,
            "best": {t: {k: b[k] for k in ("epoch", "map_full", "vs_untrained", "vs_untrained_lo", "vs_untrained_hi", "door_ap")}
                     for t, b in best.items()},
            "seconds": round(time.monotonic() - t0, 1)}
