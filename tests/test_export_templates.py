"""The worker's ONNX exports reuse the graph of an earlier adapter of the same architecture
(r2snet/export.py, ExportTemplates): the file is the adapter's own (its weights, its metadata,
checked against its torch model), and a template that does not reproduce it is traced afresh."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from safetensors.torch import save

from r2snet.adapters import state_from_bytes
from r2snet.anchored import AnchoredHead, head_state
from r2snet.export import TOLERANCE, ExportTemplates, _graphs, example_proposals, export_adapter
from r2snet.image_branch import ClassImageBranch, branch_state
from r2snet.model import load_pretrained
from r2snet.recalibration import Recalibration


def _adapter(seed: int, context: float = 1.3, threshold: float = 0.2, recalibration: Recalibration | None = None) -> bytes:
    """An anchored adapter with its image branch, every weight random (nothing zero, as trained)."""
    torch.manual_seed(seed)
    state = {**head_state(AnchoredHead(), 30, threshold, 0.5), **branch_state(ClassImageBranch(context=context)),
             **{k: v for k, v in (recalibration.to_state() if recalibration else {}).items() if k.startswith("recalibration.")}}
    for v in state.values():
        if v.dtype == torch.float32:
            v.add_(torch.randn_like(v) * 0.3)
    return save(state)


def _residuals(path: str, data: bytes, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(the ONNX file's, the adapter's torch graph's) residual on an input the export's check never saw."""
    session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    (_, _, h, w), = [tuple(i.shape) for i in session.get_inputs() if i.name == "image"]
    image = np.random.default_rng(seed).standard_normal((1, 3, h, w)).astype(np.float32)
    proposals = example_proposals(50, seed)
    _, graph, *_ = _graphs(state_from_bytes(data), None)
    with torch.no_grad():
        (want,) = graph(torch.from_numpy(image), torch.from_numpy(proposals))
    return session.run(["residual"], {"image": image, "proposals": proposals})[0], want.numpy()


def test_the_key_tells_architectures_apart():
    base = load_pretrained(None)  # read once: each graph below is built on a copy of it

    def key(data: bytes) -> tuple:
        state = state_from_bytes(data)
        kind, graph, *_ = _graphs(state, base)
        return ExportTemplates.key(kind, state, graph)

    assert key(_adapter(0)) == key(_adapter(1))  # the weights alone differ
    # nor does what applies after the graph, which differs from robot to robot
    assert key(_adapter(0, threshold=0.2, recalibration=Recalibration(0.6, 0.0, 30, 0.5))) == \
        key(_adapter(1, threshold=0.35, recalibration=Recalibration(0.7, -0.5, 30, 0.5)))
    assert key(_adapter(0)) != key(_adapter(0, context=1.5))  # a setting the trace bakes in
    torch.manual_seed(0)
    no_branch = save(head_state(AnchoredHead(), 30, 0.2, 0.5))
    assert key(no_branch) != key(_adapter(0))


def test_templates_keep_the_newest_few():
    # lazy: the onnx package costs ~1.5 CPU-s to import, which every xdist worker would pay at
    # collection; only the worker that runs a test that needs it pays it here
    import onnx

    templates = ExportTemplates(max_entries=2)
    model = onnx.ModelProto()
    for k in ("a", "b", "c"):
        templates.put((k,), model)
    assert templates.get(("a",)) is None and templates.get(("b",)) is not None and templates.get(("c",)) is not None


def test_a_folder_shares_templates_between_processes(tmp_path):
    """What one worker traced, another (its own ExportTemplates on the same folder) finds; a
    damaged file is no template, and a dropped one is gone for both."""
    import onnx  # lazy: see test_templates_keep_the_newest_few

    model = onnx.ModelProto(producer_name="traced by worker1")
    ExportTemplates(folder=tmp_path).put(("a",), model)
    other = ExportTemplates(folder=tmp_path)
    assert other.get(("a",)).producer_name == "traced by worker1"
    assert other.get(("b",)) is None and ExportTemplates().get(("a",)) is None  # no folder: memory only
    (file,) = tmp_path.glob("template-*.onnx")
    file.write_bytes(b"\xff not a model")
    assert ExportTemplates(folder=tmp_path).get(("a",)) is None
    other.drop(("a",))
    assert not file.exists() and other.get(("a",)) is None


@pytest.mark.slow  # two traces (~15-30 s each on 2 cores) and three checks
@pytest.mark.timeout(900)
def test_a_template_carries_the_new_adapters_weights(tmp_path):
    import onnx  # lazy: see test_templates_keep_the_newest_few

    templates = ExportTemplates()
    first = export_adapter(_adapter(0), tmp_path / "a.onnx", templates=templates)
    second_data = _adapter(1)
    second = export_adapter(second_data, tmp_path / "b.onnx", templates=templates)
    assert not first.from_template and second.from_template and templates.reused == 1
    assert second.max_abs_diff["residual"] <= TOLERANCE
    got, want = _residuals(second.path, second_data)
    np.testing.assert_allclose(got, want, atol=TOLERANCE)
    assert np.abs(got - _residuals(first.path, second_data)[0]).max() > 0.1  # not the first adapter's
    meta = {p.key: p.value for p in onnx.load(second.path).metadata_props}
    assert meta["door_fleet.adapter_sha256"] == second.adapter_sha256 != first.adapter_sha256
    # a template that does not reproduce the adapter (a tensor the copy cannot reach) is traced afresh
    (key,) = templates._graphs
    broken = templates.get(key)
    next(i for i in broken.graph.initializer if i.name == "branch.out.weight").name = "unreachable"
    templates.put(key, broken)
    third = export_adapter(_adapter(2), tmp_path / "c.onnx", templates=templates)
    assert not third.from_template and third.max_abs_diff["residual"] <= TOLERANCE
    assert Path(third.path).is_file()
