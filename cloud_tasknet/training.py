"""Training and calibration of the built-in TaskNet, generic over ``Sample`` lists.

Recipe (a dense one-stage detector, SSD / RetinaNet style):
- anchor assignment per image: IoU >= ``pos_iou`` with a (non-difficult) GT box -> positive
  of that GT's class; every GT also claims its best anchor(s) (thin side-wall doors reach
  IoU 0.5 with no anchor); IoU < ``neg_iou`` -> background; in between, or overlapping a
  difficult box, -> ignored;
- softmax focal loss over {bg, closed, open} on every non-ignored anchor (default; it learned
  faster here than cross-entropy with 3:1 hard-negative mining, which ``cls_loss="ohem"``
  keeps: ``neg_ratio`` : 1, at least ``min_neg`` per image), smooth-L1 on the positives' box
  coding, both normalised by the number of positives;
- AdamW, linear warm-up then cosine decay over the time budget (or ``max_steps``), an
  exponential moving average of the weights used as the final model;
- augmentation on the fly: horizontal flip and photometric jitter (brightness, contrast,
  saturation, colour cast, gamma, sensor noise).

``calibrate`` then fits the confidence map on held-out frames (see ``cloud_tasknet.model``).
Deterministic for a given seed and ``max_steps`` (a wall-clock budget stops after however many
steps fit, so the step count depends on the machine).
"""
from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from cloud_tasknet.anchors import BOX_CODER_WEIGHTS, box_iou, encode
from cloud_tasknet.inference import ProposalModel
from cloud_tasknet.model import TaskNet, TaskNetConfig
from cloud_tasknet.weights import load_tasknet
from perception_common.boxes import nms, pairwise_iou
from perception_common.metrics import detections_from_proposals
from perception_common.runtime.rng import restores_torch_rng
from perception_common.samples import Sample

__all__ = ["TaskNetTrainConfig", "prepare_samples", "augment", "assign_targets", "detection_loss",
           "train_tasknet", "evaluate_loss", "calibration_data", "fit_platt", "expected_calibration_error",
           "calibrate", "finetune_tasknet"]

ProgressFn = Callable[[float, str], None]


@dataclass
class TaskNetTrainConfig:
    """Settings of ``train_tasknet`` (loadable with ``perception_common.config.load_config``)."""

    minutes: float = 13.0  # wall-clock budget of the optimisation loop
    cpu_minutes: float | None = None  # optional CPU-time budget (process time, all threads) reached first
    max_steps: int | None = None  # if set, train exactly this many steps (deterministic schedule)
    batch_size: int = 16
    lr: float = 3e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    final_lr_fraction: float = 0.02
    seed: int = 0
    threads: int = 2
    pos_iou: float = 0.5
    neg_iou: float = 0.4
    # "focal": softmax focal loss on every anchor; "ohem": cross-entropy on positives + hard negatives.
    # Measured on these machines at equal CPU time (~2.5 CPU-min): focal 22.6 vs ohem 13.5 mAP.
    cls_loss: str = "focal"
    focal_gamma: float = 2.0
    neg_ratio: float = 3.0
    min_neg: int = 16
    box_loss_weight: float = 1.0
    flip_prob: float = 0.5
    photometric: float = 1.0  # strength of the photometric jitter (0 = off)
    ema_decay: float = 0.999
    model: dict = field(default_factory=dict)  # TaskNetConfig fields to override
    # start from these TaskNet weights (a second training stage with a fresh schedule) instead of
    # random initialisation; the architecture comes from the file and ``model`` must then be empty
    init_weights: str | None = None


# ----------------------------------------------------------------------------- data
@dataclass
class _Prepared:
    images: torch.Tensor  # uint8 [n, H, W, 3] at the network input size
    boxes: list  # float32 tensors [m_i, 4] in input pixels
    labels: list  # int64 tensors [m_i]
    difficult: list  # bool tensors [m_i]


def prepare_samples(samples: Sequence[Sample], width: int, height: int) -> _Prepared:
    """Resize every sample to the network input size (boxes scaled alike)."""
    if not samples:
        raise ValueError("no training samples")
    imgs = np.empty((len(samples), height, width, 3), np.uint8)
    boxes, labels, diff = [], [], []
    for i, s in enumerate(samples):
        sx, sy = width / s.width, height / s.height
        imgs[i] = s.image if (s.width, s.height) == (width, height) else cv2.resize(s.image, (width, height), interpolation=cv2.INTER_AREA)
        b = s.boxes.astype(np.float32) * np.array([sx, sy, sx, sy], np.float32)
        boxes.append(torch.from_numpy(b.reshape(-1, 4)))
        labels.append(torch.from_numpy(s.labels.astype(np.int64)))
        diff.append(torch.from_numpy(s.difficult.astype(bool)))
    return _Prepared(torch.from_numpy(imgs), boxes, labels, diff)


def augment(images: torch.Tensor, boxes: list, gen: torch.Generator, flip_prob: float, strength: float) -> tuple[torch.Tensor, list]:
    """uint8 [B, H, W, 3] -> float [B, 3, H, W] (BGR 0-255) with flips and photometric jitter;
    ``boxes`` (xyxy input pixels per image) are flipped alike.

    Done on uint8 with OpenCV, per image (cheap on 2 cores): brightness, contrast and gamma as
    one 256-entry lookup table, saturation and colour cast as one 3x3 colour matrix, a flip;
    sensor noise is added to about a third of the images."""
    b, h, w, _ = images.shape
    flip = (torch.rand(b, generator=gen) < flip_prob).tolist()
    r = torch.rand(b, 8, generator=gen).numpy().astype(np.float64)  # all random draws, one call
    imgs = images.numpy()
    out = np.empty_like(imgs)
    s = float(strength)
    v = np.arange(256, dtype=np.float64) / 255.0
    for i in range(b):
        img = imgs[i]
        if s > 0:
            gamma = math.exp(0.3 * s * (2 * r[i, 0] - 1))
            contrast = 1 + 0.35 * s * (2 * r[i, 1] - 1)
            bright = 1 + 0.35 * s * (2 * r[i, 2] - 1)
            lut = np.clip(((v ** gamma - 0.5) * contrast + 0.5) * bright * 255.0, 0, 255).round().astype(np.uint8)
            img = cv2.LUT(img, lut)
            sat = 1 - 0.5 * s + 0.9 * s * r[i, 3]
            cast = 1 + 0.08 * s * (2 * r[i, 4:7] - 1)
            m = (sat * np.eye(3) + (1 - sat) / 3.0) * cast[:, None]  # blend with gray, then per-channel gain
            img = cv2.transform(img, m)
        if flip[i]:
            img = cv2.flip(img, 1)
        out[i] = img
    x = torch.from_numpy(out).permute(0, 3, 1, 2).float()
    if s > 0:
        noisy = np.where(r[:, 7] < 0.33)[0]
        for i in noisy.tolist():
            sigma = 8.0 * s * float(torch.rand(1, generator=gen))
            x[i].add_(torch.randn((3, h, w), generator=gen), alpha=sigma).clamp_(0, 255)
    if any(flip):
        boxes = [torch.stack([w - bx[:, 2], bx[:, 1], w - bx[:, 0], bx[:, 3]], 1) if f else bx for bx, f in zip(boxes, flip)]
    return x.contiguous(), boxes


# -------------------------------------------------------------------------- targets
def assign_targets(anchors: torch.Tensor, boxes: torch.Tensor, labels: torch.Tensor, difficult: torch.Tensor,
                   pos_iou: float, neg_iou: float, box_weights: tuple = BOX_CODER_WEIGHTS) -> tuple[torch.Tensor, torch.Tensor]:
    """One image: anchors [N, 4], GT [m, 4] / [m] / [m] ->
    (class target [N] int64: -1 ignore, 0 background, 1 closed, 2 open; box target [N, 4])."""
    n = anchors.shape[0]
    cls_t = torch.zeros(n, dtype=torch.int64)
    box_t = torch.zeros(n, 4)
    keep = ~difficult
    gt, gl = boxes[keep], labels[keep]
    if gt.shape[0]:
        iou = box_iou(anchors, gt)  # [N, m]
        best, arg = iou.max(1)
        pos = best >= pos_iou
        cls_t[(best >= neg_iou) & ~pos] = -1
        # every GT claims the anchor(s) it overlaps most, even below pos_iou
        gt_best = iou.max(0).values  # [m]
        claim = (iou == gt_best[None, :]) & (gt_best[None, :] > 0.05)
        ca, cg = claim.nonzero(as_tuple=True)
        arg[ca] = cg
        pos[ca] = True
        cls_t[pos] = gl[arg[pos]] + 1
        box_t[pos] = encode(anchors[pos], gt[arg[pos]], box_weights)
    if difficult.any():
        d_iou = box_iou(anchors, boxes[difficult]).max(1).values
        cls_t[(d_iou >= neg_iou) & (cls_t == 0)] = -1  # a difficult door is not background
    return cls_t, box_t


def detection_loss(logits: torch.Tensor, deltas: torch.Tensor, cls_t: torch.Tensor, box_t: torch.Tensor,
                   neg_ratio: float, min_neg: int, box_weight: float, cls_loss_kind: str = "focal",
                   focal_gamma: float = 2.0) -> tuple[torch.Tensor, dict]:
    """logits [B, N, 3], deltas [B, N, 4], targets [B, N] / [B, N, 4] -> (loss, parts).
    "ohem": per image the ``max(neg_ratio * positives, min_neg)`` negatives with the highest
    loss; "focal": every non-ignored anchor, weighted by (1 - p_target) ** gamma."""
    ce = F.cross_entropy(logits.reshape(-1, 3), cls_t.clamp(min=0).reshape(-1), reduction="none").view_as(cls_t)
    pos = cls_t > 0
    neg = cls_t == 0
    n_pos = pos.sum(1)  # [B]
    norm = n_pos.sum().clamp(min=1).float()
    if cls_loss_kind == "focal":
        pt = torch.exp(-ce)
        fl = (1 - pt) ** focal_gamma * ce
        cls_loss = fl[pos | neg].sum() / norm
    elif cls_loss_kind == "ohem":
        n_neg = torch.maximum((n_pos.float() * neg_ratio).long(), torch.full_like(n_pos, min_neg))
        neg_loss = torch.where(neg, ce.detach(), torch.full_like(ce, -1.0))
        rank = neg_loss.argsort(1, descending=True).argsort(1)
        hard = neg & (rank < n_neg[:, None])
        cls_loss = (ce[pos].sum() + ce[hard].sum()) / norm
    else:
        raise ValueError(f"unknown cls_loss {cls_loss_kind!r}; known: ohem, focal")
    box_loss = F.smooth_l1_loss(deltas[pos], box_t[pos], beta=1.0 / 9, reduction="sum") / norm
    loss = cls_loss + box_weight * box_loss
    return loss, {"cls": float(cls_loss.detach()), "box": float(box_loss.detach()), "pos": float(n_pos.float().mean())}


# ------------------------------------------------------------------------- training
def _lr_factor(progress: float, step: int, cfg: TaskNetTrainConfig) -> float:
    warm = min(1.0, (step + 1) / max(cfg.warmup_steps, 1))
    cos = cfg.final_lr_fraction + (1 - cfg.final_lr_fraction) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    return warm * cos


@restores_torch_rng
def _initial_model(cfg: TaskNetTrainConfig) -> TaskNet:
    """The model training starts from: ``init_weights`` (the whole-TaskNet fine-tune) or a fresh
    TaskNet of ``cfg.model``, with the focal loss's door prior when it is fresh."""
    if cfg.init_weights:
        if cfg.model:
            raise ValueError("init_weights takes the architecture from the weights file; leave 'model' empty")
        model, _ = load_tasknet(cfg.init_weights)  # (put in train mode below, like a fresh one)
    else:
        model = TaskNet(TaskNetConfig.from_dict(dict(cfg.model)))
    if cfg.cls_loss == "focal" and not cfg.init_weights:
        with torch.no_grad():  # focal loss sees every anchor: start from a ~1 % door prior (RetinaNet)
            model.cls_out.bias.view(-1, 3)[:, 0] = 5.3
    return model


def _optimizer(model: TaskNet, cfg: TaskNetTrainConfig) -> torch.optim.Optimizer:
    """AdamW with weight decay on the weights, none on biases and norms."""
    decay, no_decay = [], []
    for _name, p in model.named_parameters():
        (no_decay if p.ndim <= 1 else decay).append(p)
    return torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)


def _done_fraction(cfg: TaskNetTrainConfig, step: int, seconds: float, cpu_seconds: float, budget_s: float) -> float:
    """How much of the training budget is spent: steps of ``max_steps``, else wall seconds of
    ``minutes`` or CPU seconds of ``cpu_minutes``, whichever is further."""
    if cfg.max_steps:
        return step / cfg.max_steps
    frac = seconds / max(budget_s, 1e-9)
    if cfg.cpu_minutes:
        frac = max(frac, cpu_seconds / (cfg.cpu_minutes * 60.0))
    return frac


def _train_step(model: TaskNet, ema: TaskNet, opt: torch.optim.Optimizer, data, idx: torch.Tensor, anchors: torch.Tensor,
                gen: torch.Generator, cfg: TaskNetTrainConfig, frac: float, step: int) -> tuple[float, dict]:
    """One optimiser step on the images ``idx`` (augmented), then the EMA update -> (loss, its parts)."""
    mcfg = model.config
    x, boxes = augment(data.images[idx], [data.boxes[i] for i in idx.tolist()], gen, cfg.flip_prob, cfg.photometric)
    targets = [assign_targets(anchors, bx, data.labels[i], data.difficult[i], cfg.pos_iou, cfg.neg_iou, mcfg.box_weights)
               for bx, i in zip(boxes, idx.tolist())]
    cls_t = torch.stack([t[0] for t in targets])
    box_t = torch.stack([t[1] for t in targets])
    for g in opt.param_groups:
        g["lr"] = cfg.lr * _lr_factor(frac, step, cfg)
    logits, deltas, _ = model(x)
    loss, parts = detection_loss(logits, deltas, cls_t, box_t, cfg.neg_ratio, cfg.min_neg, cfg.box_loss_weight,
                                 cfg.cls_loss, cfg.focal_gamma)
    if not torch.isfinite(loss):
        raise FloatingPointError(f"TaskNet training diverged at step {step} (loss {float(loss)}); lower the learning rate")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
    opt.step()
    _ema_update(ema, model, min(cfg.ema_decay, (1 + step) / (10 + step)))
    return float(loss.detach()), parts


class _TrainBar:
    """The training's progress bar, over steps (``max_steps``) or over the wall-clock budget."""

    def __init__(self, cfg: TaskNetTrainConfig, budget_s: float):
        self.by_steps = bool(cfg.max_steps)
        self.budget = int(budget_s)
        self.bar = tqdm(total=cfg.max_steps if cfg.max_steps else int(budget_s), unit="step" if cfg.max_steps else "s",
                        desc="tasknet", leave=False)
        self.last_tick = 0

    def tick(self, step: int, seconds: float, loss_avg: float, parts: dict, epochs: float) -> None:
        if self.by_steps:
            self.bar.update(1)
        else:
            now = min(int(seconds), self.budget)
            self.bar.update(now - self.last_tick)
            self.last_tick = now
        if step % 10 == 0:
            self.bar.set_postfix(loss=f"{loss_avg:.3f}", cls=f"{parts['cls']:.3f}", box=f"{parts['box']:.3f}", epoch=f"{epochs:.1f}")

    def close(self) -> None:
        self.bar.close()


def train_tasknet(samples: Sequence[Sample], config: TaskNetTrainConfig | None = None,
                  progress: ProgressFn | None = None, show_bar: bool = True) -> TaskNet:
    """Train a TaskNet on ``samples`` within ``config.minutes`` (or ``max_steps``).
    Returns the EMA model in eval mode; ``model.train_info`` holds steps, seconds, final loss."""
    cfg = config or TaskNetTrainConfig()
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model = _initial_model(cfg)
    mcfg = model.config
    data = prepare_samples(samples, mcfg.input_width, mcfg.input_height)
    n = data.images.shape[0]
    bs = min(cfg.batch_size, n)
    opt = _optimizer(model, cfg)
    ema = copy.deepcopy(model).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    with torch.no_grad():
        _, _, anchors = model(torch.zeros(1, 3, mcfg.input_height, mcfg.input_width))
    budget = float(cfg.minutes) * 60.0
    bar = _TrainBar(cfg, budget) if show_bar else None
    model.train()
    step, seen, t0, cpu0 = 0, 0, time.monotonic(), time.process_time()
    perm = torch.randperm(n, generator=gen)
    cursor = 0
    loss_avg = None
    while True:
        frac = _done_fraction(cfg, step, time.monotonic() - t0, time.process_time() - cpu0, budget)
        if frac >= 1.0:
            break
        if cursor + bs > n:
            perm, cursor = torch.randperm(n, generator=gen), 0
        idx = perm[cursor:cursor + bs]
        cursor += bs
        lv, parts = _train_step(model, ema, opt, data, idx, anchors, gen, cfg, frac, step)
        step += 1
        seen += bs
        loss_avg = lv if loss_avg is None else 0.98 * loss_avg + 0.02 * lv
        if bar is not None:
            bar.tick(step, time.monotonic() - t0, loss_avg, parts, seen / n)
        if progress is not None and step % 20 == 0:
            progress(min(frac, 1.0), f"step {step} loss {loss_avg:.3f} epoch {seen / n:.2f}")
    if bar is not None:
        bar.close()
    seconds = time.monotonic() - t0
    ema.train_info = {"steps": step, "images_seen": seen, "epochs": seen / n, "train_seconds": seconds,
                      "train_cpu_seconds": time.process_time() - cpu0,
                      "images_per_second": seen / max(seconds, 1e-9), "final_loss": loss_avg, "n_train": n}
    if progress is not None:
        progress(1.0, f"done: {step} steps in {seconds:.0f} s")
    return ema.eval()


@torch.no_grad()
def _ema_update(ema: TaskNet, model: TaskNet, decay: float) -> None:
    for e, m in zip(ema.parameters(), model.parameters()):
        e.mul_(decay).add_(m.detach(), alpha=1 - decay)
    for e, m in zip(ema.buffers(), model.buffers()):
        e.copy_(m)  # BN running statistics follow the live model


@torch.no_grad()
def evaluate_loss(model: TaskNet, samples: Sequence[Sample], config: TaskNetTrainConfig | None = None, batch_size: int = 16) -> float:
    """Mean detection loss of ``model`` (eval mode, no augmentation) on ``samples``."""
    cfg = config or TaskNetTrainConfig()
    mc = model.config
    data = prepare_samples(samples, mc.input_width, mc.input_height)
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    for a in range(0, data.images.shape[0], batch_size):
        imgs = data.images[a:a + batch_size]
        x = imgs.permute(0, 3, 1, 2).float()
        logits, deltas, anchors = model(x)
        ts = [assign_targets(anchors, data.boxes[i], data.labels[i], data.difficult[i], cfg.pos_iou, cfg.neg_iou, mc.box_weights)
              for i in range(a, a + imgs.shape[0])]
        loss, _ = detection_loss(logits, deltas, torch.stack([t[0] for t in ts]), torch.stack([t[1] for t in ts]),
                                 cfg.neg_ratio, cfg.min_neg, cfg.box_loss_weight, cfg.cls_loss, cfg.focal_gamma)
        total += float(loss) * imgs.shape[0]
        count += imgs.shape[0]
    model.train(was_training)
    return total / max(count, 1)


# ------------------------------------------------------------------------ calibration
def _match_correct(boxes: np.ndarray, labels: np.ndarray, gt: Sample, iou_threshold: float = 0.5) -> np.ndarray:
    """Per detection (already in descending confidence): 1 = correct (TP in the R2SNet paper's sense),
    0 = wrong (FP / BFD / duplicate), -1 = on a difficult door (left out of the fit)."""
    out = np.zeros(len(boxes), np.int64)
    if len(gt.boxes) == 0 or len(boxes) == 0:
        return out
    iou = pairwise_iou(boxes, gt.boxes)
    matched = np.zeros(len(gt.boxes), bool)
    for r in range(len(boxes)):
        g = int(np.argmax(iou[r]))
        if iou[r, g] < iou_threshold:
            continue
        if gt.difficult[g]:
            out[r] = -1
        elif not matched[g]:
            matched[g] = True
            out[r] = int(labels[r] == gt.labels[g])
    return out


def calibration_data(model: TaskNet, samples: Sequence[Sample], nms_iou: float = 0.5, top_k: int = 300,
                     min_conf: float = 0.01, batch_size: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Door logits (uncalibrated) and correctness of the post-NMS detections on ``samples``
    with raw confidence >= ``min_conf`` -> (logit [d], correct [d] in {0, 1})."""
    saved = (model.calib_scale.clone(), model.calib_bias.clone())
    model.calib_scale.fill_(1.0)
    model.calib_bias.fill_(0.0)
    try:
        pm = ProposalModel(model, top_k=top_k, batch_size=batch_size)
        props = pm.propose([s.image for s in samples])
    finally:
        model.calib_scale.copy_(saved[0])
        model.calib_bias.copy_(saved[1])
    logits, correct = [], []
    for p, s in zip(props, samples):
        boxes, conf, labels = detections_from_proposals(p, s.width, s.height)
        keep = nms(boxes, conf, nms_iou)
        keep = keep[conf[keep] >= min_conf]
        c = _match_correct(boxes[keep], labels[keep], s)
        ok = c >= 0
        cf = np.clip(conf[keep][ok].astype(np.float64), 1e-7, 1 - 1e-7)
        logits.append(np.log(cf) - np.log1p(-cf))
        correct.append(c[ok])
    return np.concatenate(logits) if logits else np.zeros(0), np.concatenate(correct) if correct else np.zeros(0)


def fit_platt(logit: np.ndarray, y: np.ndarray, iters: int = 100, l2: float = 1e-6) -> tuple[float, float]:
    """Logistic regression y ~ sigmoid(a * logit + b) -> (a, b): Newton's method with a
    backtracking line search on the negative log-likelihood (plain Newton overshoots when
    many predictions are saturated)."""
    x = np.stack([np.asarray(logit, np.float64), np.ones(len(logit))], 1)
    y = np.asarray(y, np.float64)

    def nll(w):
        z = x @ w
        return float(np.sum(np.logaddexp(0.0, z) - y * z) + 0.5 * l2 * w @ w)

    w = np.array([1.0, 0.0])
    f = nll(w)
    for _ in range(iters):
        p = 1 / (1 + np.exp(-np.clip(x @ w, -50, 50)))
        grad = x.T @ (p - y) + l2 * w
        hess = (x * (p * (1 - p))[:, None]).T @ x + (l2 + 1e-9) * np.eye(2)
        step = np.linalg.solve(hess, grad)
        t = 1.0
        while t > 1e-6:
            f_new = nll(w - t * step)
            if f_new <= f - 1e-4 * t * float(grad @ step):
                break
            t *= 0.5
        w, f_old, f = w - t * step, f, f_new
        if abs(f_old - f) < 1e-10 * max(1.0, abs(f)):
            break
    return float(w[0]), float(w[1])


def expected_calibration_error(conf: np.ndarray, y: np.ndarray, bins: int = 10) -> float:
    """Mean |accuracy - confidence| over equal-width confidence bins, weighted by count."""
    if len(conf) == 0:
        return float("nan")
    idx = np.minimum((conf * bins).astype(int), bins - 1)
    err = 0.0
    for b in range(bins):
        m = idx == b
        if m.any():
            err += m.sum() * abs(y[m].mean() - conf[m].mean())
    return float(err / len(conf))


def calibrate(model: TaskNet, samples: Sequence[Sample], nms_iou: float = 0.5, threshold: float = 0.75) -> dict:
    """Fit ``model.calib_scale`` / ``calib_bias`` on held-out ``samples`` so that a post-NMS
    detection's conf estimates the chance that it is a correct door (right place IoU >= 0.5,
    right class, not a duplicate). Returns the fit and reliability figures before / after."""
    logit, y = calibration_data(model, samples, nms_iou)
    if len(y) < 20 or y.min() == y.max():
        raise ValueError(f"calibration needs both correct and wrong detections; got {len(y)} detections, {int(y.sum())} correct")
    a, b = fit_platt(logit, y.astype(np.float64))
    before = 1 / (1 + np.exp(-logit))
    after = 1 / (1 + np.exp(-(a * logit + b)))

    def above(conf):
        m = conf >= threshold
        return {"n": int(m.sum()), "precision": float(y[m].mean()) if m.any() else float("nan")}

    model.calib_scale.fill_(a)
    model.calib_bias.fill_(b)
    return {"scale": a, "bias": b, "n_detections": int(len(y)), "n_correct": int(y.sum()), "n_images": len(samples),
            "ece_before": expected_calibration_error(before, y), "ece_after": expected_calibration_error(after, y),
            f"above_{threshold}_before": above(before), f"above_{threshold}_after": above(after)}


def finetune_tasknet(tasknet_path: str, samples, seconds: float, seed: int = 0):
    """The whole TaskNet fine-tuned on ``samples`` from its weights for ``seconds`` of CPU time
    (1 thread, a short warm-up, lr 1e-3), then its confidence recalibrated on the same samples."""
    cfg = TaskNetTrainConfig(minutes=seconds / 60.0, cpu_minutes=seconds / 60.0, lr=1e-3, warmup_steps=20,
                             threads=1, seed=seed, init_weights=tasknet_path)
    model = train_tasknet(list(samples), cfg, show_bar=False)
    try:
        calibrate(model, list(samples))
    except ValueError:
        pass  # too few detections to fit a calibration: keep the general one
    return model
