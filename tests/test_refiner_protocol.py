"""Every refiner kind, torch and onnxruntime, is a ``r2snet.refiner_protocol.Refiner``, built
complete: the recalibration its adapter file carries is set by its constructor (or
``from_state``), never attached afterwards."""
from __future__ import annotations

import inspect
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save

from r2snet.adapter_kinds import KIND_NAMES
from r2snet.adapters import load_refiner
from r2snet.anchored import AnchoredHead, AnchoredRefiner, head_state
from r2snet.recalibrated import RecalibratedTaskNet
from r2snet.recalibration import Recalibration
from r2snet.refine import Detections, R2SNetRefiner, RefineConfig
from r2snet.refiner_protocol import Refiner
from robot_agent.onnx_refiner import OnnxRefiner, load_onnx_refiner

try:
    from test_onnx_refiner import PRETRAINED, _frame, _plain_export_argv, plain_export
except ImportError:  # tests/ imported as a package
    from tests.test_onnx_refiner import PRETRAINED, _frame, _plain_export_argv, plain_export  # noqa: F401

# the same export as tests/test_onnx_refiner.py: early_commands runs it once for both modules
EARLY_COMMANDS = {"plain_onnx_export": _plain_export_argv}

CARRIED = Recalibration(threshold=0.4, class_bias=0.5, k=30, nms_iou=0.5)


def _carrying(state: dict) -> dict:
    """``state`` carrying the robot's recalibration, as adaptation writes an adapter."""
    return {**state, **{k: v for k, v in CARRIED.to_state().items() if k.startswith("recalibration.")},
            "adapter.k": torch.tensor([30], dtype=torch.int64)}


def _anchored_state() -> dict:
    torch.manual_seed(0)
    head = AnchoredHead()
    torch.nn.init.normal_(head.out.weight, std=0.3)
    return _carrying(head_state(head.eval(), 30, 0.2, 0.5))


def _assert_is_a_refiner(refiner) -> None:
    assert isinstance(refiner, Refiner)
    for name in ("refine", "refine_batch", "detect"):  # the same parameters as the protocol's
        want = inspect.signature(getattr(Refiner, name)).parameters
        got = inspect.signature(getattr(type(refiner), name)).parameters
        assert [(p.name, p.default) for p in got.values()] == [(p.name, p.default) for p in want.values()], name
    assert refiner.kind in KIND_NAMES.values()
    assert refiner.operating_threshold is None or isinstance(refiner.operating_threshold, float)
    image, proposals = _frame()
    one = refiner.refine(image, proposals)
    batch = refiner.refine_batch([image, image], [proposals, proposals], conf_threshold=0.0)
    boxes, scores, labels = refiner.detect(image, proposals)
    assert isinstance(one, Detections) and len(batch) == 2 and all(isinstance(d, Detections) for d in batch)
    assert boxes.shape == (len(scores), 4) and len(labels) == len(scores) == len(batch[0]) > 0
    with pytest.raises(ValueError):
        refiner.refine_batch([image], [proposals, proposals])


def test_r2snet_refiner_is_a_refiner_with_its_recalibration():
    state = _carrying(load_file(str(PRETRAINED)))
    refiner = R2SNetRefiner.from_state(state, precision="float32")
    _assert_is_a_refiner(refiner)
    assert refiner.kind == "r2snet" and refiner.recalibration == CARRIED
    assert R2SNetRefiner.from_state(load_file(str(PRETRAINED))).recalibration is None  # none carried
    assert load_refiner(save(state)).recalibration == CARRIED


def test_anchored_refiner_is_a_refiner_with_its_recalibration():
    state = _anchored_state()
    refiner = AnchoredRefiner.from_state(state, PRETRAINED, precision="float32")
    _assert_is_a_refiner(refiner)
    assert refiner.kind == "r2snet_anchored" and refiner.operating_threshold == pytest.approx(0.2)
    assert refiner.recalibration == CARRIED
    assert load_refiner(save(state), PRETRAINED).recalibration == CARRIED


def test_recalibrated_tasknet_is_a_refiner_whose_recalibration_is_its_own():
    state = Recalibration(0.6, 0.25, 30, 0.5).to_state()
    refiner = RecalibratedTaskNet.from_state(state, nms_iou=0.4)
    _assert_is_a_refiner(refiner)
    assert refiner.recalibration == Recalibration(0.6, 0.25, 30, 0.4)  # the override included
    assert refiner.operating_threshold == pytest.approx(0.6)
    assert load_refiner(save(state), nms_iou=0.4).recalibration == refiner.recalibration


@pytest.mark.integration  # tests/test_onnx_refiner.py's ONNX export (~30 CPU-s)
def test_onnx_refiner_is_a_refiner_with_its_recalibration(plain_export, tmp_path):
    data, report = plain_export
    carrying = save(_carrying(load_file(str(PRETRAINED))))  # same network, so the same ONNX graph
    refiner = load_onnx_refiner(carrying, Path(report.path).read_bytes())
    assert isinstance(refiner, OnnxRefiner)
    _assert_is_a_refiner(refiner)
    assert refiner.kind == "r2snet" and refiner.recalibration == CARRIED
    assert OnnxRefiner(report.path, "r2snet", RefineConfig()).recalibration is None
    assert OnnxRefiner(report.path, "r2snet", RefineConfig(), recalibration=CARRIED).recalibration == CARRIED


def test_a_fake_without_recalibration_is_no_refiner():
    class NoRecalibration:  # what the protocol check must catch
        kind, operating_threshold = "r2snet", None

        def refine(self, image, proposals): ...
        def refine_batch(self, images, proposals, conf_threshold=None): ...
        def detect(self, image, proposals): ...

    assert not isinstance(NoRecalibration(), Refiner)
