"""Adapters as ONNX, for the robot's onnxruntime refiner (robot_agent/onnx_refiner.py): no
torch on the robot's frame path.

What each adapter kind becomes (``export_adapter``):

| kind | file | graph |
|---|---|---|
| ``r2snet`` | ``.onnx`` | BFNet + descriptor nets + the three heads: ``image`` [1, 3, h, w], ``proposals`` [1, k, 7] -> ``relabel`` [1, k, 3], ``rescore`` [1, k, 10], ``suppress`` [1, k, 2] |
| ``r2snet_anchored`` | ``.onnx`` | BFNet + descriptor nets + heads of the pre-trained base, then the residual head (and, when the adapter has one, the image branch: proposal crops of ``image`` cut in the graph with ``GridSample``, r2snet/image_branch.py): same inputs -> ``residual`` [1, k, 2] |
| ``recalibrated_tasknet`` | ``.json`` | no network: its settings (threshold, class bias, k, NMS IoU) |

``image`` is the preprocessed frame (r2snet/preprocess.py: resize, RGB, ImageNet
normalisation), ``proposals`` the padded top-k TaskNet rows; k is a dynamic axis (1..MAX_K).
Decoding (argmax / NMS / threshold) stays in numpy (r2snet/refine.py, r2snet/anchored_decode.py),
as on the torch path. Every export is checked against the torch model at several k before the
file is written; the largest absolute difference per output is in the report.

The ONNX file's metadata (``metadata_props``) names the kind, the adapter's sha256, its k and
the decoding settings, so a file found on disk says what it is.

``python -m r2snet.export ADAPTER OUT`` is what the agent runs in a child process (so the
agent process itself never imports torch); ``fleet r2snet export`` is the same for people.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from r2snet.adapter_kinds import adapter_kind
from r2snet.adapters import state_from_bytes
from r2snet.recalibration import Recalibration

__all__ = ["MAX_K", "CHECK_K", "TOLERANCE", "R2SNET_OUTPUTS", "ANCHORED_OUTPUTS", "ONNX_INPUTS", "ExportError",
           "ExportReport", "ExportTemplates", "example_proposals", "export_adapter", "main"]

MAX_K = 4096  # upper bound of the dynamic k axis
CHECK_K = (1, 30, 100)  # k values the export is checked at against torch
TOLERANCE = 1e-3  # largest absolute difference of any output logit accepted
R2SNET_OUTPUTS = ("relabel", "rescore", "suppress")
ANCHORED_OUTPUTS = ("residual",)
ONNX_INPUTS = ("image", "proposals")


log = logging.getLogger("r2snet.export")


class ExportError(ValueError):
    """The adapter cannot be exported, or the ONNX graph does not reproduce the torch model."""


@dataclass
class ExportReport:
    kind: str
    path: str
    adapter_sha256: str
    outputs: tuple[str, ...] = ()
    max_abs_diff: dict[str, float] = field(default_factory=dict)  # per output, over CHECK_K
    checked_k: tuple[int, ...] = ()
    seconds: float = 0.0
    settings: dict = field(default_factory=dict)
    from_template: bool = False  # the graph of an earlier export with this adapter's weights (ExportTemplates)


def example_proposals(k: int, seed: int = 0) -> np.ndarray:
    """Plausible TaskNet rows float32 [1, k, 7]: boxes inside the image, conf in (0, 1),
    class scores that sum to at most 1."""
    rng = np.random.default_rng(seed)
    p = np.empty((1, k, 7), np.float32)
    p[..., 0:2] = rng.uniform(0.1, 0.9, (1, k, 2))
    p[..., 2:4] = rng.uniform(0.05, 0.5, (1, k, 2))
    p[..., 4] = rng.uniform(0.01, 0.99, (1, k))
    closed = rng.uniform(0.0, 1.0, (1, k))
    p[..., 5], p[..., 6] = closed * 0.98, (1 - closed) * 0.98
    return p


def _graphs(state: dict, base):
    """(kind, torch module (image, proposals) -> tuple of outputs, output names, image (h, w),
    settings for the metadata) of an adapter state dict."""
    import torch


    kind = adapter_kind(state)
    if kind == "r2snet":
        from r2snet.model import model_from_adapter_state

        model, settings = model_from_adapter_state(state, base)

        class R2SNetGraph(torch.nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.model = model

            def forward(self, image, proposals):
                out = self.model(image, proposals)
                return tuple(out[name] for name in R2SNET_OUTPUTS)

        return kind, R2SNetGraph().eval(), R2SNET_OUTPUTS, model.config.image_size, {"k": int(settings.get("k", 30))}
    if kind == "r2snet_anchored":
        from r2snet.anchored import anchored_residual, head_from_state
        from r2snet.image_branch import branch_from_state
        from r2snet.model import load_pretrained

        head, settings = head_from_state(state)
        model = load_pretrained(base).eval()

        class AnchoredGraph(torch.nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.model, self.head, self.branch = model, head, branch_from_state(state)

            def forward(self, image, proposals):
                return (anchored_residual(self.model, self.head, self.branch, image, self.model.bfnet(image), proposals),)

        return kind, AnchoredGraph().eval(), ANCHORED_OUTPUTS, model.config.image_size, settings
    raise ExportError(f"adapter kind {kind!r} has no network to export")


def _recalibration_json(state: dict, out: Path, sha: str) -> ExportReport:
    r = Recalibration.from_state(state)
    path = out.with_suffix(".json")
    settings = asdict(r)
    _write_atomic(path, json.dumps({"kind": "recalibrated_tasknet", "adapter_sha256": sha, **settings}, indent=1).encode())
    return ExportReport("recalibrated_tasknet", str(path), sha, settings=settings)


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


# Settings tensors no graph reads: an anchored adapter's threshold, NMS IoU and decoding apply after
# the graph (numpy, r2snet/anchored_decode.py), and the recalibration is the robot's other
# detector. Every robot's differ, so a key holding them would never match another adapter's.
_AFTER_THE_GRAPH = ("anchored.threshold", "anchored.nms_iou", "anchored.decoding")


def _baked_in(name: str) -> bool:
    return name not in _AFTER_THE_GRAPH and not name.startswith("recalibration.")


class ExportTemplates:
    """Exported graphs by architecture, for adapters that differ from one exported before only in
    their weights.

    Why: torch.onnx's (dynamo) export costs about 15 CPU-s, and a worker's anchored adapters
    share their graph (the pre-trained base, the head, the image branch): only the head's and
    the branch's weights change from job to job. The first adapter of an architecture is
    traced unoptimised (every module tensor stays an initializer under its own name) and kept;
    a later one gets a copy of that graph with its tensors put in; each file is then optimised
    as torch.onnx would (``_optimised``). The check against torch at ``check_k`` still decides:
    a copy that does not reproduce its torch model is exported afresh.

    ``folder``: templates are also kept there, one file each, so the other processes using the
    folder (a machine's workers) reuse a graph one of them traced."""

    def __init__(self, max_entries: int = 4, folder: str | Path | None = None):
        self.max_entries = max_entries
        self._graphs: dict[tuple, bytes] = {}  # architecture -> serialised ModelProto, no metadata
        self.reused = 0  # exports that came from a template (tests, reports)
        self.folder = Path(folder) if folder else None

    def _file(self, key: tuple) -> Path:
        import torch

        digest = hashlib.sha256(repr((torch.__version__, key)).encode()).hexdigest()[:32]
        return self.folder / f"template-{digest}.onnx"  # type: ignore[operator]

    @staticmethod
    def key(kind: str, state: dict, graph) -> tuple:
        """What a graph's structure depends on: the kind, every module tensor's name, shape and
        dtype, and the adapter's settings tensors (int64 / float64: k, channels, crop size,
        context), which the trace bakes in as constants; not those applied after the graph
        (threshold, NMS IoU, decoding, the recalibration), which differ from robot to robot."""
        settings = tuple(sorted((k, tuple(v.reshape(-1).tolist())) for k, v in state.items()
                                if str(v.dtype) in ("torch.int64", "torch.float64") and _baked_in(k)))
        shapes = tuple((k, tuple(v.shape), str(v.dtype)) for k, v in graph.state_dict().items())
        return kind, settings, shapes

    def get(self, key: tuple):
        """A fresh copy of the template graph for ``key``, or None."""
        import onnx

        blob = self._graphs.get(key)
        if blob is not None:
            return onnx.ModelProto.FromString(blob)
        if self.folder is None:
            return None
        try:
            return onnx.ModelProto.FromString(self._file(key).read_bytes())
        except Exception:  # none there, or a damaged file: traced afresh, and put back
            return None

    def put(self, key: tuple, model) -> None:
        if key not in self._graphs and len(self._graphs) >= self.max_entries:
            self._graphs.pop(next(iter(self._graphs)))
        self._graphs[key] = model.SerializeToString()
        if self.folder is not None:
            _write_atomic(self._file(key), self._graphs[key])

    def drop(self, key: tuple) -> None:
        self._graphs.pop(key, None)
        if self.folder is not None:
            self._file(key).unlink(missing_ok=True)


def _trace(graph, image, outputs: tuple[str, ...], tmp: Path):
    """torch.onnx's export of ``graph`` (dynamic k, unoptimised: see ExportTemplates) -> ModelProto."""
    import onnx
    import torch

    k_dim = torch.export.Dim("k", min=1, max=MAX_K)
    torch.onnx.export(graph, (image, torch.from_numpy(example_proposals(30))), str(tmp), input_names=list(ONNX_INPUTS),
                      output_names=list(outputs), dynamic_shapes={"image": None, "proposals": {1: k_dim}},
                      dynamo=True, external_data=False, verbose=False, optimize=False)
    return onnx.load(str(tmp))


def _optimised(model):
    """The graph optimisation torch.onnx's export does by default (onnxscript's optimizer: constant
    folding, transposed weights, no CastLike nodes left for onnxruntime to warn about), done here so
    a template keeps its tensors' names (ExportTemplates)."""
    from onnxscript import optimizer

    return optimizer.optimize(model)


def _with_weights(model, graph):
    """``model`` (a template) with every initializer named after a tensor of ``graph`` set to
    that tensor; ExportError if one does not fit (then the template is not this graph's)."""
    from onnx import numpy_helper

    tensors = graph.state_dict()
    for init in model.graph.initializer:
        if init.name in tensors:
            value = tensors[init.name].detach().cpu().numpy()
            if tuple(init.dims) != value.shape:
                raise ExportError(f"template initializer {init.name}: shape {tuple(init.dims)} != {value.shape}")
            init.CopyFrom(numpy_helper.from_array(value, init.name))
    return model


def _write_checked(model, tmp: Path, meta: dict, graph, image, outputs: tuple[str, ...], check_k: tuple[int, ...],
                   threads: int) -> dict[str, float]:
    """``model`` optimised, with ``meta`` in its metadata, written to ``tmp`` -> its largest
    differences to the torch ``graph`` (``_max_abs_diff``)."""
    import onnx

    model = _optimised(model)
    for name, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = name, value
    onnx.save(model, str(tmp))
    return _max_abs_diff(tmp, graph, image, outputs, check_k, threads)


def _max_abs_diff(path: Path, graph, image, outputs: tuple[str, ...], check_k: tuple[int, ...],
                  threads: int) -> dict[str, float]:
    """The ONNX file at ``path`` against the torch ``graph`` at every k of ``check_k``: the largest
    absolute difference per output (ExportError on a shape mismatch)."""
    import onnxruntime as ort
    import torch

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    worst = {name: 0.0 for name in outputs}
    for k in check_k:
        p = example_proposals(k, seed=k)
        with torch.no_grad():
            want = graph(image, torch.from_numpy(p))
        got = session.run(list(outputs), {"image": image.numpy(), "proposals": p})
        for name, a, b in zip(outputs, got, want):
            if a.shape != tuple(b.shape):
                raise ExportError(f"{name}: ONNX shape {a.shape} != torch {tuple(b.shape)} at k={k}")
            worst[name] = max(worst[name], float(np.abs(a - b.numpy()).max()))
    return worst


def export_adapter(data: bytes, out: str | Path, base=None, check_k: tuple[int, ...] = CHECK_K,
                   tolerance: float = TOLERANCE, threads: int = 1,
                   templates: ExportTemplates | None = None) -> ExportReport:
    """Adapter safetensors bytes -> ``out`` (.onnx; a .json beside it for the recalibrated kind).
    ``base``: the pre-trained R2SNet (model or path; None: the default weights) for kinds that
    need it; ``templates``: graphs exported before, reused when only the weights differ
    (ExportTemplates). Raises ExportError if the graph differs from torch by more than ``tolerance``."""
    t0 = time.monotonic()
    out = Path(out)
    sha = hashlib.sha256(bytes(data)).hexdigest()
    state = state_from_bytes(data)
    if adapter_kind(state) == "recalibrated_tasknet":
        return _recalibration_json(state, out, sha)
    # lazy: loads torch (and, below, onnx and onnxruntime), which importing this module, a
    # malformed adapter and the kind without a network do not need
    import torch

    kind, graph, outputs, (h, w), settings = _graphs(state, base)
    image = torch.from_numpy(np.random.default_rng(1).standard_normal((1, 3, h, w)).astype(np.float32))
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    out.parent.mkdir(parents=True, exist_ok=True)
    key = None if templates is None else ExportTemplates.key(kind, state, graph)
    meta = {"door_fleet.kind": kind, "door_fleet.adapter_sha256": sha, "door_fleet.image_size": json.dumps([h, w]),
            "door_fleet.settings": json.dumps(settings)}
    try:
        template = None if templates is None else templates.get(key)
        worst, from_template = None, template is not None
        if template is not None:
            try:
                worst = _write_checked(_with_weights(template, graph), tmp, meta, graph, image, outputs, check_k, threads)
            except Exception as e:  # a stale template of any kind: the trace below decides
                worst = None
                log.info("ONNX template not usable for adapter %s (%s): tracing it", sha[:12], e)
            if worst is None or not all(d <= tolerance for d in worst.values()):
                templates.drop(key)  # type: ignore[union-attr]
                worst, from_template = None, False
        if worst is None:
            model = _trace(graph, image, outputs, tmp)
            if templates is not None:
                templates.put(key, model)
            worst = _write_checked(model, tmp, meta, graph, image, outputs, check_k, threads)
        bad = {n: d for n, d in worst.items() if not d <= tolerance}
        if bad:
            raise ExportError(f"ONNX differs from torch by more than {tolerance}: {bad}")
        if from_template:
            templates.reused += 1  # type: ignore[union-attr]
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
        tmp.with_name(tmp.name + ".data").unlink(missing_ok=True)  # in case an exporter wrote weights apart
    return ExportReport(kind, str(out), sha, tuple(outputs), worst, tuple(check_k), round(time.monotonic() - t0, 2), settings,
                        from_template)


def main(argv: list[str] | None = None) -> int:
    """``python -m r2snet.export ADAPTER OUT [--pretrained PATH]``: prints the report as JSON."""
    ap = argparse.ArgumentParser(prog="python -m r2snet.export", description=__doc__.split("\n")[0])
    ap.add_argument("adapter", help="adapter file (.safetensors)")
    ap.add_argument("out", help="ONNX file to write (a recalibrated TaskNet adapter writes .json)")
    ap.add_argument("--pretrained", default=None, help="pre-trained R2SNet weights (default: the package's)")
    ap.add_argument("--threads", type=int, default=1, help="torch / onnxruntime threads for the check")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(max(1, args.threads))
    try:
        report = export_adapter(Path(args.adapter).read_bytes(), args.out, args.pretrained, threads=args.threads)
    except (OSError, ValueError) as e:  # ExportError is a ValueError; so are malformed adapters
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(asdict(report), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
