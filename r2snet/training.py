"""R2SNet targets, losses, data and training loops (BFNet segmentation pre-training and R2SNet
training), shared by the pre-training pipeline (`fleet.pipelines.r2snet_pretrain`), the adaptation function
(`r2snet.adaptation`) and the experiments (`fleet.experiments.paper`).

Targets (spec "Targets", paper Sec. III-B), per proposal p with matched GT g = argmax IoU:
- relabel: class(g) + 1 if IoU >= 0.5 else 0 (background)                      [k] int64
- rescore: bins i = 0..9, t_i = exp(-(i - mu)^2 / 2) / sqrt(2 pi), mu = min(floor(IoU / 0.1), 9)
  (a sigma = 1 Gaussian, not renormalised)                                     [k, 10] float32
- suppress: 1 (object) iff the relabel target is not background (the R2SNet paper's rule; the
  reference's "a GT covers >= 50 % of the proposal" is available as ``suppress_rule="cover"``)
                                                                                [k] int64
- segmentation (BFNet pre-training): grid cell = 1 where any GT box covers it  [32, 32] float32
IoU is computed on normalised boxes: it is invariant to scaling the axes, so it equals the
pixel IoU.

Losses: L_cls = CE(relabel), L_res = L1(softmax(rescore), t) summed over bins (paper; the
reference's over-prediction-only variant is ``rescore_loss="over"``), L_sup = CE(suppress),
each a mean over the valid proposals; L_R2S = their sum over the heads in use.
L_seg = per-cell binary cross-entropy (paper; ``seg_loss="reference"`` is the reference's
-log(mean p on door cells) - log(1 - mean p on background cells)).

Data layout (``R2SData``): images as resized RGB uint8 [N, h, w, 3] (normalised per batch),
proposals padded to k [N, k, 7] with a validity mask [N, k], targets precomputed. Horizontal
flip augmentation mirrors the image (or the cached IF) and the proposals (cx -> 1 - cx);
the targets are flip-invariant (targets computed before the transform, as the reference does).
"""
from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from perception_common.boxes import pairwise_iou
from perception_common.runtime.rng import restores_torch_rng
from perception_common.samples import Sample
from r2snet.model import GRID, IMAGENET_MEAN, IMAGENET_STD, NUM_BINS, BFNet, R2SNet, R2SNetConfig, box_masks
from r2snet.refine import ALL_HEADS, Detections, RefineConfig, pad_proposals, refine_outputs

__all__ = ["TrainingCancelled", "rescore_target", "cxcywh_to_xyxy", "proposal_targets", "normalised_gt",
           "segmentation_target", "r2s_losses", "seg_loss", "R2SData", "resize_images", "normalise",
           "build_data", "flip_proposals", "compute_features", "SegTrainConfig", "R2STrainConfig",
           "make_adam", "train_bfnet_segmentation", "train_r2snet", "predict_outputs",
           "detections_from_outputs"]

ProgressFn = Callable[[float, str], None]


class TrainingCancelled(RuntimeError):
    """Raised inside a training loop when its ``cancel`` event is set."""


# ---------------------------------------------------------------------------- targets
def rescore_target(iou: np.ndarray) -> np.ndarray:
    """IoU [k] -> Gaussian bin target [k, 10] peaking at bin floor(IoU / 0.1) (clipped to 9)."""
    iou = np.asarray(iou, np.float64).reshape(-1)
    mu = np.clip(np.floor(iou / 0.1 + 1e-9), 0, NUM_BINS - 1)
    i = np.arange(NUM_BINS, dtype=np.float64)
    return (np.exp(-((i[None, :] - mu[:, None]) ** 2) / 2.0) / math.sqrt(2.0 * math.pi)).astype(np.float32)


def cxcywh_to_xyxy(b: np.ndarray) -> np.ndarray:
    b = np.asarray(b, np.float32).reshape(-1, 4)
    return np.stack([b[:, 0] - b[:, 2] / 2, b[:, 1] - b[:, 3] / 2, b[:, 0] + b[:, 2] / 2, b[:, 1] + b[:, 3] / 2], axis=1)


def proposal_targets(proposals: np.ndarray, gt_xyxy_norm: np.ndarray, gt_labels: np.ndarray,
                     iou_threshold: float = 0.5, suppress_rule: str = "paper") -> dict[str, np.ndarray]:
    """Targets of k proposals [k, 7] against one image's GT (normalised xyxy [n, 4], labels [n]).

    -> {"relabel" [k] int64 (0 bg, 1 closed, 2 open), "rescore" [k, 10], "suppress" [k] int64
    (1 object), "iou" [k] (IoU with the matched GT, 0 without GT)}."""
    p = np.asarray(proposals, np.float32).reshape(-1, 7)
    gt = np.asarray(gt_xyxy_norm, np.float32).reshape(-1, 4)
    labels = np.asarray(gt_labels, np.int64).reshape(-1)
    k = len(p)
    pb = cxcywh_to_xyxy(p[:, :4])
    relabel = np.zeros(k, np.int64)
    best_iou = np.zeros(k, np.float32)
    if len(gt) and k:
        iou = pairwise_iou(pb, gt)  # [k, n]
        best = np.argmax(iou, axis=1)
        best_iou = iou[np.arange(k), best]
        relabel = np.where(best_iou >= iou_threshold, labels[best] + 1, 0).astype(np.int64)
    if suppress_rule == "paper":
        suppress = (relabel > 0).astype(np.int64)
    elif suppress_rule == "cover":  # reference: some GT covers >= 50 % of the proposal's own area
        suppress = np.zeros(k, np.int64)
        if len(gt) and k:
            ix = np.clip(np.minimum(pb[:, None, 2], gt[None, :, 2]) - np.maximum(pb[:, None, 0], gt[None, :, 0]), 0, None)
            iy = np.clip(np.minimum(pb[:, None, 3], gt[None, :, 3]) - np.maximum(pb[:, None, 1], gt[None, :, 1]), 0, None)
            area = np.clip(pb[:, 2] - pb[:, 0], 1e-12, None) * np.clip(pb[:, 3] - pb[:, 1], 1e-12, None)
            suppress = ((ix * iy).max(axis=1) / area >= 0.5).astype(np.int64)
    else:
        raise ValueError(f"suppress_rule must be 'paper' or 'cover', got {suppress_rule!r}")
    return {"relabel": relabel, "rescore": rescore_target(best_iou), "suppress": suppress, "iou": best_iou}


def normalised_gt(sample: Sample) -> np.ndarray:
    """The sample's pixel xyxy boxes divided by its width / height -> [n, 4]."""
    return (sample.boxes / np.asarray([sample.width, sample.height, sample.width, sample.height], np.float32)).astype(np.float32)


def segmentation_target(gt_xyxy_norm: np.ndarray, grid: int = GRID) -> np.ndarray:
    """[n, 4] normalised xyxy -> [grid, grid] (rows = y, cols = x): 1 where a door box covers
    the cell, using the same corner mapping (phi) as the R2SNet box masks."""
    gt = np.asarray(gt_xyxy_norm, np.float32).reshape(-1, 4)
    if len(gt) == 0:
        return np.zeros((grid, grid), np.float32)
    cxcywh = np.stack([(gt[:, 0] + gt[:, 2]) / 2, (gt[:, 1] + gt[:, 3]) / 2, gt[:, 2] - gt[:, 0], gt[:, 3] - gt[:, 1]], 1)
    m = box_masks(torch.from_numpy(cxcywh)[None], grid)[0]  # [n, grid, grid]
    return m.amax(dim=0).numpy().astype(np.float32)


# ----------------------------------------------------------------------------- losses
def r2s_losses(outputs: dict[str, torch.Tensor], targets: dict[str, torch.Tensor], valid: torch.Tensor,
               heads: Sequence[str] = ALL_HEADS, rescore_loss: str = "l1") -> dict[str, torch.Tensor]:
    """outputs (logits [B, k, 3 / 10 / 2]), targets (relabel [B, k], rescore [B, k, 10],
    suppress [B, k]), valid [B, k] bool -> {"total", "cls", "res", "sup"} (scalars; the parts
    of heads not in use are reported but not added)."""
    v = valid.reshape(-1)
    n = v.sum().clamp_min(1)
    parts: dict[str, torch.Tensor] = {}
    ce = F.cross_entropy(outputs["relabel"].reshape(-1, 3), targets["relabel"].reshape(-1), reduction="none")
    parts["cls"] = (ce * v).sum() / n
    prob = outputs["rescore"].softmax(-1).reshape(-1, NUM_BINS)
    t = targets["rescore"].reshape(-1, NUM_BINS)
    if rescore_loss == "l1":
        res = (prob - t).abs().sum(-1)
    elif rescore_loss == "over":  # reference: only over-prediction is penalised
        res = (prob - t).clamp_min(1e-15).sum(-1)
    else:
        raise ValueError(f"rescore_loss must be 'l1' or 'over', got {rescore_loss!r}")
    parts["res"] = (res * v).sum() / n
    sup = F.cross_entropy(outputs["suppress"].reshape(-1, 2), targets["suppress"].reshape(-1), reduction="none")
    parts["sup"] = (sup * v).sum() / n
    use = {"relabel": "cls", "rescore": "res", "suppress": "sup"}
    parts["total"] = sum(parts[use[h]] for h in heads)
    return parts


def seg_loss(logits: torch.Tensor, target: torch.Tensor, mode: str = "bce") -> torch.Tensor:
    """Door-cell logits [B, G, G] and 0/1 target [B, G, G] -> L_seg (scalar)."""
    if mode == "bce":
        return F.binary_cross_entropy_with_logits(logits, target)
    if mode == "reference":
        p = torch.sigmoid(logits).flatten(1)
        t = target.flatten(1)
        n_door = t.sum(1)
        door = -torch.log((p * t).sum(1) / n_door.clamp_min(1) + 1e-7) * (n_door > 0)
        bg = -torch.log(1 - (p * (1 - t)).sum(1) / (1 - t).sum(1).clamp_min(1) + 1e-7)
        return (door + bg).mean()
    raise ValueError(f"seg_loss must be 'bce' or 'reference', got {mode!r}")


# ------------------------------------------------------------------------------- data
@dataclass
class R2SData:
    """Everything training and evaluation need for N images at a fixed k."""

    images: torch.Tensor  # uint8 [N, h, w, 3] RGB, resized to the model's image_size
    proposals: torch.Tensor  # float32 [N, k, 7], padded
    valid: torch.Tensor  # bool [N, k]
    relabel: torch.Tensor  # int64 [N, k]
    rescore: torch.Tensor  # float32 [N, k, 10]
    suppress: torch.Tensor  # int64 [N, k]
    seg: torch.Tensor  # float32 [N, G, G]
    samples: list[Sample] = field(default_factory=list)  # ground truth, for evaluation
    raw_proposals: list[np.ndarray] = field(default_factory=list)  # unpadded TaskNet proposals [N_i, 7]

    def __len__(self) -> int:
        return int(self.proposals.shape[0])

    @property
    def k(self) -> int:
        return int(self.proposals.shape[1])

    def subset(self, idx: Sequence[int]) -> R2SData:
        ix = torch.as_tensor(list(idx), dtype=torch.long)
        return R2SData(self.images[ix], self.proposals[ix], self.valid[ix], self.relabel[ix], self.rescore[ix],
                       self.suppress[ix], self.seg[ix], [self.samples[i] for i in idx] if self.samples else [],
                       [self.raw_proposals[i] for i in idx] if self.raw_proposals else [])


def resize_images(images: Sequence[np.ndarray], config: R2SNetConfig) -> torch.Tensor:
    """BGR uint8 images -> RGB uint8 [N, h, w, 3] at ``config.image_size``."""
    h, w = config.image_size
    out = np.empty((len(images), h, w, 3), np.uint8)
    for i, img in enumerate(images):
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        out[i] = img[:, :, ::-1]
    return torch.from_numpy(out)


def normalise(images_u8: torch.Tensor) -> torch.Tensor:
    """RGB uint8 [B, h, w, 3] -> ImageNet-normalised float [B, 3, h, w]."""
    x = images_u8.permute(0, 3, 1, 2).float().div_(255.0)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return ((x - mean) / std).contiguous()


def build_data(samples: Sequence[Sample], proposals: Sequence[np.ndarray], k: int, config: R2SNetConfig,
               iou_threshold: float = 0.5, suppress_rule: str = "paper") -> R2SData:
    """Samples + their raw TaskNet proposals ([N_i, 7] each) -> R2SData at ``k``."""
    if len(samples) != len(proposals):
        raise ValueError(f"{len(samples)} samples but {len(proposals)} proposal sets")
    props, valids, rel, res, sup, seg = [], [], [], [], [], []
    for s, p in zip(samples, proposals):
        padded, valid = pad_proposals(p, k)
        gt = normalised_gt(s)
        t = proposal_targets(padded, gt, s.labels, iou_threshold, suppress_rule)
        props.append(padded)
        valids.append(valid)
        rel.append(t["relabel"])
        res.append(t["rescore"])
        sup.append(t["suppress"])
        seg.append(segmentation_target(gt, config.grid))
    g = config.grid
    return R2SData(
        images=resize_images([s.image for s in samples], config) if samples else torch.zeros((0, *config.image_size, 3), dtype=torch.uint8),
        proposals=torch.from_numpy(np.stack(props)) if props else torch.zeros((0, k, 7)),
        valid=torch.from_numpy(np.stack(valids)) if valids else torch.zeros((0, k), dtype=torch.bool),
        relabel=torch.from_numpy(np.stack(rel)) if rel else torch.zeros((0, k), dtype=torch.long),
        rescore=torch.from_numpy(np.stack(res)) if res else torch.zeros((0, k, NUM_BINS)),
        suppress=torch.from_numpy(np.stack(sup)) if sup else torch.zeros((0, k), dtype=torch.long),
        seg=torch.from_numpy(np.stack(seg)) if seg else torch.zeros((0, g, g)),
        samples=list(samples), raw_proposals=[np.asarray(p, np.float32) for p in proposals],
    )


def flip_proposals(p: torch.Tensor) -> torch.Tensor:
    """Mirror normalised proposals [..., 7] horizontally (cx -> 1 - cx)."""
    q = p.clone()
    q[..., 0] = 1.0 - q[..., 0]
    return q


@torch.no_grad()
def compute_features(bfnet: BFNet, images_u8: torch.Tensor, batch_size: int = 16, flip: bool = False,
                     progress: ProgressFn | None = None, cancel: threading.Event | None = None) -> torch.Tensor:
    """IF of every image with BFNet in eval mode: uint8 [N, h, w, 3] -> float32 [N, 8, G, G].
    ``flip``: of the horizontally mirrored images instead."""
    was_training = bfnet.training
    bfnet.eval()
    out = []
    n = images_u8.shape[0]
    for a in range(0, n, batch_size):
        if cancel is not None and cancel.is_set():
            raise TrainingCancelled("cancelled while computing features")
        x = images_u8[a:a + batch_size]
        if flip:
            x = x.flip(2)
        out.append(bfnet(normalise(x)))
        if progress is not None:
            progress(min(1.0, (a + batch_size) / max(n, 1)), f"features {min(n, a + batch_size)}/{n}")
    bfnet.train(was_training)
    return torch.cat(out) if out else torch.zeros((0, 8, bfnet.grid, bfnet.grid))


# ------------------------------------------------------------------------- train loops
@dataclass
class SegTrainConfig:
    """BFNet segmentation pre-training (reference: Adam 1e-3 constant, 60 epochs, batch 16)."""

    epochs: int = 60
    batch_size: int = 16
    lr: float = 1e-3
    flip: bool = True
    loss: str = "bce"  # "bce" (paper) or "reference"
    seed: int = 0
    max_seconds: float | None = None  # stop after this much training time (then not deterministic)


@dataclass
class R2STrainConfig:
    """R2SNet training (pre-training and adaptation).

    ``train_bfnet``: False freezes all of BFNet and trains the MLPs and heads on cached IF
    (computed once per image, and once more mirrored if ``flip``); True is the R2SNet paper's recipe
    (BFNet trained too, except the modules in ``freeze``)."""

    epochs: int = 60
    batch_size: int = 16
    lr: float = 1e-3
    flip: bool = True
    heads: tuple[str, ...] = ALL_HEADS
    rescore_loss: str = "l1"  # "l1" (paper) or "over" (reference)
    train_bfnet: bool = False
    freeze: tuple[str, ...] = ("stem", "layer0")  # BFNet modules kept frozen when train_bfnet
    seed: int = 0
    max_seconds: float | None = None


def make_adam(params, lr: float) -> torch.optim.Optimizer:
    """Adam (fused kernel where this torch build has it: 4x cheaper steps on the CPU)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr)


def _batches(n: int, batch_size: int, gen: torch.Generator) -> list[torch.Tensor]:
    perm = torch.randperm(n, generator=gen)
    return [perm[a:a + batch_size] for a in range(0, n, batch_size)]


@restores_torch_rng
def train_bfnet_segmentation(bfnet: BFNet, data: R2SData, config: SegTrainConfig | None = None,
                             progress: ProgressFn | None = None, cancel: threading.Event | None = None,
                             show_bar: bool = False) -> list[float]:
    """Pre-train BFNet (with its seg head) on L_seg. Returns the mean loss of every epoch."""
    cfg = config or SegTrainConfig()
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    opt = make_adam(bfnet.parameters(), cfg.lr)
    bfnet.train()

    def step(idx: torch.Tensor) -> float:
        x, y = data.images[idx], data.seg[idx]
        if cfg.flip:
            f = torch.rand(len(idx), generator=gen) < 0.5
            x = torch.where(f[:, None, None, None], x.flip(2), x)
            y = torch.where(f[:, None, None], y.flip(2), y)
        loss = seg_loss(bfnet.segment_logits(bfnet(normalise(x))), y, cfg.loss)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.item()

    history = _run_epochs(step, len(data), cfg.batch_size, cfg.epochs, gen, "BFNet", show_bar, progress, cancel, cfg.max_seconds)
    bfnet.eval()
    return history


def _run_epochs(step: Callable[[torch.Tensor], float], n: int, batch_size: int, epochs: int, gen: torch.Generator,
                name: str, show_bar: bool, progress: ProgressFn | None, cancel: threading.Event | None,
                max_seconds: float | None) -> list[float]:
    """The training loop both stages share: ``epochs`` shuffled passes of ``step(batch indices)
    -> loss`` with a progress bar / callback, cancellation and an optional wall-clock cap.
    Returns the mean loss of every epoch run."""
    total_steps = epochs * math.ceil(n / batch_size)
    bar = _bar(show_bar, total_steps, name)
    history: list[float] = []
    t0 = time.monotonic()
    done = 0
    try:
        for epoch in range(epochs):
            total, count = 0.0, 0
            for idx in _batches(n, batch_size, gen):
                if cancel is not None and cancel.is_set():
                    raise TrainingCancelled(f"cancelled during {name} training")
                loss = step(idx)
                total += loss * len(idx)
                count += len(idx)
                done += 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss:.4f}")
                if progress is not None:
                    progress(done / total_steps, f"{name} epoch {epoch + 1}/{epochs} loss {loss:.4f}")
                if max_seconds is not None and time.monotonic() - t0 > max_seconds:
                    break
            history.append(total / max(count, 1))
            if max_seconds is not None and time.monotonic() - t0 > max_seconds:
                break
    finally:
        if bar is not None:
            bar.close()
    return history


def _bar(show: bool, total: int, desc: str):
    if not show:
        return None
    return tqdm(total=total, desc=desc, unit="step", dynamic_ncols=True)


def _set_trainable(model: R2SNet, cfg: R2STrainConfig) -> list[torch.nn.Parameter]:
    """requires_grad per the config; returns the trainable parameters."""
    for p in model.parameters():
        p.requires_grad_(True)
    for p in model.bfnet.seg_head.parameters():
        p.requires_grad_(False)
    frozen = list(cfg.freeze) if cfg.train_bfnet else ["stem", "layer0", "layer1", "layer2", "layer3", "coarse", "mid", "fine", "mix"]
    for name in frozen:
        for p in getattr(model.bfnet, name).parameters():
            p.requires_grad_(False)
    return [p for p in model.parameters() if p.requires_grad]


def _train_mode(model: R2SNet, cfg: R2STrainConfig) -> None:
    """Train mode for the trained parts; frozen BFNet modules stay in eval (fixed BN stats)."""
    model.train()
    if not cfg.train_bfnet:
        model.bfnet.eval()
    else:
        for name in cfg.freeze:
            getattr(model.bfnet, name).eval()


@restores_torch_rng
def train_r2snet(model: R2SNet, data: R2SData, config: R2STrainConfig | None = None,
                 progress: ProgressFn | None = None, cancel: threading.Event | None = None,
                 features: tuple[torch.Tensor, torch.Tensor | None] | None = None,
                 show_bar: bool = False) -> list[float]:
    """Train R2SNet on ``data`` with L_R2S. Returns the mean training loss of every epoch.

    With ``train_bfnet=False`` IF is computed once (or taken from ``features`` = (IF [N,8,G,G],
    mirrored IF or None)) and only the MLPs and heads learn."""
    cfg = config or R2STrainConfig()
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    params = _set_trainable(model, cfg)
    opt = make_adam(params, cfg.lr)
    n = len(data)
    feats = feats_flip = None
    if not cfg.train_bfnet:
        if features is not None:
            feats, feats_flip = features
        else:
            feats = compute_features(model.bfnet, data.images, cancel=cancel)
            feats_flip = compute_features(model.bfnet, data.images, flip=True, cancel=cancel) if cfg.flip else None
    _train_mode(model, cfg)

    def step(idx: torch.Tensor) -> float:
        props = data.proposals[idx]
        flip = (torch.rand(len(idx), generator=gen) < 0.5) if cfg.flip else torch.zeros(len(idx), dtype=torch.bool)
        props = torch.where(flip[:, None, None], flip_proposals(props), props)
        if cfg.train_bfnet:
            x = data.images[idx]
            x = torch.where(flip[:, None, None, None], x.flip(2), x)
            out = model(normalise(x), props)
        else:
            f = feats[idx]
            if feats_flip is not None:
                f = torch.where(flip[:, None, None, None], feats_flip[idx], f)
            out = model.forward_features(f, props)
        targets = {"relabel": data.relabel[idx], "rescore": data.rescore[idx], "suppress": data.suppress[idx]}
        loss = r2s_losses(out, targets, data.valid[idx], cfg.heads, cfg.rescore_loss)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.item()

    history = _run_epochs(step, n, cfg.batch_size, cfg.epochs, gen, "R2SNet", show_bar, progress, cancel, cfg.max_seconds)
    for p in model.parameters():
        p.requires_grad_(True)
    model.eval()
    return history


# ---------------------------------------------------------------------------- predict
@torch.no_grad()
def predict_outputs(model: R2SNet, data: R2SData, features: torch.Tensor | None = None,
                    batch_size: int = 32) -> dict[str, np.ndarray]:
    """Head logits of every image: {"relabel" [N,k,3], "rescore" [N,k,10], "suppress" [N,k,2]}.
    Uses ``features`` (IF [N,8,G,G]) when given, else runs BFNet on the images."""
    model.eval()
    outs: dict[str, list[np.ndarray]] = {"relabel": [], "rescore": [], "suppress": []}
    for a in range(0, len(data), batch_size):
        props = data.proposals[a:a + batch_size]
        if features is not None:
            o = model.forward_features(features[a:a + batch_size], props)
        else:
            o = model(normalise(data.images[a:a + batch_size]), props)
        for name in outs:
            outs[name].append(o[name].numpy())
    return {name: (np.concatenate(v) if v else np.zeros((0, data.k, 1), np.float32)) for name, v in outs.items()}


def detections_from_outputs(data: R2SData, outputs: dict[str, np.ndarray], config: RefineConfig) -> list[Detections]:
    """Refined detections of every image of ``data`` (pixel boxes in each sample's size)."""
    dets = []
    for i, s in enumerate(data.samples):
        per = {name: v[i] for name, v in outputs.items()}
        dets.append(refine_outputs(data.proposals[i].numpy(), per, data.valid[i].numpy(), s.width, s.height, config))
    return dets
