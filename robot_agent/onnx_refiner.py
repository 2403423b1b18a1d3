"""The robot's refiner on onnxruntime + numpy: no torch in the agent process.

How an adapter's ONNX reaches the robot (docs/onnx.md): the worker exports it once per version
(r2snet/export.py) and stores it beside the version; the fleet signature covers its digest
(perception_common/transport/adapter_signature.py). The agent fetches it with the adapter and
checks that digest before every load, cached files included (robot_agent/adapter_updater.py);
``load_onnx_refiner`` gets the checked bytes, never a path, so nothing can change the file
between the check and the load. The robot never exports.

Per frame (shapes for one image, k proposals):

    image uint8 BGR [H, W, 3] --r2snet/preprocess.py--> [1, 3, h, w]
    proposals [N, 7] --top-k, pad--> [1, k, 7] (+ valid [k])
    onnxruntime -> r2snet: relabel [1, k, 3], rescore [1, k, 10], suppress [1, k, 2]
                   anchored: residual [1, k, 2] (an image branch's proposal crops are cut
                   inside the graph from the same image input, r2snet/image_branch.py)
    numpy decoding (r2snet/refine.py, r2snet/anchored_decode.py) -> NMS -> Detections

The recalibrated TaskNet kind has no network: it runs as ``RecalibratedTaskNet`` from the
adapter tensors read with safetensors' numpy loader.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import logging
from pathlib import Path

import numpy as np

from perception_common.runtime.malloc import release_free_memory
from r2snet.adapter_kinds import adapter_kind
from r2snet.anchored_decode import DECODINGS, decode_anchored
from r2snet.export import MAX_K
from r2snet.preprocess import preprocess_array
from r2snet.recalibrated import RecalibratedTaskNet
from r2snet.recalibration import Recalibration, carried_recalibration
from r2snet.refine import Detections, RefineConfig, pad_proposals, refine_outputs
from r2snet.refiner_protocol import Refiner

__all__ = ["TRIM_EVERY_FRAMES", "OnnxRefinerError", "numpy_state", "OnnxRefiner", "load_onnx_refiner",
           "onnx_available", "agent_onnx_refiner"]

log = logging.getLogger("robot_agent.onnx_refiner")
# Every this many frames the freed heap goes back to the OS: per-frame numpy / onnxruntime
# scratch otherwise leaves ~20 MB of free pages counted in the RSS (measured, docs/results.md).
TRIM_EVERY_FRAMES = 32


class OnnxRefinerError(RuntimeError):
    """The adapter has no ONNX, or its ONNX could not be loaded for onnxruntime."""


def numpy_state(data: bytes) -> dict[str, np.ndarray]:
    """safetensors bytes -> numpy arrays (never pickle); ValueError if they are not safetensors."""
    from safetensors.numpy import load

    try:
        return load(bytes(data))
    except Exception as e:  # safetensors raises its own error types
        raise ValueError(f"not a safetensors adapter ({len(data)} bytes): {e}") from None


def _first(state: dict, name: str) -> float:
    return float(np.asarray(state[name]).reshape(-1)[0])


class OnnxRefiner:
    """An exported adapter on onnxruntime, a ``r2snet.refiner_protocol.Refiner``."""

    precision = "float32"
    packed_layers = 0

    def __init__(self, onnx: bytes | str | Path, kind: str, config: RefineConfig, decoding: str = "dual",
                 threads: int | None = 1, recalibration: Recalibration | None = None):
        import onnxruntime as ort

        # the graph's dynamic k axis is exported as 1..MAX_K, bounds onnxruntime does not enforce
        if not 1 <= config.k <= MAX_K:
            raise OnnxRefinerError(f"adapter k = {config.k} outside the ONNX graph's range 1..{MAX_K}")
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        options.log_severity_level = 3  # errors only: its graph-optimisation notes are not the robot's concern
        model = onnx if isinstance(onnx, bytes) else str(onnx)
        try:
            self.session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime's own error types: bytes that are no model
            raise OnnxRefinerError(f"onnxruntime cannot load the ONNX: {str(e)[:300]}") from None
        release_free_memory()  # building the session peaks ~40 MB above what it keeps (docs/results.md)
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get("door_fleet.kind") != kind:
            raise OnnxRefinerError(f"the ONNX holds kind {meta.get('door_fleet.kind')!r}, the adapter is {kind!r}")
        self.image_size = tuple(json.loads(meta["door_fleet.image_size"]))
        self.kind, self.config, self.decoding = kind, config, decoding
        # the anchored kind's own operating point (chosen on the robot's pool); None: the agent's
        self.operating_threshold = config.conf_threshold if kind == "r2snet_anchored" else None
        self.recalibration = recalibration  # the robot's recalibrated TaskNet, when the adapter carries one
        self.outputs = [o.name for o in self.session.get_outputs()]
        self.sha256 = meta.get("door_fleet.adapter_sha256", "")
        self._frames_since_trim = 0

    def refine_batch(self, images: list[np.ndarray], proposals: list[np.ndarray],
                     conf_threshold: float | None = None) -> list[Detections]:
        if len(images) != len(proposals):
            raise ValueError(f"{len(images)} images but {len(proposals)} proposal sets")
        cfg = self.config if conf_threshold is None else dataclasses.replace(self.config, conf_threshold=conf_threshold)
        dets = []
        for image, rows in zip(images, proposals):
            padded, valid = pad_proposals(rows, cfg.k)
            x = preprocess_array([image], self.image_size)
            out = dict(zip(self.outputs, self.session.run(self.outputs, {"image": x, "proposals": padded[None]})))
            h, w = image.shape[:2]
            if self.kind == "r2snet_anchored":
                dets.append(decode_anchored(padded, out["residual"][0], valid, w, h, cfg.nms_iou, cfg.conf_threshold,
                                            self.decoding, self.operating_threshold))
            else:
                dets.append(refine_outputs(padded, {n: v[0] for n, v in out.items()}, valid, w, h, cfg))
        self._frames_since_trim += len(images)
        if self._frames_since_trim >= TRIM_EVERY_FRAMES:
            self._frames_since_trim = 0
            release_free_memory()
        return dets

    def refine(self, image: np.ndarray, proposals: np.ndarray) -> Detections:
        return self.refine_batch([image], [proposals])[0]

    def detect(self, image: np.ndarray, proposals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Refinement + NMS without the confidence threshold -> (pixel xyxy [n, 4], conf [n], label [n])."""
        d = self.refine_batch([image], [proposals], conf_threshold=0.0)[0]
        return d.boxes, d.scores, d.labels


def load_onnx_refiner(data: bytes, onnx: bytes | None, nms_iou: float = 0.5, threads: int | None = 1) -> Refiner:
    """Adapter safetensors bytes and its ONNX (checked by the caller; None: the version has
    none) -> a torch-free refiner of its kind. ValueError for a malformed adapter,
    OnnxRefinerError when a kind with a network comes without an ONNX, or it does not load."""
    state = numpy_state(data)
    kind = adapter_kind(state)
    if kind == "recalibrated_tasknet":
        return RecalibratedTaskNet.from_state(state, nms_iou=nms_iou)
    if onnx is None:
        raise OnnxRefinerError(f"this {kind} adapter comes without an ONNX (the worker stores one beside each version "
                               "it exports; the robot does not export)")
    try:
        if kind == "r2snet_anchored":
            code = int(_first(state, "anchored.decoding"))
            if not 0 <= code < len(DECODINGS):
                raise ValueError(f"unknown decoding code {code}")
            # the agent's NMS IoU overrides the adapter's, as r2snet.adapters.load_refiner does
            cfg = RefineConfig(k=int(_first(state, "adapter.k")), nms_iou=nms_iou,
                               conf_threshold=_first(state, "anchored.threshold"))
            decoding = DECODINGS[code]
        else:
            cfg = RefineConfig(k=int(_first(state, "adapter.k")) if "adapter.k" in state else RefineConfig.k, nms_iou=nms_iou)
            decoding = "dual"
    except KeyError as e:
        raise ValueError(f"malformed {kind} adapter: lacks {e.args[0]}") from None

    recalibration = carried_recalibration(state)
    del state  # the weights live in the ONNX session from here on (RSS: docs/results.md)
    return OnnxRefiner(onnx, kind, cfg, decoding, threads, recalibration)


def onnx_available() -> bool:
    return importlib.util.find_spec("onnxruntime") is not None


def agent_onnx_refiner(data: bytes, onnx: bytes | None, config) -> Refiner | None:
    """The agent's choice (``AgentConfig.refiner``): the onnxruntime refiner, or None where the
    agent should use torch ("auto" without onnxruntime, without an ONNX for this version, or
    when loading it failed; logged). With "onnx" a failure raises."""
    if config.refiner == "auto" and not onnx_available():
        return None
    try:
        refiner = load_onnx_refiner(data, onnx, config.nms_iou, config.torch_threads)
    except Exception as e:
        if config.refiner == "onnx":
            raise
        log.warning("onnxruntime refiner unavailable (%s); using torch", e)
        return None
    log.info("adapter loaded on onnxruntime (%s)", refiner.kind)
    return refiner
