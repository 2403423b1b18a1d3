"""Prepacked oneDNN convolutions for CPU inference (the R2SNetRefiner's own BN-folded BFNet copy).

PyTorch's eager ``nn.Conv2d`` on the CPU hands oneDNN a plain weight tensor, and oneDNN
reorders it into its blocked layout on *every* call. For BFNet's weight-heavy convolutions on
small maps (256 channels at 8 x 8 or 4 x 5) that reorder costs more than the arithmetic:
measured 1.3-2.8x per convolution (bfloat16, 1 thread). ``prepack_convolutions`` reorders each
weight once, for the input shape it will see, and calls oneDNN's fused convolution op directly,
with a following ReLU fused in where a ``Sequential`` has one.

The op (``torch.ops.mkldnn._convolution_pointwise``) is the one TorchInductor's CPU backend
emits; it is not public API, so ``prepack_convolutions`` checks each packed layer against the
plain convolution on its own input and keeps the plain layer when the op is missing or differs
(once per layer geometry, input shape and dtype in a process).
Inference only: packed layers have no gradients and cannot be trained or saved.
"""
from __future__ import annotations

import torch
import torch.nn as nn

__all__ = ["packing_available", "PackedConv2d", "prepack_convolutions"]


def packing_available() -> bool:
    """True where this torch build has oneDNN and its fused convolution ops."""
    return bool(torch.backends.mkldnn.is_available()
                and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
                and hasattr(torch.ops.mkldnn, "_reorder_convolution_weight"))


class PackedConv2d(nn.Module):
    """A Conv2d (+ optional ReLU) with its weight prepacked for one input shape [B, C, H, W].

    Other batch sizes give the same result (oneDNN converts as needed); the speed-up holds for
    the shape packed for."""

    def __init__(self, conv: nn.Conv2d, input_shape: tuple[int, ...], relu: bool = False):
        super().__init__()
        if conv.padding_mode != "zeros" or isinstance(conv.padding, str):
            raise ValueError("only explicit zero padding can be packed")
        self.padding, self.stride = list(conv.padding), list(conv.stride)
        self.dilation, self.groups = list(conv.dilation), int(conv.groups)
        self.attr = "relu" if relu else "none"
        with torch.no_grad():
            weight = conv.weight.detach().contiguous(memory_format=torch.channels_last)
            self.register_buffer("weight", torch.ops.mkldnn._reorder_convolution_weight(
                weight, self.padding, self.stride, self.dilation, self.groups, list(input_shape)))
        self.register_buffer("bias", None if conv.bias is None else conv.bias.detach().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ops.mkldnn._convolution_pointwise(
            x.contiguous(memory_format=torch.channels_last), self.weight, self.bias,
            self.padding, self.stride, self.dilation, self.groups, self.attr, [], "")


def prepack_convolutions(module: nn.Module, example: torch.Tensor, atol: float = 1e-2) -> int:
    """Replace, in place, every ``nn.Conv2d`` of ``module`` that ``module(example)`` runs by a
    PackedConv2d for the shape it saw (fusing the ReLU that directly follows it in a
    Sequential). ``module`` must be in eval mode with BatchNorm already folded. A layer whose
    packed output differs from the plain one by more than ``atol`` x its scale stays plain.
    Returns the number of layers packed (0 where packing is unavailable)."""
    if not packing_available():
        return 0
    shapes: dict[nn.Module, tuple[int, ...]] = {}

    def record(conv: nn.Module, args: tuple) -> None:  # a pre-hook that returns None keeps the input
        shapes.setdefault(conv, tuple(args[0].shape))

    hooks = [m.register_forward_pre_hook(record) for m in module.modules() if isinstance(m, nn.Conv2d)]
    try:
        with torch.inference_mode():
            module(example)
    finally:
        for h in hooks:
            h.remove()
    packed = 0
    for parent in list(module.modules()):
        children = list(parent.named_children())
        for i, (name, child) in enumerate(children):
            if not isinstance(child, nn.Conv2d) or child not in shapes:
                continue
            relu = (isinstance(parent, nn.Sequential) and i + 1 < len(children)
                    and isinstance(children[i + 1][1], nn.ReLU))
            layer = _checked(child, shapes[child], relu, atol)
            if layer is None:
                continue
            setattr(parent, name, layer)
            if relu:  # the ReLU now runs inside the convolution
                setattr(parent, children[i + 1][0], nn.Identity())
            packed += 1
    return packed


# (layer geometry, input shape, dtype, relu, atol) -> whether the packed op reproduced the plain
# convolution: whether the op works depends on these, not on the weight values, so each is
# checked once per process (a worker builds a refiner per candidate adapter)
_CHECKED: dict[tuple, bool] = {}


def _checked(conv: nn.Conv2d, shape: tuple[int, ...], relu: bool, atol: float) -> PackedConv2d | None:
    """A PackedConv2d that reproduces ``conv`` (+ ReLU) on a random input of ``shape``, or None."""
    key = (tuple(conv.weight.shape), conv.bias is not None, tuple(conv.stride), tuple(conv.padding),
           tuple(conv.dilation), conv.groups, conv.padding_mode, shape, conv.weight.dtype, relu, atol)
    known = _CHECKED.get(key)
    if known is False:
        return None
    try:
        layer = PackedConv2d(conv, shape, relu)
        if known:
            return layer
        x = torch.randn(shape, dtype=conv.weight.dtype).contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            want = conv(x)
            if relu:
                want = torch.relu(want)
            got = layer(x)
        scale = float(want.abs().max().float()) or 1.0
        _CHECKED[key] = got.shape == want.shape and float((got.float() - want.float()).abs().max()) <= atol * scale
        return layer if _CHECKED[key] else None
    except (RuntimeError, ValueError):  # an op this build lacks for the dtype / layout
        _CHECKED[key] = False
        return None
