"""The built-in TaskNet: a small dense anchor-based door detector in pure torch.

Backbone (residual, BatchNorm, ReLU) -> feature pyramid at strides 8 / 16 / 32 (top-down
nearest upsampling + lateral 1x1, as in FPN) -> one head shared by all levels that predicts,
for every anchor, logits over {background, closed, open} and a box regression.

Images of any size are resized to the configured input size (default 256 x 192, W x H: the
simulated 320 x 240 frames scaled by 0.8, which keeps the 2-core CPU budget; boxes come back
normalised, so the size never leaks out). Shapes at 256 x 192 with the default config
(A = 6 anchor shapes per cell):
  image      [B, 3, 192, 256]  float, BGR 0-255 (normalised inside ``forward``)
  stem       [B, 24, 48, 64]   stride 4 (two stride-2 3x3 convs)
  C3         [B, 32, 24, 32]   stride 8  (strided 3x3 conv + residual blocks)
  C4         [B, 64, 12, 16]   stride 16
  C5         [B, 128, 6, 8]    stride 32
  P3/P4/P5   [B, F, 24, 32] / [B, F, 12, 16] / [B, F, 6, 8]   F = fpn_channels
  logits     [B, N, 3]  with N = (768 + 192 + 48) * A = 6,048 anchors
  deltas     [B, N, 4]  (dx, dy, dw, dh) coded by ``cloud_tasknet.anchors.encode``

Calibration: ``calib_scale`` and ``calib_bias`` (buffers, saved with the weights) map the
door logit ``l = logsumexp(z_closed, z_open) - z_bg`` to ``sigmoid(scale * l + bias)``; the
identity (1, 0) gives the plain softmax ``1 - p_bg``. They are fitted after training on
held-out frames (``cloud_tasknet.training.calibrate``) so that a confidence reads as the
probability that the detection is a correct door.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from cloud_tasknet.anchors import BOX_CODER_WEIGHTS, AnchorGenerator, decode

__all__ = ["NUM_OUTPUTS", "TaskNetConfig", "BasicBlock", "TaskNet", "count_parameters"]

NUM_OUTPUTS = 3  # background, closed, open (background first, the perception_common labels + 1)
# ImageNet statistics in BGR order (the images are OpenCV BGR); only a fixed normalisation.
_MEAN_BGR = (0.406 * 255, 0.456 * 255, 0.485 * 255)
_STD_BGR = (0.225 * 255, 0.224 * 255, 0.229 * 255)


@dataclass
class TaskNetConfig:
    """Architecture of the TaskNet (stored in the weights metadata; rebuilt from it on load)."""

    input_width: int = 256  # images are resized to this size before the network
    input_height: int = 192
    stem_channels: tuple = (16, 24)  # two stride-2 convs -> stride 4
    stage_channels: tuple = (32, 64, 128)  # strides 8, 16, 32
    stage_blocks: tuple = (1, 2, 2)  # residual blocks after each stage's strided conv
    fpn_channels: int = 48
    head_convs: int = 1
    # side of the equal-area square per level (P3, P4, P5), input pixels; with the scales the six
    # sizes form one geometric series 16 ... 128 (doors span about 7-130 px at 256 x 192)
    anchor_sizes: tuple = (16.0, 36.8, 84.6)
    anchor_scales: tuple = (1.0, 1.516)
    anchor_ratios: tuple = (2.0, 4.0, 8.0)  # height / width: doors are tall
    box_weights: tuple = BOX_CODER_WEIGHTS  # (dx, dy, dw, dh) coding weights, see cloud_tasknet.anchors

    @property
    def strides(self) -> tuple[int, ...]:
        return (8, 16, 32)

    @property
    def num_anchors(self) -> int:
        return len(self.anchor_scales) * len(self.anchor_ratios)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TaskNetConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown TaskNetConfig field(s): {', '.join(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1, relu: bool = True) -> nn.Sequential:
    layers = [nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convs with an identity (or strided 1x1) shortcut."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = _conv_bn(cin, cout, 3, stride)
        self.conv2 = _conv_bn(cout, cout, 3, 1, relu=False)
        self.short = None if stride == 1 and cin == cout else _conv_bn(cin, cout, 1, stride, relu=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.short is None else self.short(x)
        return F.relu(self.conv2(self.conv1(x)) + idt, inplace=True)


class TaskNet(nn.Module):
    """Dense anchor-based door detector (see the module docstring for shapes)."""

    def __init__(self, config: TaskNetConfig | None = None):
        super().__init__()
        self.config = cfg = config or TaskNetConfig()
        s0, s1 = cfg.stem_channels
        self.stem = nn.Sequential(_conv_bn(3, s0, 3, 2), _conv_bn(s0, s1, 3, 2))
        if len(cfg.stage_channels) != 3 or len(cfg.stage_blocks) != 3:
            raise ValueError("TaskNetConfig: stage_channels and stage_blocks need 3 entries (strides 8, 16, 32)")
        stages, cin = [], s1
        for c, n in zip(cfg.stage_channels, cfg.stage_blocks):
            stages.append(nn.Sequential(_conv_bn(cin, c, 3, 2), *[BasicBlock(c, c) for _ in range(n)]))
            cin = c
        self.stages = nn.ModuleList(stages)
        f = cfg.fpn_channels
        self.lateral = nn.ModuleList([nn.Conv2d(c, f, 1) for c in cfg.stage_channels])
        self.smooth = nn.ModuleList([_conv_bn(f, f, 3) for _ in cfg.stage_channels])
        self.head = nn.Sequential(*[_conv_bn(f, f, 3) for _ in range(cfg.head_convs)])
        a = cfg.num_anchors
        # 1x1 outputs: the 3x3 head conv before them already gives each anchor its context
        self.cls_out = nn.Conv2d(f, a * NUM_OUTPUTS, 1)
        self.box_out = nn.Conv2d(f, a * 4, 1)
        self.anchor_gen = AnchorGenerator(cfg.anchor_sizes, cfg.strides, cfg.anchor_scales, cfg.anchor_ratios)
        self.register_buffer("mean", torch.tensor(_MEAN_BGR).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD_BGR).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("calib_scale", torch.ones(()))
        self.register_buffer("calib_bias", torch.zeros(()))
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        # zero-init the last BN of each residual branch: every block starts as the identity
        for m in self.modules():
            if isinstance(m, BasicBlock):
                nn.init.zeros_(m.conv2[1].weight)
        nn.init.normal_(self.cls_out.weight, std=0.01)
        nn.init.normal_(self.box_out.weight, std=0.01)
        # background prior ~0.75: the hard-negative mining trains on about 3 negatives per positive
        with torch.no_grad():
            b = self.cls_out.bias.view(-1, NUM_OUTPUTS)
            b[:, 0] = 1.1

    def features(self, images: torch.Tensor) -> list[torch.Tensor]:
        """[B, 3, H, W] float BGR 0-255 -> [P3, P4, P5], each [B, F, h_i, w_i]."""
        x = self.stem((images - self.mean) / self.std)
        cs = []
        for stage in self.stages:
            x = stage(x)
            cs.append(x)
        c3, c4, c5 = cs
        p5 = self.lateral[2](c5)
        p4 = self.lateral[1](c4) + F.interpolate(p5, size=c4.shape[-2:], mode="nearest")
        p3 = self.lateral[0](c3) + F.interpolate(p4, size=c3.shape[-2:], mode="nearest")
        return [self.smooth[0](p3), self.smooth[1](p4), self.smooth[2](p5)]

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """[B, 3, H, W] float BGR 0-255 -> (logits [B, N, 3], deltas [B, N, 4], anchors [N, 4] xyxy pixels)."""
        feats = self.features(images)
        logits, deltas = [], []
        b = images.shape[0]
        for p in feats:
            h = self.head(p)
            logits.append(self.cls_out(h).permute(0, 2, 3, 1).reshape(b, -1, NUM_OUTPUTS))
            deltas.append(self.box_out(h).permute(0, 2, 3, 1).reshape(b, -1, 4))
        anchors = self.anchor_gen([tuple(p.shape[-2:]) for p in feats]).to(images.device)
        return torch.cat(logits, 1), torch.cat(deltas, 1), anchors

    def scores(self, logits: torch.Tensor) -> torch.Tensor:
        """logits [..., 3] -> calibrated [..., 3] = (conf, p_closed, p_open) with
        conf = sigmoid(scale * (logsumexp(z_door) - z_bg) + bias) and p_c = conf * softmax(z_door)_c."""
        door = torch.logsumexp(logits[..., 1:], -1) - logits[..., 0]
        conf = torch.sigmoid(self.calib_scale * door + self.calib_bias)
        cls = torch.softmax(logits[..., 1:], -1) * conf.unsqueeze(-1)
        return torch.cat([conf.unsqueeze(-1), cls], -1)

    def detect(self, images: torch.Tensor, top_k: int = 300) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, 3, H, W] -> (boxes [B, K, 4] xyxy input pixels clipped to the image,
        scores [B, K, 3] (conf, p_closed, p_open)), the K = min(top_k, N) most confident
        anchors per image, conf descending. No NMS, no threshold."""
        logits, deltas, anchors = self(images)
        sc = self.scores(logits)
        k = min(int(top_k), sc.shape[1])
        conf, idx = sc[..., 0].topk(k, dim=1, sorted=True)
        sel_deltas = torch.gather(deltas, 1, idx.unsqueeze(-1).expand(-1, -1, 4))
        boxes = decode(anchors[idx.reshape(-1)].reshape(-1, 4), sel_deltas.reshape(-1, 4), self.config.box_weights).reshape(-1, k, 4)
        h, w = images.shape[-2:]
        boxes = torch.stack([boxes[..., 0].clamp(0, w), boxes[..., 1].clamp(0, h), boxes[..., 2].clamp(0, w), boxes[..., 3].clamp(0, h)], -1)
        return boxes, torch.gather(sc, 1, idx.unsqueeze(-1).expand(-1, -1, 3))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
