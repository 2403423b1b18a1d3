"""Refinement at inference: TaskNet proposals [N, 7] + image -> door detections.

R2SNet path (paper, Sec. III and the spec's "Inference"):
    top-k proposals -> R2SNet heads -> relabel (argmax; background dropped), rescore
    (argmax bin x 0.1, or optionally the expected value of the bins), suppress (background
    dropped) -> class-agnostic NMS at IoU 0.5 on the new confidence -> confidence >= rho_c (0.5).
TaskNet baseline: the same top-k raw proposals -> class-agnostic NMS 0.5 -> conf >= 0.75.

Ablations: ``heads`` lists the heads in use. Without "relabel" a box keeps the TaskNet's label;
without "rescore" it keeps the TaskNet's confidence; without "suppress" nothing is suppressed.

Imports: torch loads inside the functions and the ``R2SNetRefiner`` that need it, because the
robot agent imports this module for its settings (``PRECISIONS``) and stays torch-free until its
first adapter.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from perception_common.boxes import cxcywh_norm_to_xyxy, nms
from perception_common.transport.wire import proposal_rows_problem
from r2snet.recalibration import Recalibration, carried_recalibration

__all__ = ["ALL_HEADS", "PRECISIONS", "native_bfloat16", "resolve_precision", "RefineConfig", "Detections",
           "check_proposals", "topk_proposals", "pad_proposals", "decode_heads", "postprocess", "refine_outputs",
           "tasknet_labels", "tasknet_baseline", "R2SNetRefiner"]

ALL_HEADS = ("relabel", "rescore", "suppress")
PRECISIONS = ("float32", "bfloat16", "auto")


def native_bfloat16() -> bool:
    """True where this CPU has bfloat16 matrix instructions (AMX or AVX512-BF16) that oneDNN uses."""
    import torch

    try:
        return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    except AttributeError:  # an older torch without the probes
        return False


def resolve_precision(precision: str) -> str:
    """"auto" -> "bfloat16" or "float32" for this machine; the others unchanged."""
    if precision == "auto":
        return "bfloat16" if native_bfloat16() else "float32"
    return precision


@dataclass
class RefineConfig:
    k: int = 30  # proposals per image given to R2SNet (the k most confident)
    nms_iou: float = 0.5
    conf_threshold: float = 0.5  # rho_c for R2SNet (paper text; the reference evaluation used 0.38)
    # "argmax": bin index x 0.1 (paper); "expected": sum_i p_i * 0.1 i; "soft": nothing is dropped
    # by a label: every box keeps its most likely door class and scores
    # P(door) x P(object) x expected IoU (a ranking of all k boxes, for the full-curve mAP)
    confidence: str = "argmax"
    heads: tuple[str, ...] = ALL_HEADS
    # BFNet arithmetic: "float32"; "bfloat16" (BFNet weights and input in bfloat16, the box
    # descriptors and heads stay float32); "auto" = bfloat16 where the CPU has native bfloat16
    # matrix units (AMX / AVX512-BF16, where oneDNN runs it ~2x faster), else float32
    precision: str = "float32"

    def __post_init__(self) -> None:
        self.heads = tuple(self.heads)
        if self.confidence not in ("argmax", "expected", "soft"):
            raise ValueError(f"confidence must be 'argmax', 'expected' or 'soft', got {self.confidence!r}")
        bad = set(self.heads) - set(ALL_HEADS)
        if bad or not self.heads:
            raise ValueError(f"heads must be a non-empty subset of {ALL_HEADS}, got {self.heads}")
        if self.k < 1:
            raise ValueError("k must be >= 1")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")


@dataclass
class Detections:
    """Detections of one image: pixel xyxy boxes [n, 4] float32, labels [n] int64 (0 closed,
    1 open), scores [n] float32, sorted by score descending."""

    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))
    labels: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    def __len__(self) -> int:
        return int(len(self.scores))


def check_proposals(proposals: np.ndarray, where: str = "proposals") -> np.ndarray:
    """Validate and return float32 [N, 7]; ValueError with a clear message for anything else
    (garbage objects, wrong shapes, NaN/inf, values out of range: the checks of the wire's
    ``proposal_rows_problem``, shared with the responder's replies)."""
    try:
        p = np.asarray(proposals, dtype=np.float32)
    except (TypeError, ValueError, OverflowError) as e:
        raise ValueError(f"{where}: not an array of numbers ({type(e).__name__})") from None
    if p.ndim != 2 or p.shape[1] != 7:
        raise ValueError(f"{where}: expected [N, 7] rows [cx, cy, w, h, conf, p_closed, p_open], got shape {p.shape}")
    problem = proposal_rows_problem(p)
    if problem:
        raise ValueError(f"{where}: {problem}")
    return p


def topk_proposals(proposals: np.ndarray, k: int) -> np.ndarray:
    """The k most confident proposals [min(k, N), 7], confidence descending (stable)."""
    p = check_proposals(proposals)
    order = np.argsort(-p[:, 4], kind="stable")[:k]
    return p[order]


def pad_proposals(proposals: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Top-k proposals padded to exactly k rows -> (padded [k, 7], valid [k] bool).

    Padding repeats the last real row (so the max-pooled global features are unchanged); with
    no proposal at all it is a zero row. Padded rows are ignored by the losses and at inference."""
    p = topk_proposals(proposals, k)
    valid = np.zeros(k, dtype=bool)
    valid[: len(p)] = True
    if len(p) == k:
        return p, valid
    fill = p[-1:] if len(p) else np.zeros((1, 7), np.float32)
    return np.concatenate([p, np.repeat(fill, k - len(p), axis=0)]).astype(np.float32), valid


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def decode_heads(proposals: np.ndarray, outputs: dict[str, np.ndarray], config: RefineConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-proposal refined (label, confidence) of one image.

    proposals [k, 7]; outputs: logits relabel [k, 3], rescore [k, 10], suppress [k, 2].
    Returns labels [k] int64 (-1 = background / suppressed, else 0 closed / 1 open) and
    confidences [k] float32."""
    tasknet_label = np.argmax(proposals[:, 5:7], axis=1).astype(np.int64)
    labels = tasknet_label.copy()
    conf = proposals[:, 4].astype(np.float32).copy()
    if config.confidence == "soft":
        return _decode_soft(proposals, outputs, config, labels, conf)
    if "relabel" in config.heads:
        labels = np.argmax(outputs["relabel"], axis=1).astype(np.int64) - 1  # 0 background -> -1
    if "rescore" in config.heads:
        logits = outputs["rescore"]
        if config.confidence == "argmax":
            conf = np.argmax(logits, axis=1).astype(np.float32) * 0.1
        else:
            conf = _expected_iou(logits)
    if "suppress" in config.heads:
        labels = np.where(np.argmax(outputs["suppress"], axis=1) == 0, -1, labels)
    return labels, conf


def _expected_iou(rescore_logits: np.ndarray) -> np.ndarray:
    """Rescore logits [k, 10] -> the expected value of the bins, sum_i p_i * 0.1 i, float32 [k]."""
    bins = np.arange(rescore_logits.shape[1], dtype=np.float32) * 0.1
    return (_softmax(rescore_logits) * bins).sum(axis=1).astype(np.float32)


def _decode_soft(proposals, outputs, config, labels, conf) -> tuple[np.ndarray, np.ndarray]:
    """``confidence="soft"``: no box is dropped; score = P(door) x P(object) x E[IoU] over the
    heads in use (a missing head contributes the TaskNet's confidence or a factor 1)."""
    score = np.ones(len(proposals), np.float32)
    if "relabel" in config.heads:
        p = _softmax(outputs["relabel"])
        labels = np.argmax(p[:, 1:], axis=1).astype(np.int64)
        score *= 1.0 - p[:, 0]
    if "rescore" in config.heads:
        score *= _expected_iou(outputs["rescore"])
    else:
        score *= conf
    if "suppress" in config.heads:
        score *= _softmax(outputs["suppress"])[:, 1]
    return labels, score.astype(np.float32)


def postprocess(boxes_norm: np.ndarray, labels: np.ndarray, scores: np.ndarray, width: int, height: int,
                nms_iou: float, conf_threshold: float) -> Detections:
    """Drop labels < 0, class-agnostic NMS, then scores >= conf_threshold -> Detections (pixels)."""
    keep = labels >= 0
    boxes = cxcywh_norm_to_xyxy(boxes_norm[keep], width, height)
    labels, scores = labels[keep], scores[keep].astype(np.float32)
    idx = nms(boxes, scores, nms_iou)
    idx = idx[scores[idx] >= conf_threshold - 1e-6]  # bins are multiples of 0.1: guard float error
    return Detections(boxes[idx].astype(np.float32), labels[idx].astype(np.int64), scores[idx])


def refine_outputs(proposals: np.ndarray, outputs: dict[str, np.ndarray], valid: np.ndarray,
                   width: int, height: int, config: RefineConfig) -> Detections:
    """R2SNet head outputs of one image (as numpy) -> Detections after NMS and threshold."""
    labels, conf = decode_heads(proposals, outputs, config)
    labels = np.where(valid, labels, -1)
    return postprocess(proposals[:, :4], labels, conf, width, height, config.nms_iou, config.conf_threshold)


def tasknet_labels(proposals: np.ndarray, class_bias: float = 0.0) -> np.ndarray:
    """TaskNet labels of proposal rows [N, 7]: open (1) where log p_open - log p_closed +
    ``class_bias`` > 0, else closed (0). With bias 0 this is the argmax of the class scores."""
    eps = 1e-12
    ratio = np.log(proposals[:, 6].astype(np.float64) + eps) - np.log(proposals[:, 5].astype(np.float64) + eps)
    return (ratio + class_bias > 0).astype(np.int64)


def tasknet_baseline(proposals: np.ndarray, width: int, height: int, k: int = 30,
                     nms_iou: float = 0.5, conf_threshold: float = 0.75, class_bias: float = 0.0) -> Detections:
    """The R2SNet paper's TaskNet post-processing: top-k raw proposals -> class-agnostic NMS 0.5 ->
    confidence >= 0.75; the label is the argmax of the class scores (shifted by ``class_bias``,
    a per-robot recalibration, see ``r2snet.recalibrated``)."""
    p = topk_proposals(proposals, k)
    labels = tasknet_labels(p, class_bias)
    return postprocess(p[:, :4], labels, p[:, 4], width, height, nms_iou, conf_threshold)


class R2SNetRefiner:
    """Runs R2SNet on frames: ``refine(image, proposals) -> Detections``.

    ``model`` is a ``r2snet.model.R2SNet``; with ``fuse`` (default) the refiner runs a
    copy with BatchNorm folded into the layers before it and BFNet's convolutions prepacked for
    oneDNN (same outputs up to float rounding, faster). With ``config.precision`` bfloat16 that
    copy's BFNet is cast to bfloat16 (needs ``fuse``: the caller's model is never changed).
    ``own``: the model was made for this refiner alone (``from_state``), so it is fused in place
    instead of copied. ``recalibration``: the robot's recalibrated TaskNet when the adapter
    carries one (``from_state`` reads it), so the robot can report it beside the adapter."""

    kind = "r2snet"
    operating_threshold = None  # the agent applies its r2snet_threshold (paper rho_c)

    def __init__(self, model, config: RefineConfig | None = None, fuse: bool = True, own: bool = False,
                 recalibration: Recalibration | None = None):
        import torch

        from r2snet.model import fuse_for_inference

        self.config = config or RefineConfig()
        self.recalibration = recalibration
        self.precision = resolve_precision(self.config.precision)
        if self.precision == "bfloat16" and not fuse:
            raise ValueError("precision bfloat16 needs fuse=True (it casts the refiner's own copy)")
        self._dtype = torch.bfloat16 if self.precision == "bfloat16" else torch.float32
        self.model = fuse_for_inference(model, inplace=own) if fuse else model.eval()
        self.packed_layers = 0
        if fuse:  # the fused copy is ours: channels-last convolutions take oneDNN's faster CPU
            # path (measured ~1.2-1.6x for BFNet), same outputs up to float rounding; weights
            # prepacked once instead of reordered on every call (r2snet/packed_conv.py)
            # lazy: loads torch, which importing this module does not (the agent's settings use it)
            from r2snet.packed_conv import prepack_convolutions

            self.model.bfnet.to(memory_format=torch.channels_last).to(self._dtype)
            h, w = self.model.config.image_size
            example = torch.zeros((1, 3, h, w), dtype=self._dtype).contiguous(memory_format=torch.channels_last)
            self.packed_layers = prepack_convolutions(self.model.bfnet, example)

    @classmethod
    def from_state(cls, state: dict, base=None, **overrides) -> R2SNetRefiner:
        """An adapter state dict (see ``r2snet.model.model_from_adapter_state``) -> R2SNetRefiner;
        the adapter's own ``k`` is used unless ``overrides`` sets it, and the recalibration it
        carries is the refiner's."""
        from r2snet.model import model_from_adapter_state

        model, settings = model_from_adapter_state(state, base)  # a new model (a copy of a given base)
        if "k" in settings:
            overrides.setdefault("k", int(settings["k"]))
        return cls(model, RefineConfig(**overrides), own=True, recalibration=carried_recalibration(state))

    @classmethod
    def from_bytes(cls, data: bytes, base=None, **overrides) -> R2SNetRefiner:
        """safetensors bytes of an adapter -> R2SNetRefiner (``nms_iou`` etc. as keyword overrides)."""
        from safetensors.torch import load

        try:
            state = load(bytes(data))
        except Exception as e:  # safetensors raises its own error types
            raise ValueError(f"not a safetensors adapter ({len(data)} bytes): {e}") from None
        return cls.from_state(state, base, **overrides)

    def detect(self, image: np.ndarray, proposals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Refinement + class-agnostic NMS without the confidence threshold (the caller
        thresholds) -> (pixel xyxy [n, 4], conf [n], label [n])."""
        d = self.refine_batch([image], [proposals], conf_threshold=0.0)[0]
        return d.boxes, d.scores, d.labels

    def refine(self, image: np.ndarray, proposals: np.ndarray) -> Detections:
        return self.refine_batch([image], [proposals])[0]

    def refine_batch(self, images: list[np.ndarray], proposals: list[np.ndarray],
                     conf_threshold: float | None = None) -> list[Detections]:
        """Batched ``refine``; ``conf_threshold`` overrides the config's (0 keeps all)."""
        import torch

        from r2snet.model import preprocess

        if len(images) != len(proposals):
            raise ValueError(f"{len(images)} images but {len(proposals)} proposal sets")
        if not images:
            return []
        padded, valids = zip(*(pad_proposals(p, self.config.k) for p in proposals))
        with torch.inference_mode():
            x = preprocess(list(images), self.model.config).contiguous(memory_format=torch.channels_last)
            feats = self.model.bfnet(x.to(self._dtype)).float()  # IF [B, 8, G, G]
            out = self.outputs(feats, torch.from_numpy(np.stack(padded)), x)
            out = {name: t.numpy() for name, t in out.items()}
        cfg = self.config if conf_threshold is None else dataclasses.replace(self.config, conf_threshold=conf_threshold)
        dets = []
        for i, img in enumerate(images):
            per_image = {name: v[i] for name, v in out.items()}
            dets.append(self.decode(padded[i], per_image, valids[i], img.shape[1], img.shape[0], cfg))
        return dets

    def outputs(self, feats, proposals, image) -> dict:
        """IF [B, 8, G, G], padded proposals [B, k, 7], the preprocessed frames [B, 3, h, w] (the
        anchored kind's image branch crops them) -> per-proposal outputs (tensors [B, k, ...])."""
        return self.model.forward_features(feats, proposals)

    def decode(self, proposals: np.ndarray, outputs: dict[str, np.ndarray], valid: np.ndarray, width: int, height: int,
               config: RefineConfig) -> Detections:
        """One image's outputs -> Detections (NMS, threshold)."""
        return refine_outputs(proposals, outputs, valid, width, height, config)
