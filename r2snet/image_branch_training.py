"""Training the anchored adapter's image branch (r2snet/image_branch.py) on a robot's pool.

The anchored head is fitted first, as for the plain anchored adapter (``fit_anchored``); its
residual is then a fixed offset, and the branch learns the rest of the class logit:

    class logit = log p_open - log p_closed + r_class(head) + r_image(crop, meta)

- **Rows:** the pool's proposals that lie on a door (IoU >= 0.5 with a GT door), target open /
  closed; background proposals carry no class. The crops of every proposal are cut once
  (``build_branch_data``) and reused by every epoch and fold.
- **Augmentation:** horizontal flips of the crop (with the box mirrored) and photometric
  jitter (a contrast factor and a per-channel offset per crop).
- **Door output** (``door``): the branch's second last layer, a residual on the door logit,
  trained with the class term on the door keepers (``r2snet.anchored.door_keepers``: each
  door's best proposal positive, the background negatives, a door's other boxes left out),
  the background proposals' crops added to the rows.
- **Epochs, door output and decoding** (``fit_branch``): ``folds``-fold cross-validation over
  the pool's images; each candidate (class only at epochs in ``epoch_grid``, 0 included = no
  branch; with the door output at epochs in ``door_epoch_grid``; decoding single / dual) is
  scored by TP@BFD on the pooled out-of-fold detections, the robot's operating-curve figure;
  the best wins (the class-only branch, then the fewest epochs, then the dual decoding, among
  ties), so a pool where the door output does not help keeps the class-only branch. The head used
  in the folds is the one fitted on all of the pool (it is tiny and pulled toward zero; the
  branch is what is cross-validated). The operating threshold is the F1 threshold of the
  out-of-fold detections at the choice.

Decoupled weight decay (AdamW) pulls the zero-initialised last layer back toward zero, i.e.
toward the TaskNet's label.

- **Prior** (``prior``, shipped: weights/image_branch_prior.safetensors, made by
  ``fleet experiments image-branch-prior`` on domain-randomised buildings): the convolutions,
  hidden layer and meta statistics start from a branch pre-trained on the TaskNet's door
  proposals of many buildings, and L2-SP (``l2sp`` times the squared distance to those
  weights) replaces their weight decay; the last layer still starts at zero. Cross-validated
  on the e1 and e2 pools (docs/experiments/yardstick_round3/README.md), it raised the out-of-fold
  class accuracy and TP@BFD on e1 and TP@BFD on e2.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from perception_common.runtime.rng import restores_torch_rng
from perception_common.yardstick import Scored
from r2snet.anchored import AnchoredData, AnchoredHead, ImageRows, decode_anchored, door_keepers, door_targets
from r2snet.anchored_decode import CONF_EPS, DECODINGS
from r2snet.image_branch import CONTEXT, CROP_HW, ClassImageBranch, branch_meta, load_branch_prior, proposal_crops

__all__ = ["ImageBranchTrainConfig", "BranchData", "DoorRows", "build_branch_data", "train_branch", "train_rows", "branch_residuals",
           "predict_branch", "fit_branch", "branch_config", "fit_image_adapter", "predict_image_adapter"]


@dataclass
class ImageBranchTrainConfig:
    epochs: int | None = None  # None: chosen by cross-validation among ``epoch_grid``
    epoch_grid: tuple[int, ...] = (0, 5, 10, 15)
    # the door output trained with the class term for this many epochs; 0: class only (the
    # branch before the door output). Cross-validated with the class-only epochs: a pool where
    # it does not help keeps the class-only branch
    door_epoch_grid: tuple[int, ...] = (0, 5, 10)
    door: bool = False  # used when ``epochs`` is given: train the door output too
    decodings: tuple[str, ...] = DECODINGS  # candidates, chosen on the pool with the epochs
    decoding: str = "dual"  # used when ``epochs`` is given
    folds: int = 3
    lr: float = 2e-3
    weight_decay: float = 0.05
    batch_size: int = 64
    channels: tuple[int, int, int] = (16, 32, 32)
    hidden: int = 32
    dropout: float = 0.1
    crop_hw: tuple[int, int] = CROP_HW
    context: float = CONTEXT
    flip: bool = True
    jitter: float = 0.2  # contrast factor in 1 +- jitter, per-channel offset in +- jitter (normalised units)
    nms_iou: float = 0.5
    seed: int = 0
    # a branch pre-trained elsewhere (state dict, ``pretrain_rows``): its convolutions and hidden
    # layer start there and are pulled back toward it (L2-SP, strength ``l2sp``); the last layer
    # still starts at zero, so an untrained branch still adds nothing
    prior: dict | None = None
    l2sp: float = 1e-3  # chosen by cross-validation on the e1 and e2 pools (0 and 1e-3 tried)

    def __post_init__(self) -> None:
        self.epoch_grid, self.decodings, self.door_epoch_grid = tuple(self.epoch_grid), tuple(self.decodings), tuple(self.door_epoch_grid)
        self.channels, self.crop_hw = tuple(self.channels), tuple(self.crop_hw)
        if not set(self.decodings) <= set(DECODINGS) or self.decoding not in DECODINGS:
            raise ValueError(f"decodings must be among {DECODINGS}")

    def new_branch(self) -> ClassImageBranch:
        """A fresh branch: the prior's features where there is one, the last layer at zero."""
        branch = ClassImageBranch(self.channels, self.hidden, self.dropout, self.crop_hw, self.context)
        if self.prior is not None:
            try:
                branch.load_state_dict({k: v for k, v in self.prior.items() if not k.startswith("out.")}, strict=False)
            except RuntimeError as e:
                raise ValueError(f"the image branch prior does not fit channels {self.channels}, hidden {self.hidden}: {e}") from None
        return branch


@dataclass
class BranchData(ImageRows):
    """Per image: crops [N, k, 3, Hc, Wc], meta [N, k, N_META], the anchored head's residual
    [N, k, 2], proposals [N, k, 7], valid [N, k], relabel [N, k] (0 bg, 1 closed, 2 open), the
    door output's keeper target and weight [N, k] (``door_targets("keeper")``: each door's best
    proposal 1, background 0, a door's other boxes weight 0), samples."""

    crops: torch.Tensor
    meta: torch.Tensor
    head_residual: torch.Tensor
    proposals: torch.Tensor
    valid: torch.Tensor
    relabel: torch.Tensor
    door_target: torch.Tensor
    door_weight: torch.Tensor
    samples: list = field(default_factory=list)


@torch.no_grad()
def build_branch_data(data: AnchoredData, images_u8: torch.Tensor, head: AnchoredHead,
                      crop_hw: tuple[int, int] = CROP_HW, context: float = CONTEXT, batch_size: int = 32) -> BranchData:
    """AnchoredData + its images (uint8 RGB [N, h, w, 3] at BFNet's size, ``R2SData.images``)
    + the fitted head -> BranchData."""
    from r2snet.training import normalise

    head.eval()
    crops = [proposal_crops(normalise(images_u8[a:a + batch_size]), data.proposals[a:a + batch_size], crop_hw, context)
             for a in range(0, len(data), batch_size)]
    empty = torch.zeros((0, data.proposals.shape[1], 3, *crop_hw))
    door_target, door_weight = door_targets("keeper", data.relabel, *door_keepers(data))
    return BranchData(torch.cat(crops) if crops else empty, branch_meta(data.proposals), head(data.x), data.proposals,
                      data.valid, data.relabel, door_target, door_weight, list(data.samples))


def _class_base(data: BranchData) -> torch.Tensor:
    """The class logit without the branch [N, k]: the TaskNet's log-ratio + the head's residual."""
    ratio = torch.log(data.proposals[..., 6] + 1e-12) - torch.log(data.proposals[..., 5] + 1e-12)
    return ratio + data.head_residual[..., 1]


def _door_base(data: BranchData) -> torch.Tensor:
    """The door logit without the branch [N, k]: the TaskNet's logit(conf) + the head's residual."""
    return torch.logit(data.proposals[..., 4].clamp(CONF_EPS, 1 - CONF_EPS)) + data.head_residual[..., 0]


@dataclass
class DoorRows:
    """The door term of ``train_rows``' rows [M]: which rows have a class (the others train the
    door output only), the door logit without the branch, the keeper target and its weight."""

    has_class: torch.Tensor
    base: torch.Tensor
    target: torch.Tensor
    weight: torch.Tensor


def _augment(crops: torch.Tensor, meta: torch.Tensor, cfg: ImageBranchTrainConfig,
             gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows' crops [M, 3, Hc, Wc] and meta [M, N_META] -> mirrored (half of them) and jittered."""
    m = len(crops)
    if cfg.flip:
        mirror = torch.rand(m, generator=gen) < 0.5
        crops = torch.where(mirror[:, None, None, None], crops.flip(-1), crops)
        meta = meta.clone()
        meta[:, 2] = torch.where(mirror, 1.0 - meta[:, 2], meta[:, 2])  # cx
    if cfg.jitter > 0:
        gain = 1.0 + (torch.rand(m, 1, 1, 1, generator=gen) * 2 - 1) * cfg.jitter
        offset = (torch.rand(m, 3, 1, 1, generator=gen) * 2 - 1) * cfg.jitter
        crops = crops * gain + offset
    return crops, meta


@restores_torch_rng
def train_branch(data: BranchData, epochs: int, cfg: ImageBranchTrainConfig,
                 checkpoints: Sequence[int] = (), door: bool = False) -> tuple[ClassImageBranch, dict[int, dict], list[float]]:
    """Train a fresh branch for ``epochs`` on the door proposals of ``data`` (the class term) ->
    (branch in eval mode, {epoch: state_dict} at every epoch in ``checkpoints`` (0: the
    untrained branch), mean loss per epoch). With ``door`` the door output is trained too, on
    the keepers and the background (``door_keepers``), so those rows are added."""
    has_class = data.valid & (data.relabel > 0)
    rows = has_class | (data.valid & (data.door_weight > 0)) if door else has_class
    extra = DoorRows(has_class[rows], _door_base(data)[rows], data.door_target[rows], data.door_weight[rows]) if door else None
    return train_rows(data.crops[rows], data.meta[rows], _class_base(data)[rows], (data.relabel[rows] == 2).float(),
                      epochs, cfg, checkpoints, door=extra)


def _rows_loss(branch: ClassImageBranch, crops: torch.Tensor, meta: torch.Tensor, base: torch.Tensor,
               target: torch.Tensor, door: DoorRows | None) -> torch.Tensor:
    """BCE of the class logit (the mean over the rows with a class) + with ``door``, the
    weighted BCE of the door logit (the keepers' and the background's)."""
    if door is None:
        return F.binary_cross_entropy_with_logits(base + branch(crops, meta), target)
    out = branch.pair(crops, meta)
    c = door.has_class.float()
    l_cls = (F.binary_cross_entropy_with_logits(base + out[:, 1], target, reduction="none") * c).sum() / c.sum().clamp_min(1)
    w = door.weight
    l_door = (F.binary_cross_entropy_with_logits(door.base + out[:, 0], door.target, reduction="none") * w).sum() / w.sum().clamp_min(1)
    return l_cls + l_door


def _pick(door: DoorRows | None, idx: torch.Tensor) -> DoorRows | None:
    return None if door is None else DoorRows(door.has_class[idx], door.base[idx], door.target[idx], door.weight[idx])


@restores_torch_rng
def train_rows(crops: torch.Tensor, meta: torch.Tensor, base: torch.Tensor, target: torch.Tensor, epochs: int,
               cfg: ImageBranchTrainConfig, checkpoints: Sequence[int] = (),
               door: DoorRows | None = None) -> tuple[ClassImageBranch, dict[int, dict], list[float]]:
    """``train_branch`` on rows: crops [M, 3, Hc, Wc], meta [M, N_META], the class logit
    without the branch [M], target [M] (1 open); every row a door row unless ``door`` (then the
    door output is trained too, and ``door.has_class`` says which rows the class term reads).
    With ``cfg.prior``, the meta statistics are the prior's and every prior-initialised weight
    decays toward its prior value instead of zero."""
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    branch = cfg.new_branch()
    if cfg.prior is None and len(meta) > 1:
        branch.mean.copy_(meta.mean(0))
        branch.std.copy_(meta.std(0).clamp_min(1e-3))
    anchored = {n: p.detach().clone() for n, p in branch.named_parameters() if cfg.prior is not None and not n.startswith("out.")}
    groups = [{"params": [p for n, p in branch.named_parameters() if n not in anchored], "weight_decay": cfg.weight_decay},
              {"params": [p for n, p in branch.named_parameters() if n in anchored], "weight_decay": 0.0}]
    opt = torch.optim.AdamW([g for g in groups if g["params"]], lr=cfg.lr)
    saved = {0: {k: v.clone() for k, v in branch.state_dict().items()}} if 0 in checkpoints else {}
    history = []
    for epoch in range(1, epochs + 1):
        branch.train()
        losses = []
        for idx in torch.randperm(len(target), generator=gen).split(cfg.batch_size):
            c, m = _augment(crops[idx].float(), meta[idx], cfg, gen)
            loss = _rows_loss(branch, c, m, base[idx], target[idx], _pick(door, idx))
            if anchored and cfg.l2sp > 0:
                loss = loss + cfg.l2sp * sum(((p - anchored[n]) ** 2).sum() for n, p in branch.named_parameters() if n in anchored)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        history.append(float(np.mean(losses)) if losses else 0.0)
        if epoch in checkpoints:
            saved[epoch] = {k: v.clone() for k, v in branch.state_dict().items()}
    branch.eval()
    return branch, saved, history


@torch.no_grad()
def branch_residuals(branch: ClassImageBranch, data: BranchData, batch_size: int = 64) -> torch.Tensor:
    """The adapter's whole residual [N, k, 2]: the head's, plus the branch's (door, class)."""
    branch.eval()
    extra = torch.cat([branch.pair(data.crops[a:a + batch_size], data.meta[a:a + batch_size])
                       for a in range(0, len(data), batch_size)]) if len(data) else torch.zeros(data.head_residual.shape)
    return data.head_residual + extra


def predict_branch(residual: torch.Tensor, data: BranchData, nms_iou: float = 0.5, decoding: str = "dual",
                   operating_threshold: float | None = None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(boxes, scores, labels) of every image after NMS, from its residual [N, k, 2]."""
    res = residual.numpy()
    out = []
    for i, s in enumerate(data.samples):
        d = decode_anchored(data.proposals[i].numpy(), res[i], data.valid[i].numpy(), s.width, s.height, nms_iou, 0.0,
                            decoding, operating_threshold)
        out.append((d.boxes, d.scores, d.labels))
    return out


def _out_of_fold(data: BranchData, cfg: ImageBranchTrainConfig) -> dict[tuple[int, bool], torch.Tensor]:
    """The pooled out-of-fold residuals [N, k, 2] of every candidate (epochs, door): the class
    only branch at each of ``epoch_grid``, the branch with its door output at each positive
    entry of ``door_epoch_grid`` (one training per fold and kind, checkpointed)."""
    n = len(data)
    folds = max(2, min(cfg.folds, n))
    order = np.random.default_rng(cfg.seed).permutation(n)
    parts = [order[i::folds].tolist() for i in range(folds)]
    runs = {False: sorted(set(int(e) for e in cfg.epoch_grid)), True: sorted(set(int(e) for e in cfg.door_epoch_grid if e > 0))}
    oof = {(e, door): torch.zeros(data.head_residual.shape) for door, grid in runs.items() for e in grid}
    for held in parts:
        held_set = set(held)
        train = data.subset([i for i in range(n) if i not in held_set])
        held_data = data.subset(held)
        for door, grid in runs.items():
            if not grid:
                continue
            _, saved, _ = train_branch(train, max(grid), cfg, grid, door=door)
            for e in grid:
                branch = cfg.new_branch()
                branch.load_state_dict(saved[e])
                oof[(e, door)][torch.as_tensor(held)] = branch_residuals(branch, held_data)
    return oof


def fit_branch(data: BranchData, cfg: ImageBranchTrainConfig) -> tuple[ClassImageBranch, dict]:
    """Cross-validate the epochs, the door output and the decoding (unless ``cfg.epochs`` is
    set), train on all of ``data`` and choose the F1 threshold -> (branch, info: "epochs",
    "door_epochs" (0: class only), "decoding", "threshold", "cv_tp_at_bfd" {"E/decoding" of the
    class-only branch, "E+door/decoding" with the door output: pooled out-of-fold TP@BFD},
    "history"). Among ties the class-only branch wins, then the fewest epochs, then dual."""
    info: dict = {}
    if cfg.epochs is None:
        oof = _out_of_fold(data, cfg)
        cv = {(e, door, d): Scored.of(predict_branch(res, data, cfg.nms_iou, d), data.samples).tp_at_bfd_summary()
              for (e, door), res in oof.items() for d in cfg.decodings}
        epochs, door, decoding = max(cv, key=lambda c: (round(cv[c], 6), not c[1], -c[0], c[2] == "dual"))
        info["cv_tp_at_bfd"] = {f"{e}{'+door' if dr else ''}/{d}": round(float(v), 3) for (e, dr, d), v in cv.items()}
        thr_residual = oof[(epochs, door)]
    else:
        epochs, door, decoding, thr_residual = int(cfg.epochs), cfg.door, cfg.decoding, None
    branch, _, history = train_branch(data, epochs, cfg, door=door)
    if thr_residual is None:
        thr_residual = branch_residuals(branch, data)
    info.update(epochs=epochs, door_epochs=epochs if door else 0, decoding=decoding, history=history,
                threshold=Scored.of(predict_branch(thr_residual, data, cfg.nms_iou, decoding), data.samples).f1_threshold())
    return branch, info


# ----------------------------------------------------------------------------- the adapter's one path
# The worker (r2snet/adaptation.py), the yardstick and the selection experiment
# (fleet/experiments/) fit and run the anchored_image adapter through these three, so the
# experiments measure the adapter the robots get.

def branch_config(prior: str | None, **fields) -> ImageBranchTrainConfig:
    """An ``ImageBranchTrainConfig`` of ``fields`` starting from the branch file ``prior``
    (none: a fresh branch)."""
    cfg = ImageBranchTrainConfig(**fields)
    if prior:
        cfg.prior = load_branch_prior(prior)
    return cfg


def fit_image_adapter(data: AnchoredData, images_u8: torch.Tensor, head: AnchoredHead,
                      cfg: ImageBranchTrainConfig) -> tuple[ClassImageBranch, dict]:
    """The image branch of the anchored_image adapter on a pool whose anchored head is fitted
    (``fit_anchored``) -> ``fit_branch``'s (branch, info)."""
    return fit_branch(build_branch_data(data, images_u8, head, cfg.crop_hw, cfg.context), cfg)


def predict_image_adapter(head: AnchoredHead, branch: ClassImageBranch, info: dict, data: AnchoredData,
                          images_u8: torch.Tensor, cfg: ImageBranchTrainConfig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The anchored_image adapter's detections (boxes, scores, labels) on ``data`` and its images,
    at its chosen decoding and operating threshold (``fit_image_adapter``'s info)."""
    bd = build_branch_data(data, images_u8, head, cfg.crop_hw, cfg.context)
    dual = info["decoding"] == "dual"
    return predict_branch(branch_residuals(branch, bd), bd, cfg.nms_iou, info["decoding"], info["threshold"] if dual else None)
