"""The anchored adapter: residual logits on top of the TaskNet's own confidence and label,
decoded so that nothing is dropped and the class is a factor on the score.

The plain R2SNet adapter replaces the TaskNet's score and label with its own heads; adapted on
~300 frames it memorises them and ranks worse than the TaskNet over the full curve. The
anchored adapter keeps the TaskNet as its prior and learns only corrections:

    door logit  = logit(conf) + r_door                   P(door) = sigmoid(door logit)
    class logit = log p_open - log p_closed + r_class    P(open | door) = sigmoid(class logit)

where ``[r_door, r_class] = AnchoredHead(x)`` and x holds, per proposal, the frozen pre-trained
R2SNet's log-softmax head outputs (relabel 3, rescore 10, suppress 2), the TaskNet's
logit(conf) and class log-ratio, and the box (cx, cy, w, h): 21 features
(``anchor_features``). The head's last layer starts at zero, so an untrained adapter is the
TaskNet; decoupled weight decay pulls it back toward zero, and the number of epochs is chosen
by cross-validation on the robot's pool, where 0 epochs (no correction) is a candidate. The
door term is trained on keepers (``door_keepers``): each door's best proposal is the positive,
the background boxes the negatives, and a door's other boxes, which NMS removes, are left out.

Decoding (``decoding``):
- ``"argmax"``: one box per proposal with its most likely class and score P(door): with a zero
  residual exactly the TaskNet's own detections;
- ``"dual"`` (default): class-agnostic NMS on P(door), then every kept box is emitted once per
  class with score P(door) x P(class | door). A door whose class the TaskNet gets wrong is
  then still found, lower in the ranking, instead of being lost to the wrong class: this alone
  raises the full-curve mAP of the TaskNet's own proposals (measured in docs/results.md). A
  deployed adapter ranks the less likely class's copies just below its operating threshold, so
  the detections it publishes hold every box once, with its more likely class.

Only the head is adapted (about 800 parameters); BFNet and the descriptor networks stay the
pre-trained ones, which the robot already has. An adapter may also hold an image branch
(r2snet/image_branch.py, tensors ``anchored.image.*``): a small CNN over each proposal's crop
whose residual is added to the class logit, and from a second output to the door logit
(``anchored_residual``); without one the residual is the head's alone.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Self

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from perception_common.boxes import cxcywh_norm_to_xyxy, pairwise_iou
from perception_common.runtime.rng import restores_torch_rng
from perception_common.yardstick import Scored
from r2snet.adapter_kinds import KIND_ANCHORED
from r2snet.anchored_decode import CONF_EPS, DECODINGS, decode_anchored
from r2snet.image_branch import PREFIX as IMAGE_PREFIX
from r2snet.image_branch import ClassImageBranch, branch_from_state
from r2snet.model import load_pretrained
from r2snet.recalibration import Recalibration, carried_recalibration
from r2snet.refine import Detections, R2SNetRefiner, RefineConfig

__all__ = ["N_FEATURES", "DOOR_TARGETS", "ImageRows", "AnchoredHead", "anchor_features", "anchored_logits", "AnchoredTrainConfig",
           "AnchoredData", "door_keepers", "door_targets", "head_loss", "fit_standardisation", "train_head",
           "predict", "cross_validate", "build_anchored_data", "SETTINGS", "head_state", "head_from_state",
           "fit_anchored", "anchored_residual", "AnchoredRefiner"]

N_FEATURES = 3 + 10 + 2 + 2 + 4
DOOR_TARGETS = ("keeper", "binary", "soft", "iou")  # see door_targets


class AnchoredHead(nn.Module):
    """Per-proposal residual MLP: features [B, k, N_FEATURES] -> residual logits [B, k, 2]
    (door, open-vs-closed). Inputs are standardised with the training set's statistics
    (``mean`` / ``std`` buffers, stored in the adapter); the last layer starts at zero."""

    def __init__(self, hidden: int = 32, dropout: float = 0.1):
        super().__init__()
        self.register_buffer("mean", torch.zeros(N_FEATURES))
        self.register_buffer("std", torch.ones(N_FEATURES))
        self.drop = nn.Dropout(dropout)
        self.hidden = nn.Linear(N_FEATURES, hidden)
        self.out = nn.Linear(hidden, 2)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = (x - self.mean) / self.std
        return self.out(F.relu(self.hidden(self.drop(z))))


@torch.no_grad()
def anchor_features(model, feats: torch.Tensor, proposals: torch.Tensor) -> torch.Tensor:
    """Frozen R2SNet ``model`` (eval), IF [B, 8, G, G], proposals [B, k, 7] -> [B, k, N_FEATURES]."""
    heads = model.heads(model.descriptors(feats, proposals))
    conf = proposals[..., 4].clamp(CONF_EPS, 1 - CONF_EPS)
    ratio = torch.log(proposals[..., 6] + 1e-12) - torch.log(proposals[..., 5] + 1e-12)
    return torch.cat([*(F.log_softmax(heads[n], dim=-1) for n in ("relabel", "rescore", "suppress")),
                      torch.logit(conf)[..., None], ratio[..., None], proposals[..., :4]], dim=-1)


def anchored_logits(proposals: torch.Tensor, residual: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Proposals [..., 7], residual [..., 2] -> (door logit [...], class logit [...])."""
    conf = proposals[..., 4].clamp(CONF_EPS, 1 - CONF_EPS)
    ratio = torch.log(proposals[..., 6] + 1e-12) - torch.log(proposals[..., 5] + 1e-12)
    return torch.logit(conf) + residual[..., 0], ratio + residual[..., 1]


@dataclass
class AnchoredTrainConfig:
    epochs: int | None = None  # None: chosen by cross-validation among ``epoch_grid``
    epoch_grid: tuple[int, ...] = (0, 1, 2, 3, 5, 10)
    folds: int = 3
    lr: float = 1e-3
    weight_decay: float = 0.05  # decoupled (AdamW): pulls the residual toward 0, i.e. the TaskNet
    batch_size: int = 16
    hidden: int = 32
    dropout: float = 0.1
    flip: bool = True  # mirrored images as extra training rows
    nms_iou: float = 0.5
    decoding: str = "dual"
    door_target: str = "keeper"  # one of DOOR_TARGETS (door_targets); the others are for experiments
    seed: int = 0

    def __post_init__(self) -> None:
        if self.door_target not in DOOR_TARGETS:
            raise ValueError(f"door_target must be one of {DOOR_TARGETS}, got {self.door_target!r}")


class ImageRows:
    """A dataclass of per-image rows: every field a tensor whose first axis is the image (or
    None), or the list of samples; ``subset`` picks images in all of them alike, so a field
    added later cannot be left out."""

    proposals: torch.Tensor
    samples: list

    def __len__(self) -> int:
        return int(self.proposals.shape[0])

    def subset(self, idx: Sequence[int]) -> Self:
        ix = torch.as_tensor(list(idx), dtype=torch.long)
        picked = ix.tolist()

        def pick(value: Any) -> Any:
            if value is None:
                return None
            return [value[i] for i in picked] if isinstance(value, list) else value[ix]

        return dataclasses.replace(self, **{f.name: pick(getattr(self, f.name)) for f in dataclasses.fields(self)})


@dataclass
class AnchoredData(ImageRows):
    """Per-image tensors for the head: x [N, k, F] (and mirrored x, or None), proposals
    [N, k, 7], valid [N, k], relabel targets [N, k] (0 bg, 1 closed, 2 open), samples (GT)."""

    x: torch.Tensor
    x_flip: torch.Tensor | None
    proposals: torch.Tensor
    valid: torch.Tensor
    relabel: torch.Tensor
    samples: list = field(default_factory=list)


def door_keepers(data: AnchoredData) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (IoU [N, k]: each proposal's best IoU with a GT door of its image, 0 without doors;
    keeper [N, k] bool: the best valid proposal of each GT door, if its IoU is >= 0.5).

    The keeper target: NMS keeps one box per door, so the door score has to rank each door's
    best box above the background; a door's other boxes are neither doors to find again nor
    background, and are left out of the door term (measured in docs/results.md: the binary
    target, which makes them positives too, raises every box near a door and lowers mAP)."""
    iou_best = torch.zeros(data.valid.shape)
    keeper = torch.zeros(data.valid.shape, dtype=torch.bool)
    for i, s in enumerate(data.samples):
        if len(s.boxes):
            boxes = cxcywh_norm_to_xyxy(data.proposals[i, :, :4].numpy(), s.width, s.height)
            iou = pairwise_iou(boxes, np.asarray(s.boxes))
            iou[~data.valid[i].numpy()] = -1.0
            iou_best[i] = torch.from_numpy(iou.max(1)).float().clamp_min(0.0)
            best = iou.argmax(0)
            keeper[i, torch.from_numpy(best[iou[best, np.arange(iou.shape[1])] >= 0.5])] = True
    return iou_best, keeper


def door_targets(name: str, relabel: torch.Tensor, iou: torch.Tensor,
                 keeper: torch.Tensor | None = None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """(door target [N, k], door weight [N, k]) of the door target ``name`` (``iou`` and
    ``keeper`` from ``door_keepers``); (None, None): head_loss's own binary target.

    - ``keeper`` (shipped): each door's best proposal 1, background 0, the door's other boxes
      left out (weight 0);
    - ``binary``: every box at IoU >= 0.5 with a GT is a door;
    - ``soft``: (IoU - 0.3) / 0.4 clipped to [0, 1];
    - ``iou``: the IoU itself on boxes that match a door, else 0."""
    if name == "binary":
        return None, None
    if name == "soft":
        return ((iou - 0.3) / 0.4).clamp(0.0, 1.0), None
    if name == "iou":
        return torch.where(relabel > 0, iou, torch.zeros_like(iou)), None
    if name != "keeper":
        raise ValueError(f"door target must be one of {DOOR_TARGETS}, got {name!r}")
    keeper = keeper.float()
    return keeper, (relabel == 0).float() + keeper


def head_loss(head: AnchoredHead, x: torch.Tensor, proposals: torch.Tensor, valid: torch.Tensor,
              relabel: torch.Tensor, door_target: torch.Tensor | None = None,
              door_weight: torch.Tensor | None = None) -> torch.Tensor:
    """BCE on door-ness over valid proposals + BCE on open-vs-closed over the proposals that
    match a door. The door target is 1 for IoU >= 0.5 with a GT unless ``door_target`` [B, k]
    (soft, in [0, 1]) is given; ``door_weight`` [B, k] weighs each proposal's door term."""
    door, cls = anchored_logits(proposals, head(x))
    is_door = (relabel > 0).float()
    v = valid.float()
    target = is_door if door_target is None else door_target
    w = v if door_weight is None else v * door_weight
    l_door = (F.binary_cross_entropy_with_logits(door, target, reduction="none") * w).sum() / w.sum().clamp_min(1)
    pos = v * is_door
    l_cls = (F.binary_cross_entropy_with_logits(cls, (relabel == 2).float(), reduction="none") * pos).sum() / pos.sum().clamp_min(1)
    return l_door + l_cls


def fit_standardisation(head: AnchoredHead, data: AnchoredData) -> None:
    rows = data.x[data.valid]
    if len(rows) > 1:
        head.mean.copy_(rows.mean(0))
        head.std.copy_(rows.std(0).clamp_min(1e-3))


@restores_torch_rng
def train_head(data: AnchoredData, epochs: int, cfg: AnchoredTrainConfig,
               checkpoints: Sequence[int] = ()) -> tuple[AnchoredHead, dict[int, dict]]:
    """Train a fresh head for ``epochs`` -> (head in eval mode, {epoch: state_dict} at every
    epoch in ``checkpoints``, 0 included if asked: the untrained head)."""
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    head = AnchoredHead(cfg.hidden, cfg.dropout)
    fit_standardisation(head, data)
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    saved = {0: {k: v.clone() for k, v in head.state_dict().items()}} if 0 in checkpoints else {}
    n = len(data)
    target, weight = door_targets(cfg.door_target, data.relabel, *door_keepers(data))
    for epoch in range(1, epochs + 1):
        head.train()
        for idx in torch.randperm(n, generator=gen).split(cfg.batch_size):
            x = data.x[idx]
            if data.x_flip is not None:
                mirror = torch.rand(len(idx), generator=gen) < 0.5
                # mirroring changes the boxes, never conf or the class scores that anchor the logits
                x = torch.where(mirror[:, None, None], data.x_flip[idx], x)
            loss = head_loss(head, x, data.proposals[idx], data.valid[idx], data.relabel[idx],
                             None if target is None else target[idx], None if weight is None else weight[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        if epoch in checkpoints:
            saved[epoch] = {k: v.clone() for k, v in head.state_dict().items()}
    head.eval()
    return head, saved


@torch.no_grad()
def predict(head: AnchoredHead, data: AnchoredData, nms_iou: float = 0.5, conf_threshold: float = 0.0,
            decoding: str = "dual", operating_threshold: float | None = None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(boxes, scores, labels) of every image after NMS and ``conf_threshold`` (see
    ``decode_anchored`` for ``operating_threshold``)."""
    head.eval()
    res = head(data.x).numpy()
    out = []
    for i, s in enumerate(data.samples):
        d = decode_anchored(data.proposals[i].numpy(), res[i], data.valid[i].numpy(), s.width, s.height, nms_iou,
                            conf_threshold, decoding, operating_threshold)
        out.append((d.boxes, d.scores, d.labels))
    return out


def cross_validate(data: AnchoredData, cfg: AnchoredTrainConfig) -> tuple[int, dict]:
    """Choose the number of epochs by ``cfg.folds``-fold cross-validation on ``data`` (the pool):
    the candidate with the best mean held-fold full-curve mAP (the fewest epochs among ties).
    -> (epochs, {"cv_map_full": {epochs: mean}, "oof": out-of-fold predictions at the choice})."""
    n = len(data)
    folds = max(2, min(cfg.folds, n))
    order = np.random.default_rng(cfg.seed).permutation(n)
    parts = [order[i::folds].tolist() for i in range(folds)]
    grid = sorted(set(int(e) for e in cfg.epoch_grid))
    scores = {e: [] for e in grid}
    oof: dict[int, dict[int, tuple]] = {e: {} for e in grid}
    for held in parts:
        train_idx = [i for i in range(n) if i not in set(held)]
        _, saved = train_head(data.subset(train_idx), max(grid), cfg, checkpoints=grid)
        held_data = data.subset(held)
        for e in grid:
            head = AnchoredHead(cfg.hidden, cfg.dropout)
            head.load_state_dict(saved[e])
            preds = predict(head, held_data, cfg.nms_iou, decoding=cfg.decoding)
            scores[e].append(Scored.of(preds, held_data.samples).map_full())
            oof[e].update(dict(zip(held, preds)))
    means = {e: float(np.nanmean(v)) for e, v in scores.items()}
    best = max(grid, key=lambda e: (round(means[e], 6), -e))
    return best, {"cv_map_full": means, "oof": [oof[best][i] for i in range(n)]}


def build_anchored_data(model, r2s_data, feats: torch.Tensor, feats_flip: torch.Tensor | None = None,
                        batch_size: int = 64) -> AnchoredData:
    """R2SData (``r2snet.training.build_data``) + its cached IF [N, 8, G, G] (and mirrored IF)
    -> AnchoredData, with the frozen R2SNet ``model`` giving the descriptors."""
    from r2snet.training import flip_proposals

    model.eval()
    xs, xfs = [], []
    for a in range(0, len(r2s_data), batch_size):
        p = r2s_data.proposals[a:a + batch_size]
        xs.append(anchor_features(model, feats[a:a + batch_size], p))
        if feats_flip is not None:
            xfs.append(anchor_features(model, feats_flip[a:a + batch_size], flip_proposals(p)))
    empty = torch.zeros((0, r2s_data.k, N_FEATURES))
    return AnchoredData(torch.cat(xs) if xs else empty, (torch.cat(xfs) if xfs else empty) if feats_flip is not None else None,
                        r2s_data.proposals, r2s_data.valid, r2s_data.relabel, list(r2s_data.samples))


SETTINGS = ("anchored.threshold", "anchored.nms_iou", "anchored.hidden", "anchored.decoding")


def head_state(head: AnchoredHead, k: int, threshold: float, nms_iou: float, decoding: str = "dual") -> dict:
    """The adapter file's tensors: the head (``anchored.*``), its threshold, k and kind."""
    state = {f"anchored.{k_}": v.detach().clone().contiguous() for k_, v in head.state_dict().items()}
    state.update({"adapter.kind": torch.tensor([KIND_ANCHORED], dtype=torch.int64),
                  "adapter.k": torch.tensor([k], dtype=torch.int64),
                  "anchored.threshold": torch.tensor([threshold], dtype=torch.float64),
                  "anchored.nms_iou": torch.tensor([nms_iou], dtype=torch.float64),
                  "anchored.hidden": torch.tensor([head.hidden.out_features], dtype=torch.int64),
                  "anchored.decoding": torch.tensor([DECODINGS.index(decoding)], dtype=torch.int64)})
    return state


def head_from_state(state: dict) -> tuple[AnchoredHead, dict]:
    """Adapter tensors -> (head in eval mode, {"k", "threshold", "nms_iou"}); ValueError if malformed."""
    try:
        head = AnchoredHead(int(state["anchored.hidden"].reshape(-1)[0]))
        head.load_state_dict({k[len("anchored."):]: v for k, v in state.items()
                              if k.startswith("anchored.") and k not in SETTINGS and not k.startswith(IMAGE_PREFIX)})
        settings = {"k": int(state["adapter.k"].reshape(-1)[0]), "threshold": float(state["anchored.threshold"].reshape(-1)[0]),
                    "nms_iou": float(state["anchored.nms_iou"].reshape(-1)[0])}
        code = int(state["anchored.decoding"].reshape(-1)[0])
        if not 0 <= code < len(DECODINGS):
            raise ValueError(f"unknown decoding code {code}")
    except (KeyError, RuntimeError) as e:
        raise ValueError(f"malformed anchored adapter: {e}") from None
    if not all(torch.isfinite(p).all() for p in head.state_dict().values()) or not np.isfinite(list(settings.values())).all():
        raise ValueError("anchored adapter holds non-finite values")
    return head.eval(), {**settings, "decoding": DECODINGS[code]}


def fit_anchored(data: AnchoredData, cfg: AnchoredTrainConfig) -> tuple[AnchoredHead, dict]:
    """Cross-validate the epochs (unless ``cfg.epochs`` is set), train on all of ``data``, and
    choose the operating threshold (F1) on the out-of-fold predictions (on the training
    predictions when the epochs were given) -> (head, info)."""
    info: dict = {}
    if cfg.epochs is None:
        epochs, cv = cross_validate(data, cfg)
        info["cv_map_full"] = cv["cv_map_full"]
        thr_preds = cv["oof"]
    else:
        epochs, thr_preds = int(cfg.epochs), None
    head, _ = train_head(data, epochs, cfg)
    if thr_preds is None:
        thr_preds = predict(head, data, cfg.nms_iou, decoding=cfg.decoding)
    info["epochs"] = epochs
    info["threshold"] = Scored.of(thr_preds, data.samples).f1_threshold()
    return head, info


def anchored_residual(model, head: AnchoredHead, branch: ClassImageBranch | None, image: torch.Tensor,
                      feats: torch.Tensor, proposals: torch.Tensor) -> torch.Tensor:
    """The adapter's residual logits [B, k, 2] (door, class): the head's on the frozen R2SNet
    ``model``'s features, plus the image branch's (door and class) when the adapter has one
    (r2snet/image_branch.py). image [B, 3, h, w] preprocessed, IF [B, 8, G, G], proposals [B, k, 7]."""
    residual = head(anchor_features(model, feats, proposals))
    if branch is None:
        return residual
    return residual + branch.residual(image.float(), proposals)


class AnchoredRefiner(R2SNetRefiner):
    """The pre-trained R2SNet trunk (fused and prepacked, as ``R2SNetRefiner``) + the anchored head."""

    kind = "r2snet_anchored"

    @property
    def operating_threshold(self) -> float:
        """The F1 threshold chosen on the robot's pool at adaptation."""
        return self._operating_threshold

    def __init__(self, model, head: AnchoredHead, config: RefineConfig | None = None, fuse: bool = True,
                 decoding: str = "dual", own: bool = False, recalibration: Recalibration | None = None,
                 branch: ClassImageBranch | None = None):
        super().__init__(model, config, fuse, own, recalibration)
        self.head = head.eval()
        self.branch = None if branch is None else branch.eval()
        self.decoding = decoding
        self._operating_threshold = self.config.conf_threshold  # detect() thresholds nothing, refine() at this

    @classmethod
    def from_state(cls, state: dict, base=None, **overrides) -> AnchoredRefiner:
        head, settings = head_from_state(state)
        known = {f.name for f in dataclasses.fields(RefineConfig)}
        cfg = {"k": settings["k"], "nms_iou": settings["nms_iou"], "conf_threshold": settings["threshold"],
               **{k: v for k, v in overrides.items() if k in known}}
        # load_pretrained gives a new model (a copy of a given base): fused in place
        return cls(load_pretrained(base), head, RefineConfig(**cfg), decoding=settings["decoding"], own=True,
                   recalibration=carried_recalibration(state), branch=branch_from_state(state))

    def outputs(self, feats, proposals, image) -> dict:
        return {"residual": anchored_residual(self.model, self.head, self.branch, image, feats, proposals)}

    def decode(self, proposals, outputs, valid, width, height, config) -> Detections:
        return decode_anchored(proposals, outputs["residual"], valid, width, height, config.nms_iou, config.conf_threshold,
                               self.decoding, self.operating_threshold)
