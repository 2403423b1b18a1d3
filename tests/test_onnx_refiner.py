"""ONNX on the robot (docs/onnx.md): export checked against torch, the onnxruntime refiner gives
the torch refiner's detections, and its import chain never loads torch."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import pytest
import torch
from early_commands import early_result
from safetensors.torch import save

from fleet.cli.main import main
from fleet.sim.environment import load_environment
from fleet.sim.render import render_frame
from perception_common.runtime import child_processes
from r2snet.adapters import state_from_bytes
from r2snet.anchored import AnchoredHead, AnchoredRefiner, head_state
from r2snet.export import MAX_K, TOLERANCE, ExportError, ExportReport, example_proposals, export_adapter
from r2snet.preprocess import preprocess_array
from r2snet.recalibrated import RecalibratedTaskNet
from r2snet.recalibration import Recalibration
from r2snet.refine import R2SNetRefiner, RefineConfig, pad_proposals
from robot_agent.agent_config import AgentConfig
from robot_agent.onnx_refiner import OnnxRefiner, OnnxRefinerError, load_onnx_refiner

PRETRAINED = Path(__file__).resolve().parent.parent / "weights" / "r2snet_pretrained.safetensors"


def _frame():
    """A simulated frame and TaskNet-like proposals around its doors (plus clutter) [100, 7]."""
    s = render_frame(load_environment("house1"), 100_000)
    h, w = s.image.shape[:2]
    rows = []
    rng = np.random.default_rng(0)
    for (x0, y0, x1, y1), label in zip(s.boxes, s.labels):
        for j in range(10):
            j_xy = rng.normal(0, 0.01, 4)
            cx, cy, bw, bh = (x0 + x1) / 2 / w + j_xy[0], (y0 + y1) / 2 / h + j_xy[1], (x1 - x0) / w, (y1 - y0) / h
            p_open = 0.8 if label == 1 else 0.15
            rows.append([cx, cy, bw * (1 + j_xy[2]), bh * (1 + j_xy[3]), 0.95 - 0.05 * j, (1 - p_open) * 0.98, p_open * 0.98])
    clutter = example_proposals(100, seed=5)[0]
    p = np.concatenate([np.asarray(rows, np.float32), clutter])[:100]
    return s.image, np.clip(p, 0.0, 1.0).astype(np.float32)


def _plain_export_argv(out_dir: Path) -> list[str]:
    return [sys.executable, "-m", "fleet", "r2snet", "export", str(PRETRAINED), "--out", str(out_dir / "plain.onnx")]


# the export takes ~30 CPU-s of one core: conftest starts it when collection ends, beside the
# rest of the suite
EARLY_COMMANDS = {"plain_onnx_export": _plain_export_argv}


@pytest.fixture(scope="module")
def plain_export():
    """The pre-trained R2SNet as a (full) r2snet adapter, exported once for this module with
    `fleet r2snet export` (its report, with the largest differences to torch, on stdout), started
    early (tests/early_commands.py)."""
    returncode, stdout, stderr, out_dir = early_result("plain_onnx_export", _plain_export_argv)
    assert returncode == 0, stderr[-2000:]
    d = json.loads(stdout)
    assert Path(d["path"]) == out_dir / "plain.onnx"
    report = ExportReport(**{**d, "outputs": tuple(d["outputs"]), "checked_k": tuple(d["checked_k"])})
    return PRETRAINED.read_bytes(), report


def _same_detections(a, b, atol=1e-3):
    (ba, sa, la), (bb, sb, lb) = a, b
    assert len(sa) == len(sb) and len(sa) > 0
    np.testing.assert_allclose(ba, bb, atol=atol)
    np.testing.assert_allclose(sa, sb, atol=atol)
    np.testing.assert_array_equal(la, lb)


@pytest.mark.integration  # the pre-trained R2SNet's ONNX export (~30 CPU-s, one for the module)
def test_export_matches_torch_and_names_itself(plain_export):
    data, report = plain_export
    assert report.kind == "r2snet" and report.outputs == ("relabel", "rescore", "suppress")
    assert set(report.max_abs_diff) == set(report.outputs) and max(report.max_abs_diff.values()) <= TOLERANCE
    assert 1 in report.checked_k and 100 in report.checked_k  # dynamic k
    # read as the robot reads it (onnxruntime; the onnx package is only the exporter's)
    meta = ort.InferenceSession(report.path, providers=["CPUExecutionProvider"]).get_modelmeta().custom_metadata_map
    assert meta["door_fleet.kind"] == "r2snet" and meta["door_fleet.adapter_sha256"] == report.adapter_sha256
    assert not list(Path(report.path).parent.glob("*.tmp*"))  # nothing half-written left beside it


@pytest.mark.integration  # the pre-trained R2SNet's ONNX export (~30 CPU-s, one for the module)
def test_onnx_refiner_gives_the_torch_detections(plain_export, tmp_path):
    data, report = plain_export
    image, proposals = _frame()
    got = load_onnx_refiner(data, Path(report.path).read_bytes()).detect(image, proposals)
    want = R2SNetRefiner.from_bytes(data, precision="float32").detect(image, proposals)
    _same_detections(got, want)


@pytest.mark.integration  # the pre-trained R2SNet's ONNX export (~30 CPU-s, one for the module)
def test_onnx_path_never_imports_torch(plain_export, tmp_path):
    """The agent's import chain, its default refiner choice ("auto") and a refinement on
    onnxruntime, in a fresh interpreter."""
    data, report = plain_export
    (tmp_path / "adapter.safetensors").write_bytes(data)
    image, proposals = _frame()
    np.savez(tmp_path / "frame.npz", image=image, proposals=proposals)
    code = f"""
import sys, numpy as np
import robot_agent.agent, robot_agent.sources, robot_agent.rmw_zenoh, robot_agent.ros2_messages
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.sources import FrameSource
agent = Agent(AgentConfig(robot_id="r1", cache_dir={str(tmp_path / 'cache')!r}), None, FrameSource(), tasknet=object())
r = agent.adapters.load_refiner(open({str(tmp_path / 'adapter.safetensors')!r}, "rb").read(), open({report.path!r}, "rb").read())
assert type(r).__name__ == "OnnxRefiner", type(r)
f = np.load({str(tmp_path / 'frame.npz')!r})
boxes, scores, labels = r.detect(f["image"], f["proposals"])
print(len(scores), "torch" in sys.modules)
"""
    res = child_processes.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    n, torch_loaded = res.stdout.split()
    assert int(n) > 0 and torch_loaded == "False"


@pytest.mark.slow  # a second full export (~15-30 s on 2 cores)
def test_anchored_export_and_refiner(tmp_path):
    torch.manual_seed(0)
    head = AnchoredHead()
    torch.nn.init.normal_(head.out.weight, std=0.3)  # a trained-looking residual (an untrained one is 0)
    torch.nn.init.normal_(head.out.bias, std=0.3)

    state = head_state(head.eval(), 30, 0.2, 0.5)
    state.update({k: v for k, v in Recalibration(0.4, 0.5).to_state().items() if k.startswith("recalibration.")})
    data = save(state)
    report = export_adapter(data, tmp_path / "onnx" / "anchored.onnx")
    assert report.kind == "r2snet_anchored" and report.outputs == ("residual",)
    assert report.max_abs_diff["residual"] <= TOLERANCE
    image, proposals = _frame()
    onnx_refiner = load_onnx_refiner(data, Path(report.path).read_bytes())
    got = onnx_refiner.detect(image, proposals)
    want = AnchoredRefiner.from_state(state_from_bytes(data), precision="float32", nms_iou=0.5).detect(image, proposals)
    _same_detections(got, want)
    # the adapter's own operating point and the robot's recalibration travel to the robot
    assert onnx_refiner.operating_threshold == pytest.approx(0.2)
    assert onnx_refiner.recalibration.class_bias == 0.5


def test_recalibrated_kind_needs_no_network(tmp_path):
    data = save(Recalibration(0.6, 0.25, 30, 0.5).to_state())
    report = export_adapter(data, tmp_path / "r.onnx")
    assert report.path.endswith("r.json") and report.kind == "recalibrated_tasknet"
    assert json.loads(Path(report.path).read_text())["class_bias"] == 0.25
    refiner = load_onnx_refiner(data, None)  # nothing exported, nothing needed
    assert isinstance(refiner, RecalibratedTaskNet)


def test_bad_adapters_get_clear_errors(tmp_path, capsys):
    with pytest.raises(ValueError, match="not a safetensors adapter"):
        export_adapter(b"garbage", tmp_path / "x.onnx")
    with pytest.raises(ValueError, match="not a safetensors adapter"):
        load_onnx_refiner(b"garbage", None)
    # `fleet r2snet export` on it, in this process (a process of its own cost ~3 CPU-s, torch
    # imported again, to print one line): an uncaught exception would fail the test here
    (tmp_path / "bad.safetensors").write_bytes(b"garbage")
    capsys.readouterr()
    returncode = main(["r2snet", "export", str(tmp_path / "bad.safetensors"), "--out", str(tmp_path / "x.onnx")])
    stderr = capsys.readouterr().err
    assert returncode == 2 and "not a safetensors adapter" in stderr and "Traceback" not in stderr
    assert not (tmp_path / "x.onnx").exists()
    with pytest.raises(ValueError, match="refiner must be one of"):
        AgentConfig(robot_id="r1", refiner="tensorrt")
    assert issubclass(ExportError, ValueError)


def _strangers_inputs(session, frame: np.ndarray, rows: np.ndarray) -> dict[str, np.ndarray]:
    """The graph's inputs as docs/onnx.md ("The metadata", "The inputs, exactly") describes
    them, written from that page alone: OpenCV, numpy, the file's metadata."""
    import cv2

    meta = session.get_modelmeta().custom_metadata_map
    h, w = json.loads(meta["door_fleet.image_size"])
    k = json.loads(meta["door_fleet.settings"])["k"]
    img = frame if frame.shape[:2] == (h, w) else cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
    x = img[:, :, ::-1].astype(np.float32) / np.float32(255)
    x = (x - np.array([0.485, 0.456, 0.406], np.float32)) / np.array([0.229, 0.224, 0.225], np.float32)
    top = rows[np.argsort(-rows[:, 4], kind="stable")][:k]
    pad = np.repeat(top[-1:] if len(top) else np.zeros((1, 7), np.float32), k - len(top), axis=0)
    return {"image": np.ascontiguousarray(x.transpose(2, 0, 1)[None]),
            "proposals": np.concatenate([top, pad]).astype(np.float32)[None]}


@pytest.mark.integration  # the pre-trained R2SNet's ONNX export (~30 CPU-s, one for the module)
def test_a_strangers_preprocessing_from_the_doc_feeds_the_graph_as_the_refiner_does(plain_export, tmp_path):
    data, report = plain_export
    refiner = load_onnx_refiner(data, Path(report.path).read_bytes())
    image, proposals = _frame()
    frame = cv2.resize(image, (400, 300), interpolation=cv2.INTER_LINEAR)  # not the model's size: the resize counts
    session = ort.InferenceSession(report.path, providers=["CPUExecutionProvider"])
    theirs = _strangers_inputs(session, frame, proposals[:20])  # fewer rows than k: the padding counts
    ours = {"image": preprocess_array([frame], refiner.image_size),
            "proposals": pad_proposals(proposals[:20], refiner.config.k)[0][None]}
    np.testing.assert_allclose(theirs["image"], ours["image"], atol=1e-6)
    np.testing.assert_array_equal(theirs["proposals"], ours["proposals"])
    for a, b in zip(session.run(refiner.outputs, theirs), refiner.session.run(refiner.outputs, ours)):
        np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.integration  # the pre-trained R2SNet's ONNX export (~30 CPU-s, one for the module)
def test_the_loader_enforces_the_k_range(plain_export):
    _data, report = plain_export
    with pytest.raises(OnnxRefinerError, match=f"k = {MAX_K + 1} outside the ONNX graph's range 1..{MAX_K}"):
        OnnxRefiner(report.path, "r2snet", RefineConfig(k=MAX_K + 1))  # the graph itself would run it
    with pytest.raises(ValueError, match="k must be >= 1"):
        RefineConfig(k=0)
    assert OnnxRefiner(report.path, "r2snet", RefineConfig(k=MAX_K)).config.k == MAX_K
