"""The anchored adapter's image branch: a small CNN that reads each proposal's pixels (and a
ring of context) and corrects the TaskNet's open / closed label.

Why: the anchored head (r2snet/anchored.py) sees only frozen features, and on the target
environments the TaskNet's label is right for only ~71-78 % of the proposals on a door
(issue #24); the robot's pool holds the pixels that tell open from closed. The branch adds a
residual to the class logit and, from a second last layer on the same hidden features, to the
door logit:

    class logit = log p_open - log p_closed + r_class(head) + r_image(crop, meta)
    door logit  = logit(conf) + r_door(head) + r_image_door(crop, meta)

The door output exists because the head's door residual reads only frozen features, so the
class branch alone cannot raise the door AP (docs/experiments/yardstick_ceiling/README.md);
whether it is trained is chosen on the robot's pool (r2snet/image_branch_training.py).

Per proposal (shapes for B images, k proposals):

    image [B, 3, h, w] (the preprocessed BFNet input, r2snet/preprocess.py)
      --proposal_crops (bilinear grid_sample, the box enlarged by ``context``)--> [B, k, 3, Hc, Wc]
    crop --3 conv layers (stride 2) + global mean--> [B, k, C]
    meta [B, k, 6] (logit(conf), class log-ratio, cx, cy, w, h), standardised
    [C + 6] --MLP--> hidden --out--> r_image [B, k], --door_out--> r_image_door [B, k]
    (both last layers zero-initialised: an untrained branch adds 0; an adapter file without
    ``door_out`` tensors, older than it, loads with it at zero: class only)

The crop is an op of the graph (``grid_sample``), so the ONNX export computes it from the same
``image`` input as torch, and the robot's refiner needs nothing new. Training is in
r2snet/image_branch_training.py.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from r2snet.anchored_decode import CONF_EPS

__all__ = ["N_META", "CROP_HW", "CONTEXT", "PREFIX", "proposal_crops", "branch_meta", "ClassImageBranch", "branch_state",
           "branch_from_state", "load_branch_prior"]

N_META = 6
CROP_HW = (48, 24)  # (height, width): doors are portrait
CONTEXT = 1.3  # the crop covers the box enlarged by this factor (a ring of wall and floor)
PREFIX = "anchored.image."  # the branch's tensors in an anchored adapter file
_SETTINGS = ("channels", "hidden", "crop_hw", "context")


def proposal_crops(image: torch.Tensor, proposals: torch.Tensor, crop_hw: tuple[int, int] = CROP_HW,
                   context: float = CONTEXT) -> torch.Tensor:
    """image [B, 3, h, w], proposals [B, k, 7] (normalised cx, cy, w, h first) -> crops
    [B, k, 3, Hc, Wc], bilinear, zeros outside the image (the normalised mean colour). A
    mirrored box on the mirrored image gives the mirrored crop (up to float rounding)."""
    hc, wc = crop_hw
    b, k = proposals.shape[0], proposals.shape[1]
    # sample-cell centres in [-0.5, 0.5] of the enlarged box
    ys = (torch.arange(hc, dtype=image.dtype) + 0.5) / hc - 0.5
    xs = (torch.arange(wc, dtype=image.dtype) + 0.5) / wc - 0.5
    cx, cy, w, h = (proposals[..., i:i + 1] for i in range(4))  # [B, k, 1]
    gx = (cx + xs * (context * w)) * 2.0 - 1.0  # [B, k, Wc], grid_sample's [-1, 1] (align_corners=False)
    gy = (cy + ys * (context * h)) * 2.0 - 1.0  # [B, k, Hc]
    grid = torch.stack([gx[:, :, None, :].expand(b, k, hc, wc), gy[:, :, :, None].expand(b, k, hc, wc)], dim=-1)
    out = F.grid_sample(image, grid.reshape(b, k * hc, wc, 2), mode="bilinear", padding_mode="zeros",
                        align_corners=False)  # [B, 3, k * Hc, Wc]
    return out.reshape(b, image.shape[1], k, hc, wc).permute(0, 2, 1, 3, 4)


def branch_meta(proposals: torch.Tensor) -> torch.Tensor:
    """Proposals [..., 7] -> [..., N_META]: the TaskNet's logit(conf) and open / closed log-ratio, and the box."""
    conf = proposals[..., 4].clamp(CONF_EPS, 1 - CONF_EPS)
    ratio = torch.log(proposals[..., 6] + 1e-12) - torch.log(proposals[..., 5] + 1e-12)
    return torch.cat([torch.logit(conf)[..., None], ratio[..., None], proposals[..., :4]], dim=-1)


class ClassImageBranch(nn.Module):
    """crops [..., 3, Hc, Wc] + meta [..., N_META] -> class residual [...] (``forward``), or
    (door, class) residuals [..., 2] (``pair``). ``mean`` / ``std`` standardise the meta (the
    training rows' statistics, stored in the adapter); both last layers start at zero."""

    def __init__(self, channels: tuple[int, int, int] = (16, 32, 32), hidden: int = 32, dropout: float = 0.1,
                 crop_hw: tuple[int, int] = CROP_HW, context: float = CONTEXT):
        super().__init__()
        self.crop_hw, self.context = tuple(int(v) for v in crop_hw), float(context)
        self.register_buffer("mean", torch.zeros(N_META))
        self.register_buffer("std", torch.ones(N_META))
        layers, c_in = [], 3
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.ReLU()]
            c_in = c
        self.conv = nn.Sequential(*layers)
        self.drop = nn.Dropout(dropout)
        self.hidden = nn.Linear(c_in + N_META, hidden)
        self.out = nn.Linear(hidden, 1)
        # drawn outside the global RNG stream: a branch built before the door output existed
        # consumed no draws for it, so the dropout masks of its training (seeded before the
        # branch is built, r2snet/image_branch_training.py) stay those of a class-only branch
        with torch.random.fork_rng(devices=[]):
            self.door_out = nn.Linear(hidden, 1)
        for layer in (self.out, self.door_out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def features(self, crops: torch.Tensor, meta: torch.Tensor) -> torch.Tensor:
        """The hidden features both last layers read: [M, hidden] for the M = prod(lead) rows."""
        f = self.conv(crops.reshape(-1, *crops.shape[-3:])).mean(dim=(2, 3))  # [M, C]
        z = ((meta - self.mean) / self.std).reshape(-1, meta.shape[-1])
        return F.relu(self.hidden(self.drop(torch.cat([f, z], dim=-1))))

    def forward(self, crops: torch.Tensor, meta: torch.Tensor) -> torch.Tensor:
        return self.out(self.features(crops, meta))[:, 0].reshape(crops.shape[:-3])

    def pair(self, crops: torch.Tensor, meta: torch.Tensor) -> torch.Tensor:
        """-> (door, class) residuals [..., 2], the order of the anchored head's residual."""
        h = self.features(crops, meta)
        return torch.cat([self.door_out(h), self.out(h)], dim=-1).reshape(*crops.shape[:-3], 2)

    def residual(self, image: torch.Tensor, proposals: torch.Tensor) -> torch.Tensor:
        """image [B, 3, h, w], proposals [B, k, 7] -> (door, class) residuals [B, k, 2]."""
        return self.pair(proposal_crops(image, proposals, self.crop_hw, self.context), branch_meta(proposals))


def branch_state(branch: ClassImageBranch) -> dict:
    """The branch's tensors in an anchored adapter file (``anchored.image.*``): weights, meta
    statistics and its architecture (channels, hidden, crop size, context)."""
    state = {PREFIX + k: v.detach().clone().contiguous() for k, v in branch.state_dict().items()}
    channels = [m.out_channels for m in branch.conv if isinstance(m, nn.Conv2d)]
    state.update({PREFIX + "channels": torch.tensor(channels, dtype=torch.int64),
                  PREFIX + "hidden": torch.tensor([branch.hidden.out_features], dtype=torch.int64),
                  PREFIX + "crop_hw": torch.tensor(branch.crop_hw, dtype=torch.int64),
                  PREFIX + "context": torch.tensor([branch.context], dtype=torch.float64)})
    return state


def branch_from_state(state: dict) -> ClassImageBranch | None:
    """The branch an anchored adapter's tensors hold (eval mode), None when they hold none;
    ValueError if malformed."""
    if not any(k.startswith(PREFIX) for k in state):
        return None
    try:
        channels = tuple(int(c) for c in state[PREFIX + "channels"].reshape(-1))
        crop_hw = tuple(int(c) for c in state[PREFIX + "crop_hw"].reshape(-1))
        context = float(state[PREFIX + "context"].reshape(-1)[0])
        if len(channels) != 3 or len(crop_hw) != 2 or min(channels + crop_hw) < 1 or not 0 < context < 10:
            raise ValueError(f"channels {channels}, crop {crop_hw}, context {context}")
        branch = ClassImageBranch(channels, int(state[PREFIX + "hidden"].reshape(-1)[0]), crop_hw=crop_hw, context=context)
        tensors = {k[len(PREFIX):]: v for k, v in state.items() if k.startswith(PREFIX) and k[len(PREFIX):] not in _SETTINGS}
        # a file older than the door output has none: it stays at zero (the class residual alone)
        tensors = {**{f"door_out.{n}": p.detach().clone() for n, p in branch.door_out.named_parameters()}, **tensors}
        branch.load_state_dict(tensors)
    except (KeyError, RuntimeError, ValueError) as e:
        raise ValueError(f"malformed image branch in an anchored adapter: {e}") from None
    if not all(torch.isfinite(p).all() for p in branch.state_dict().values()):
        raise ValueError("the anchored adapter's image branch holds non-finite values")
    return branch.eval()


def load_branch_prior(path: str) -> dict:
    """A pre-trained branch file (``fleet experiments image-branch-prior``) -> its state dict,
    the start of ``ImageBranchTrainConfig.prior``; ValueError if it holds no valid branch."""
    from safetensors.torch import load_file

    branch = branch_from_state(load_file(path))
    if branch is None:
        raise ValueError(f"{path} holds no image branch")
    return branch.state_dict()
