"""R2SNet and BFNet in one file (paper: "R2SNet: Scalable Domain Adaptation ... via Proposal
Refinement"; its shapes and settings are restated below).

Data flow for a batch of B images with k proposals each:

    image  uint8 BGR [H, W, 3]  --preprocess-->  x [B, 3, h, w]  (ImageNet-normalised RGB)
    BFNet(x)                                  -> IF [B, 8, 32, 32]   (rows = y, cols = x, >= 0)
    box_masks(proposals[..., :4])             -> M  [B, k, 32, 32]   (all k masks at once)
    masked_pool(IF, M)                        -> ID [B, k, 8]
    BD = proposals                                 [B, k, 7]  [cx, cy, w, h, conf, p_closed, p_open]
    R2SNet heads(BD, ID) -> relabel [B, k, 3] (bg, closed, open), rescore [B, k, 10] (IoU bins),
                            suppress [B, k, 2] (bg, object); all logits (softmax at use).

Design choices beyond the R2SNet paper (each configurable in ``R2SNetConfig``):
- Masked pooling: ``pooling="mean"`` (default; the reference code's masked mean, which gives a
  gradient to every cell of the box) or ``"max"`` (the R2SNet paper's text).
- BFNet's multi-scale pooling: ``multiscale_pool="avg"`` (default, the R2SNet paper) or ``"max"`` (reference).
- The image is resized to ``image_size`` (default 120 x 160, half the simulator's 240 x 320
  frame: the backbone then costs a quarter, and its stride-8 map (15 x 20) is still about as
  fine as the 32 x 32 feature grid it is pooled to) and NOT padded to a square: adaptive
  pooling then maps the whole image onto the 32 x 32 grid, so a normalised box coordinate
  times 32 is exactly its grid coordinate (padding, as the reference does, would shift boxes
  against the grid).
- The mask is laid out as IF is: ``mask[b, k, row, col]`` with row from y and col from x (the
  reference transposes it; see the spec's "known bug").
"""
from __future__ import annotations

import copy
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

from perception_common.weights_path import default_pretrained_path
from r2snet.preprocess import IMAGENET_MEAN, IMAGENET_STD, preprocess_array

__all__ = ["GRID", "NUM_LABELS", "NUM_BINS", "PROPOSAL_DIM", "IF_CHANNELS", "R2SNetConfig", "BasicBlock", "stage",
           "MC", "BFNet", "box_grid_corners", "box_masks", "masked_pool", "SharedMLP", "head", "DescriptorNet",
           "R2SNet", "preprocess", "count_parameters", "parameter_summary", "fuse_for_inference", "save_weights",
           "read_metadata", "load_weights", "ADAPTER_PREFIX", "default_pretrained_path", "load_pretrained",
           "model_from_adapter_state", "IMAGENET_MEAN", "IMAGENET_STD"]

GRID = 32  # W = H = 32 cells of the image-feature grid
NUM_LABELS = 3  # relabel head: 0 background, 1 closed, 2 open (CLASS_NAMES shifted by one)
NUM_BINS = 10  # rescore head: confidence bins of width 0.1
PROPOSAL_DIM = 7  # [cx, cy, w, h, conf, p_closed, p_open]
IF_CHANNELS = 8


@dataclass
class R2SNetConfig:
    pooling: str = "mean"  # masked pooling of IF over a box: "mean" (reference) or "max" (paper)
    image_size: tuple[int, int] = (120, 160)  # (height, width) BFNet input; boxes are normalised
    grid: int = GRID
    multiscale_pool: str = "avg"  # BFNet's pooling of the backbone maps to 32/16/8: "avg" (paper) or "max" (reference)

    def __post_init__(self) -> None:
        self.image_size = tuple(int(v) for v in self.image_size)  # type: ignore[assignment]
        if self.multiscale_pool not in ("avg", "max"):
            raise ValueError(f"multiscale_pool must be 'avg' or 'max', got {self.multiscale_pool!r}")
        if self.pooling not in ("mean", "max"):
            raise ValueError(f"pooling must be 'mean' or 'max', got {self.pooling!r}")
        if len(self.image_size) != 2 or min(self.image_size) < 32:
            raise ValueError(f"image_size must be (height, width) >= 32, got {self.image_size}")


# ----------------------------------------------------------------------------------- BFNet
class BasicBlock(nn.Module):
    """ResNet BasicBlock: conv3x3-BN-ReLU-conv3x3-BN + shortcut, ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.down is None else self.down(x)))


def stage(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1))


class MC(nn.Module):
    """Conv unit MC(s): conv5x5(s->s)+BN, conv3x3(s->s)+BN, conv1x1(s->s/2)+BN+ReLU."""

    def __init__(self, s: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(s, s, 5, 1, 2, bias=False), nn.BatchNorm2d(s),
            nn.Conv2d(s, s, 3, 1, 1, bias=False), nn.BatchNorm2d(s),
            nn.Conv2d(s, s // 2, 1, bias=False), nn.BatchNorm2d(s // 2), nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


def _up(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    return F.interpolate(x, size=size, mode="nearest")


class BFNet(nn.Module):
    """Bounding-box feature network: image [B, 3, h, w] -> IF [B, 8, 32, 32] (non-negative).

    ResNet-18-style backbone (stem, 64@stride 1, 64@/2, 128@/2, 256@/2), the last three maps
    adaptively pooled to 32, 16 and 8 cells, three parallel MC branches with top-down fusion,
    aggregation to 8 channels. ``seg_head`` (conv1x1 8->1 + BN, sigmoid at use) is only for
    the segmentation pre-training (L_seg)."""

    def __init__(self, grid: int = GRID, multiscale_pool: str = "avg"):
        super().__init__()
        self.grid = grid
        self.stem = nn.Sequential(
            nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        self.layer0 = stage(64, 64, 1)  # the extra stride-1 stage (frozen during adaptation with the stem)
        self.layer1 = stage(64, 64, 2)
        self.layer2 = stage(64, 128, 2)
        self.layer3 = stage(128, 256, 2)
        pool = nn.AdaptiveAvgPool2d if multiscale_pool == "avg" else nn.AdaptiveMaxPool2d  # paper: average
        self.pool_fine, self.pool_mid, self.pool_coarse = pool(grid), pool(grid // 2), pool(grid // 4)
        # branches: coarse 256 -> 16 (4 units), mid 128 -> 16 (3), fine 64 -> 16 (2)
        self.coarse = nn.ModuleList([MC(256), MC(128), MC(64), MC(32)])
        self.mid = nn.ModuleList([MC(128), MC(64), MC(32)])
        self.fine = nn.ModuleList([MC(64), MC(32)])
        self.mix = nn.Sequential(nn.Conv2d(48, 32, 1, bias=False), nn.BatchNorm2d(32), nn.ReLU(inplace=True), MC(32), MC(16))
        self.seg_head = nn.Sequential(nn.Conv2d(IF_CHANNELS, 1, 1), nn.BatchNorm2d(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, 3, h, w] -> IF [B, 8, grid, grid]."""
        x = self.layer0(self.stem(x))
        f1 = self.layer1(x)  # 64 @ h/8
        f2 = self.layer2(f1)  # 128 @ h/16
        f3 = self.layer3(f2)  # 256 @ h/32
        fine, mid, coarse = self.pool_fine(f1), self.pool_mid(f2), self.pool_coarse(f3)
        s_mid, s_fine = mid.shape[-2:], fine.shape[-2:]
        # Step-by-step top-down fusion: a coarser map is added to a finer one wherever their
        # channel counts agree (coarse after n units has 256/2^n channels, mid 128/2^n, fine 64/2^n).
        coarse = self.coarse[0](coarse)  # 128
        mid = mid + _up(coarse, s_mid)
        for i in range(3):
            coarse = self.coarse[i + 1](coarse)  # 64, 32, 16
            mid = self.mid[i](mid) + _up(coarse, s_mid)  # 64, 32, 16
            if i == 0:
                fine = fine + _up(mid, s_fine)  # 64
            else:
                fine = self.fine[i - 1](fine) + _up(mid, s_fine)  # 32, 16
        size = (self.grid, self.grid)
        return self.mix(torch.cat([_up(coarse, size), _up(mid, size), fine], dim=1))

    def segment_logits(self, feats: torch.Tensor) -> torch.Tensor:
        """IF [B, 8, G, G] -> door-cell logits [B, G, G] (sigmoid = P(cell covered by a door))."""
        return self.seg_head(feats)[:, 0]


# ----------------------------------------------------------------------- box masks, pooling
def box_grid_corners(boxes: torch.Tensor, grid: int = GRID) -> torch.Tensor:
    """Normalised cxcywh [..., 4] -> integer grid corners [..., 4] = (x0, y0, x1, y1).

    Scale by ``grid``, round, clamp to [0, grid], widen to at least one cell (half-open box
    x0 <= col < x1, y0 <= row < y1)."""
    cx, cy, w, h = boxes.unbind(-1)
    corners = torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], dim=-1)
    c = torch.nan_to_num(corners * grid, nan=0.0).round().clamp(0, grid)
    x0, y0, x1, y1 = c.unbind(-1)
    x0 = torch.minimum(x0, torch.full_like(x0, grid - 1))
    y0 = torch.minimum(y0, torch.full_like(y0, grid - 1))
    x1 = torch.maximum(x1, x0 + 1)
    y1 = torch.maximum(y1, y0 + 1)
    return torch.stack([x0, y0, x1, y1], dim=-1)


def box_masks(boxes: torch.Tensor, grid: int = GRID) -> torch.Tensor:
    """Normalised cxcywh [B, k, 4] -> binary masks [B, k, grid(rows=y), grid(cols=x)], float.

    The vectorised equivalent of the R2SNet paper's four fixed step layers (eq. 5): compare every
    column index with x0/x1 and every row index with y0/y1 and AND the four steps; no loop."""
    c = box_grid_corners(boxes, grid)
    idx = torch.arange(grid, device=boxes.device, dtype=c.dtype)
    x0, y0, x1, y1 = (c[..., i, None] for i in range(4))  # [B, k, 1]
    cols = (idx >= x0) & (idx < x1)  # [B, k, grid] over x
    rows = (idx >= y0) & (idx < y1)  # [B, k, grid] over y
    return (rows[..., :, None] & cols[..., None, :]).to(boxes.dtype)


def masked_pool(feats: torch.Tensor, masks: torch.Tensor, mode: str = "mean") -> torch.Tensor:
    """IF [B, C, G, G] and masks [B, k, G, G] -> image descriptors ID [B, k, C]."""
    if mode == "mean":
        total = torch.einsum("bkhw,bchw->bkc", masks, feats)
        return total / masks.sum(dim=(-1, -2)).clamp_min(1.0)[..., None]
    # max: IF >= 0 (it ends in a ReLU), so zeroing the outside cells and taking the max is exact
    return (feats[:, None] * masks[:, :, None]).amax(dim=(-1, -2))


# --------------------------------------------------------------------------------- R2SNet
class SharedMLP(nn.Module):
    """Per-proposal MLP, the same weights for every proposal: [B, k, cin] -> [B, k, cout].

    Each layer is Linear -> BatchNorm1d -> ReLU, with the BN statistics taken over all B*k
    proposals: exactly the R2SNet paper's Conv1d(kernel 1) -> BN1d -> ReLU on [B, C, k], written with
    Linear because it is 1.5-3x faster on the CPU. ``last_linear`` leaves the final layer as a
    plain Linear (head logits)."""

    def __init__(self, channels: list[int], last_linear: bool = False):
        super().__init__()
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(channels[:-1], channels[1:]))
        n_bn = len(self.linears) - (1 if last_linear else 0)
        self.norms = nn.ModuleList(nn.BatchNorm1d(c) for c in channels[1:1 + n_bn])

    def forward(self, x: torch.Tensor, per_image: torch.Tensor | None = None) -> torch.Tensor:
        """x [B, k, c] -> [B, k, cout]. ``per_image`` [B, 1, e] acts as if concatenated to every
        row of x (the first layer then has c + e inputs) without building its k copies: the
        first layer's W [x; g] = W_x x + W_g g, and W_g g is one row per image."""
        shape = x.shape[:-1]
        first = self.linears[0]
        if per_image is None:
            x = first(x)
        else:
            w_x, w_g = first.weight.split([x.shape[-1], per_image.shape[-1]], dim=1)
            x = F.linear(x, w_x, first.bias) + F.linear(per_image, w_g)
        x = x.reshape(-1, x.shape[-1])  # [B*k, C]
        for i, lin in enumerate(self.linears):
            if i > 0:
                x = lin(x)
            if i < len(self.norms):
                x = F.relu(self.norms[i](x))
        return x.reshape(*shape, x.shape[-1])


def head(channels: list[int]) -> SharedMLP:
    """Shared MLP whose last layer is a plain Linear (logits; softmax is applied at use)."""
    return SharedMLP(channels, last_linear=True)


class DescriptorNet(nn.Module):
    """PointNet-style branch: [B, k, f] -> LG [B, k, 128] (local features + global max feature)."""

    def __init__(self, f: int):
        super().__init__()
        self.local = SharedMLP([f, 16, 32, 64, 128])
        self.glob = SharedMLP([128, 256, 512])
        self.mix = SharedMLP([640, 512, 256, 128])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        local = self.local(x)  # [B, k, 128]
        g = self.glob(local).amax(dim=1, keepdim=True)  # [B, 1, 512], max over the k proposals
        return self.mix(local, per_image=g)  # = mix(cat[local, g repeated k times]), 640 inputs


class R2SNet(nn.Module):
    """BFNet + the two descriptor branches + relabel / rescore / suppression heads.

    ``forward(images [B,3,h,w], proposals [B,k,7])`` and ``forward_features(IF, proposals)``
    (the latter reuses precomputed IF, e.g. cached during adaptation with a frozen BFNet)
    return a dict of logits: relabel [B,k,3], rescore [B,k,10], suppress [B,k,2]."""

    def __init__(self, config: R2SNetConfig | None = None):
        super().__init__()
        self.config = config or R2SNetConfig()
        self.bfnet = BFNet(self.config.grid, self.config.multiscale_pool)
        self.bd = DescriptorNet(PROPOSAL_DIM)
        self.id = DescriptorNet(IF_CHANNELS)
        self.suppress_head = head([128, 64, 32, 16, 8, 2])
        self.relabel_head = head([256, 128, 64, 32, 16, NUM_LABELS])
        self.rescore_head = head([256, 128, 64, 32, NUM_BINS])

    def image_descriptors(self, feats: torch.Tensor, proposals: torch.Tensor) -> torch.Tensor:
        """IF [B, 8, G, G], proposals [B, k, 7] -> ID [B, k, 8]."""
        masks = box_masks(proposals[..., :4], self.config.grid)
        return masked_pool(feats, masks, self.config.pooling)

    def descriptors(self, feats: torch.Tensor, proposals: torch.Tensor) -> torch.Tensor:
        """IF [B, 8, G, G], proposals [B, k, 7] -> [LG_BD; LG_ID] [B, k, 256] (the heads' input)."""
        ident = self.image_descriptors(feats, proposals)
        return torch.cat([self.bd(proposals), self.id(ident)], dim=2)

    def heads(self, both: torch.Tensor) -> dict[str, torch.Tensor]:
        """Descriptors [B, k, 256] -> head logits (the suppression head sees only LG_ID)."""
        return {
            "relabel": self.relabel_head(both),  # [B, k, 3]
            "rescore": self.rescore_head(both),  # [B, k, 10]
            "suppress": self.suppress_head(both[..., 128:]),  # [B, k, 2]
        }

    def forward_features(self, feats: torch.Tensor, proposals: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.heads(self.descriptors(feats, proposals))

    def forward(self, images: torch.Tensor, proposals: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.forward_features(self.bfnet(images), proposals)


# ------------------------------------------------------------------------- preprocessing
def preprocess(images: list[np.ndarray], config: R2SNetConfig) -> torch.Tensor:
    """BGR uint8 [H, W, 3] images (any size) -> normalised RGB float [B, 3, h, w]
    (r2snet/preprocess.py, which the onnxruntime refiner uses without torch)."""
    return torch.from_numpy(preprocess_array(images, config.image_size))


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_summary(model: R2SNet) -> dict[str, int]:
    """Parameter counts: total, BFNet (without the pre-training seg head), MLPs and heads."""
    seg = count_parameters(model.bfnet.seg_head)
    bf = count_parameters(model.bfnet) - seg
    total = count_parameters(model) - seg
    return {"total": total, "bfnet": bf, "mlps_and_heads": total - bf, "seg_head": seg}


# ------------------------------------------------------------------- inference-only fusion
def _fuse_sequential(seq: nn.Sequential) -> nn.Sequential:
    mods = list(seq)
    out: list[nn.Module] = []
    i = 0
    while i < len(mods):
        m = mods[i]
        if isinstance(m, nn.Conv2d) and i + 1 < len(mods) and isinstance(mods[i + 1], nn.BatchNorm2d):
            out.append(fuse_conv_bn_eval(m, mods[i + 1]))
            i += 2
            continue
        out.append(fuse_for_inference(m, inplace=True))
        i += 1
    return nn.Sequential(*out)


def fuse_for_inference(module: nn.Module, inplace: bool = False) -> nn.Module:
    """A copy (eval mode) with every BatchNorm folded into the conv / linear layer before it:
    the same outputs up to float rounding, fewer passes over memory. Not for training.
    ``inplace``: fold into ``module`` itself (put in eval mode) instead of a copy."""
    m = (module if inplace else copy.deepcopy(module)).eval()
    if isinstance(m, nn.Sequential):
        return _fuse_sequential(m)
    if isinstance(m, BasicBlock):
        m.conv1, m.bn1 = fuse_conv_bn_eval(m.conv1, m.bn1), nn.Identity()
        m.conv2, m.bn2 = fuse_conv_bn_eval(m.conv2, m.bn2), nn.Identity()
        if m.down is not None:
            m.down = _fuse_sequential(m.down)
        return m
    if isinstance(m, SharedMLP):
        for i, bn in enumerate(m.norms):
            m.linears[i] = fuse_linear_bn_eval(m.linears[i], bn)
            m.norms[i] = nn.Identity()
        return m
    for name, child in list(m.named_children()):
        setattr(m, name, fuse_for_inference(child, inplace=True))
    return m


# ----------------------------------------------------------------------------- weights I/O
def save_weights(model: R2SNet, path: str | Path, metadata: dict | None = None, half: bool = False) -> None:
    """Write the full state dict (buffers included) as safetensors, atomically; ``metadata``
    and the model config are stored in the safetensors header (strings). ``half`` stores
    floating tensors as float16 (halves the committed pre-trained file; ``load_weights`` copies
    them back into float32 parameters)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"config": json.dumps(asdict(model.config)), "format": "r2snet-v1"}
    for key, value in (metadata or {}).items():
        meta[str(key)] = value if isinstance(value, str) else json.dumps(value)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    if half:
        state = {k: (v.half() if v.is_floating_point() else v).contiguous() for k, v in state.items()}
        meta["storage_dtype"] = "float16"
    tmp = path.with_name(path.name + ".tmp")
    save_file(state, str(tmp), metadata=meta)
    tmp.replace(path)


def read_metadata(path: str | Path) -> dict[str, str]:
    """The safetensors file's metadata; ValueError when the file is not safetensors."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except SafetensorError as e:
        raise ValueError(f"{path}: not a safetensors file ({e})") from None


def load_weights(path: str | Path, config: R2SNetConfig | None = None) -> R2SNet:
    """R2SNet from a safetensors file written by ``save_weights`` (strict: every key must match)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"R2SNet weights not found: {path}")
    if config is None:
        meta = read_metadata(path)
        config = R2SNetConfig(**json.loads(meta["config"])) if "config" in meta else R2SNetConfig()
    # built on the meta device: no random initialisation of weights that are overwritten at once
    with torch.device("meta"):
        model = R2SNet(config)
    own = model.state_dict()
    state = load_file(str(path))
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(f"{path}: not an R2SNet state dict (missing {missing[:3]}, unexpected {unexpected[:3]})")
    bad = [k for k, v in state.items() if tuple(v.shape) != tuple(own[k].shape)]
    if bad:
        raise ValueError(f"{path}: R2SNet tensors with the wrong shape: {bad[:3]}")
    # float16 storage (save_weights(half=True)) goes back to the model's own dtypes
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()}, strict=True, assign=True)
    return model.eval()


# ------------------------------------------------------------------------------- adapters
ADAPTER_PREFIX = "adapter."  # non-weight entries of an adapter state dict (e.g. adapter.k)


def load_pretrained(pretrained: R2SNet | str | Path | None = None):
    """An R2SNet from a model (copied), a path, or None (weights/r2snet_pretrained.safetensors)."""
    if isinstance(pretrained, R2SNet):
        return copy.deepcopy(pretrained)
    path = Path(pretrained) if pretrained is not None else default_pretrained_path()
    if not path.is_file():
        raise FileNotFoundError(f"pre-trained R2SNet not found at {path}; run `fleet r2snet pretrain` first")
    return load_weights(path)


def model_from_adapter_state(state: dict[str, torch.Tensor], base: R2SNet | str | Path | None = None) -> tuple[R2SNet, dict[str, float]]:
    """An adapter state dict -> (R2SNet in eval mode, adapter settings such as {"k": 30}).

    An adapter holds what adaptation changed: either the full model, or (BFNet frozen) only the
    descriptor branches and heads, in which case BFNet comes from ``base`` (a model or a
    weights path; default: the pre-trained weights of this checkout)."""
    settings = {k[len(ADAPTER_PREFIX):]: float(v.reshape(-1)[0]) for k, v in state.items() if k.startswith(ADAPTER_PREFIX)}
    # "recalibration.*": the robot's recalibrated TaskNet carried along (r2snet/recalibrated.py)
    weights = {k: v for k, v in state.items() if not k.startswith((ADAPTER_PREFIX, "recalibration."))}
    full = any(k.startswith("bfnet.") for k in weights)
    if isinstance(base, R2SNet):
        model = copy.deepcopy(base)
    elif full and base is None:
        default = R2SNetConfig()
        size = (int(settings["image_height"]), int(settings["image_width"])) if "image_height" in settings else default.image_size
        model = R2SNet(R2SNetConfig(image_size=size, grid=int(settings.get("grid", default.grid))))
    else:
        model = load_weights(base if base is not None else default_pretrained_path())
    own = model.state_dict()
    unknown = sorted(set(weights) - set(own))
    if unknown:
        raise ValueError(f"adapter has keys that are not R2SNet weights: {unknown[:3]}")
    bad = [k for k, v in weights.items() if tuple(v.shape) != tuple(own[k].shape)]
    if bad:
        raise ValueError(f"adapter tensors with the wrong shape: {bad[:3]}")
    model.load_state_dict(weights, strict=False)
    return model.eval(), settings


if __name__ == "__main__":
    m = R2SNet()
    print(parameter_summary(m))
