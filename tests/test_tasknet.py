"""The built-in TaskNet: anchors, model shapes, the proposal format, weights round trip,
calibration maths and a tiny training run on synthetic samples (all fast, CPU)."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from cloud_tasknet.anchors import AnchorGenerator, anchor_shapes, box_iou, decode, encode, grid_anchors
from cloud_tasknet.inference import ProposalModel
from cloud_tasknet.model import TaskNet, TaskNetConfig, count_parameters
from cloud_tasknet.torchvision_backend import TorchvisionProposalModel, detections_to_rows
from cloud_tasknet.training import (
    TaskNetTrainConfig,
    assign_targets,
    augment,
    evaluate_loss,
    expected_calibration_error,
    fit_platt,
    prepare_samples,
    train_tasknet,
)
from cloud_tasknet.weights import WeightsError, load_tasknet, save_tasknet
from fleet.cli.main import main
from perception_common.samples import Sample

# a small, fast variant for the tests (same code paths as the default)
TINY = dict(input_width=128, input_height=96, stem_channels=(8, 16), stage_channels=(16, 24, 32), stage_blocks=(1, 1, 1),
            fpn_channels=16, anchor_sizes=(12.0, 24.0, 48.0))


def synthetic_samples(n: int, seed: int = 0, size=(160, 120)) -> list[Sample]:
    """Noisy grey frames with 0-2 tall rectangles: dark = closed, bright with a light inside = open."""
    rng = np.random.default_rng(seed)
    w, h = size
    out = []
    for i in range(n):
        img = np.clip(rng.normal(120, 12, (h, w, 3)), 0, 255).astype(np.uint8)
        boxes, labels = [], []
        for j in range(int(rng.integers(0, 3))):
            bw, bh = int(rng.integers(12, 30)), int(rng.integers(40, 90))
            x0 = int(rng.integers(0, w - bw)) if j == 0 else min(w - bw, int(boxes[0][2]) + 5 if boxes else 0)
            y0 = int(rng.integers(0, h - bh))
            if boxes and x0 < boxes[0][2]:
                continue
            lab = int(rng.integers(0, 2))
            img[y0:y0 + bh, x0:x0 + bw] = (40, 30, 30) if lab == 0 else (230, 230, 210)
            boxes.append([x0, y0, x0 + bw, y0 + bh])
            labels.append(lab)
        out.append(Sample(img, np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labels, np.int64), f"syn{i}"))
    return out


# --------------------------------------------------------------------------- anchors
def test_anchor_shapes_are_tall_and_keep_area():
    sh = anchor_shapes(16.0, (1.0, 2.0), (2.0, 4.0, 8.0))
    assert sh.shape == (6, 2)
    ratios = (sh[:, 1] / sh[:, 0]).tolist()
    assert ratios == pytest.approx([2, 4, 8, 2, 4, 8], rel=1e-5)
    areas = (sh[:, 0] * sh[:, 1]).tolist()
    assert areas[:3] == pytest.approx([256] * 3) and areas[3:] == pytest.approx([1024] * 3)


def test_grid_anchor_layout_row_col_anchor():
    sh = anchor_shapes(8.0, (1.0,), (2.0, 4.0))
    a = grid_anchors(2, 3, 8, sh)
    assert a.shape == (2 * 3 * 2, 4)
    centres = (a[:, :2] + a[:, 2:]) / 2
    # index (row 1, col 2, anchor 1) = (1 * 3 + 2) * 2 + 1
    assert centres[11].tolist() == pytest.approx([2.5 * 8, 1.5 * 8])
    gen = AnchorGenerator((8.0, 16.0), (8, 16), (1.0,), (2.0, 4.0))
    assert gen([(2, 3), (1, 2)]).shape == ((6 + 2) * 2, 4)


def test_box_coding_round_trip():
    anchors = torch.tensor([[0.0, 0, 10, 20], [5, 5, 25, 85]])
    boxes = torch.tensor([[1.0, 2, 12, 18], [0, 0, 30, 100]])
    assert decode(anchors, encode(anchors, boxes)).numpy() == pytest.approx(boxes.numpy(), abs=1e-4)
    assert box_iou(boxes, boxes).diagonal().tolist() == pytest.approx([1.0, 1.0])


def test_assign_targets_marks_positives_ignores_and_difficult():
    anchors = torch.tensor([[0.0, 0, 10, 30], [0, 0, 10, 20], [50, 0, 60, 30], [100, 0, 110, 30], [200, 0, 210, 30]])
    gt = torch.tensor([[0.0, 0, 10, 30], [50, 0, 60, 24], [100, 0, 110, 30]])
    labels = torch.tensor([1, 0, 0])
    diff = torch.tensor([False, False, True])
    cls_t, box_t = assign_targets(anchors, gt, labels, diff, 0.5, 0.4)
    # anchor 0: exact open door -> 2; anchor 1: IoU 0.67 with it -> 2; anchor 2: IoU 0.8 closed -> 1;
    # anchor 3: on a difficult door -> ignored; anchor 4: background
    assert cls_t.tolist() == [2, 2, 1, -1, 0]
    assert box_t[0].abs().max() < 1e-5


def test_every_door_claims_an_anchor_even_thin_ones():
    anchors = grid_anchors(4, 8, 8, anchor_shapes(16.0, (1.0,), (2.0,)))
    gt = torch.tensor([[13.0, 2, 15, 30]])  # 2 px wide: no anchor reaches IoU 0.5
    cls_t, _ = assign_targets(anchors, gt, torch.tensor([0]), torch.tensor([False]), 0.5, 0.4)
    assert (cls_t == 1).sum() >= 1


# ----------------------------------------------------------------------------- model
def test_default_model_shapes_and_size():
    m = TaskNet()
    cfg = m.config
    assert 0.5e6 < count_parameters(m) < 3e6  # a few MB of float32 weights
    logits, deltas, anchors = m(torch.rand(2, 3, cfg.input_height, cfg.input_width) * 255)
    n = sum(math.ceil(cfg.input_height / s) * math.ceil(cfg.input_width / s) for s in cfg.strides) * cfg.num_anchors
    assert logits.shape == (2, n, 3) and deltas.shape == (2, n, 4) and anchors.shape == (n, 4)
    assert n == 6048  # 256 x 192 input, 6 anchors per cell


def test_scores_calibration_map():
    m = TaskNet(TaskNetConfig(**TINY))
    z = torch.tensor([[2.0, 1.0, 0.0], [0.0, 3.0, -1.0]])
    sc = m.scores(z)
    p = torch.softmax(z, -1)
    assert sc[:, 0].tolist() == pytest.approx((1 - p[:, 0]).tolist(), abs=1e-6)  # identity calibration
    assert sc[:, 1:].sum(-1).tolist() == pytest.approx(sc[:, 0].tolist(), abs=1e-6)
    m.calib_scale.fill_(0.5)
    m.calib_bias.fill_(-1.0)
    door = torch.logsumexp(z[:, 1:], -1) - z[:, 0]
    assert m.scores(z)[:, 0].tolist() == pytest.approx(torch.sigmoid(0.5 * door - 1).tolist(), abs=1e-6)


# -------------------------------------------------------------------------- proposals
def test_proposals_format_sorting_and_normalisation():
    torch.manual_seed(0)
    pm = ProposalModel(TaskNet(TaskNetConfig(**TINY)), top_k=50, batch_size=2)
    images = [s.image for s in synthetic_samples(3, size=(160, 120))] + [np.zeros((60, 200, 3), np.uint8)]
    props = pm.propose(images)
    assert len(props) == 4
    for p in props:
        assert p.dtype == np.float32 and p.shape == (50, 7)
        assert np.all(np.diff(p[:, 4]) <= 1e-7), "sorted by conf descending"
        assert np.all((p[:, :2] >= 0) & (p[:, :2] <= 1)) and np.all((p[:, 2:4] >= 0) & (p[:, 2:4] <= 1))
        assert np.all((p[:, 4] > 0) & (p[:, 4] < 1))
        assert p[:, 5] + p[:, 6] == pytest.approx(p[:, 4], abs=1e-5)
    top = pm.propose_topk(images[:1], 7)
    assert top[0].shape == (7, 7) and top[0] == pytest.approx(props[0][:7], abs=1e-5)
    # batching does not change the result
    single = ProposalModel(pm.model, top_k=50, batch_size=1).propose(images)
    assert all(np.allclose(a, b, atol=1e-4) for a, b in zip(props, single))


def test_proposals_reject_bad_images():
    pm = ProposalModel(TaskNet(TaskNetConfig(**TINY)))
    with pytest.raises(ValueError, match="uint8"):
        pm.propose([np.zeros((40, 40, 3), np.float32)])
    with pytest.raises(ValueError, match="too small"):
        pm.propose([np.zeros((4, 40, 3), np.uint8)])


# ----------------------------------------------------------------------------- weights
def test_weights_round_trip(tmp_path):
    torch.manual_seed(1)
    m = TaskNet(TaskNetConfig(**TINY))
    m.calib_scale.fill_(0.7)
    path, meta_path = save_tasknet(m, tmp_path / "t.safetensors", {"command": "test", "seed": 5, "metrics": {"map": 1.0}})
    meta = json.loads(meta_path.read_text())
    assert meta["seed"] == 5 and meta["model_config"]["input_width"] == 128 and meta["model_version"]
    m2, meta2 = load_tasknet(path)
    for k, v in m.state_dict().items():
        assert torch.equal(v, m2.state_dict()[k]), k
    img = synthetic_samples(1)[0].image
    a = ProposalModel(m).propose([img])[0]
    b = ProposalModel.from_weights(path).propose([img])[0]
    assert np.allclose(a, b, atol=1e-6)
    assert ProposalModel.from_weights(path).model_version == meta["model_version"]
    # the weights file alone (no JSON) still loads: the config is in the safetensors header
    meta_path.unlink()
    load_tasknet(path)


def test_weights_errors(tmp_path):
    with pytest.raises(WeightsError, match="no such"):
        load_tasknet(tmp_path / "missing.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 64)
    with pytest.raises(WeightsError, match="safetensors"):
        load_tasknet(bad)
    m = TaskNet(TaskNetConfig(**TINY))
    path, meta_path = save_tasknet(m, tmp_path / "m.safetensors")
    meta = json.loads(meta_path.read_text())
    meta["model_config"]["fpn_channels"] = 32  # does not fit the tensors
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(WeightsError, match="do not fit"):
        load_tasknet(path)


# ------------------------------------------------------------------------ calibration
def test_platt_fit_recovers_known_parameters():
    rng = np.random.default_rng(0)
    logit = rng.normal(0, 3, 20000)
    y = (rng.uniform(size=logit.size) < 1 / (1 + np.exp(-(0.5 * logit - 1.0)))).astype(float)
    a, b = fit_platt(logit, y)
    assert a == pytest.approx(0.5, abs=0.05) and b == pytest.approx(-1.0, abs=0.08)
    conf = 1 / (1 + np.exp(-(a * logit + b)))
    assert expected_calibration_error(conf, y) < 0.02
    assert expected_calibration_error(1 / (1 + np.exp(-logit)), y) > 0.1


# ---------------------------------------------------------------------------- training
def test_augment_flips_boxes_with_the_image():
    img = np.zeros((1, 20, 40, 3), np.uint8)
    img[0, :, :10] = 255
    box = [torch.tensor([[0.0, 0, 10, 20]])]
    g = torch.Generator().manual_seed(0)
    x, b = augment(torch.from_numpy(img), box, g, flip_prob=1.0, strength=0.0)
    assert x.shape == (1, 3, 20, 40)
    assert b[0].tolist() == [[30.0, 0.0, 40.0, 20.0]]
    assert x[0, :, :, 30:].min() == 255 and x[0, :, :, :30].max() == 0


@pytest.mark.integration  # two TaskNet trainings (~8 CPU-s)
def test_tiny_training_lowers_the_loss():
    samples = synthetic_samples(24, seed=2)
    cfg = TaskNetTrainConfig(max_steps=30, batch_size=8, lr=3e-3, warmup_steps=5, threads=1, seed=0, model=TINY, ema_decay=0.5,
                             photometric=0.0)
    torch.manual_seed(cfg.seed)
    before = evaluate_loss(TaskNet(TaskNetConfig(**TINY)), samples, cfg)
    model = train_tasknet(samples, cfg, show_bar=False)
    after = evaluate_loss(model, samples, cfg)
    assert model.train_info["steps"] == 30
    # The same run at lr 0 lowers the loss too (measured 48.1 -> 9.8: the BatchNorm running
    # statistics settle in train mode), so the untrained loss is no reference: the optimiser
    # must beat the lr-0 run (measured 5.6 against 9.8)
    torch.manual_seed(cfg.seed)
    frozen = evaluate_loss(train_tasknet(samples, dataclasses.replace(cfg, lr=0.0), show_bar=False), samples, cfg)
    assert after < 0.8 * frozen < 0.8 * before, (before, frozen, after)


@pytest.mark.integration  # two real trainings of the TaskNet
def test_training_can_continue_from_saved_weights(tmp_path):
    torch.manual_seed(3)
    start = TaskNet(TaskNetConfig(**TINY))
    path, _ = save_tasknet(start, tmp_path / "stage1.safetensors", {"command": "test"})
    samples = synthetic_samples(8, seed=4)
    # lr 0: the second stage must begin exactly at the saved weights (not at a fresh init)
    cfg = TaskNetTrainConfig(max_steps=2, batch_size=4, lr=0.0, threads=1, seed=9, init_weights=str(path), photometric=0.0)
    model = train_tasknet(samples, cfg, show_bar=False)
    trained = dict(model.named_parameters())  # (BatchNorm statistics do move in train mode)
    for k, v in start.named_parameters():
        assert torch.allclose(v, trained[k], atol=1e-6), k
    # with a learning rate it moves away from them
    moved = train_tasknet(samples, TaskNetTrainConfig(**{**cfg.__dict__, "lr": 3e-3, "max_steps": 5, "ema_decay": 0.0}), show_bar=False)
    assert any(not torch.allclose(v, moved.state_dict()[k]) for k, v in start.state_dict().items() if v.is_floating_point())
    with pytest.raises(ValueError, match="architecture"):
        train_tasknet(samples, TaskNetTrainConfig(max_steps=1, init_weights=str(path), model=TINY), show_bar=False)


def test_prepare_samples_rescales_boxes():
    s = Sample(np.zeros((120, 160, 3), np.uint8), [[16, 12, 32, 60]], [1])
    d = prepare_samples([s], 80, 60)
    assert d.images.shape == (1, 60, 80, 3)
    assert d.boxes[0].tolist() == [[8.0, 6.0, 16.0, 30.0]]
    with pytest.raises(ValueError):
        prepare_samples([], 80, 60)


# ------------------------------------------------------------------ torchvision backend
def test_torchvision_rows_conversion():
    boxes = np.array([[0, 0, 10, 20], [10, 10, 30, 50]], np.float32)
    rows = detections_to_rows(boxes, np.array([0.2, 0.9], np.float32), np.array([1, 2]), 100, 50, k=300)
    assert rows.shape == (2, 7) and rows[0, 4] == pytest.approx(0.9)
    assert rows[0, :4].tolist() == pytest.approx([0.2, 0.6, 0.2, 0.8])
    assert rows[0, 5:].tolist() == pytest.approx([0.0, 0.9]) and rows[1, 5:].tolist() == pytest.approx([0.2, 0.0])


@pytest.mark.torchvision
def test_torchvision_backend_raw_proposals(tmp_path):
    pytest.importorskip("torchvision")
    torch.manual_seed(0)
    ref = TorchvisionProposalModel(None, min_size=240, max_size=320)
    assert ref.model.roi_heads.nms_thresh == 1.0 and ref.model.roi_heads.score_thresh == 0.0
    assert ref.model.roi_heads.detections_per_img >= 300
    path = tmp_path / "frcnn.safetensors"
    save_file({k: v.contiguous() for k, v in ref.model.state_dict().items()}, str(path))
    pm = TorchvisionProposalModel(path, min_size=240, max_size=320, top_k=300)
    props = pm.propose([synthetic_samples(1, size=(320, 240))[0].image])
    p = props[0]
    assert p.dtype == np.float32 and p.shape[1] == 7 and 0 < len(p) <= 300
    assert np.all(np.diff(p[:, 4]) <= 1e-7)
    assert np.all((p[:, :4] >= 0) & (p[:, :4] <= 1 + 1e-6))


# ------------------------------------------------------------------------------- CLI
def test_cli_reports_bad_input_with_exit_codes(tmp_path, capsys):
    assert main(["tasknet", "eval", "--weights", str(tmp_path / "none.safetensors"), "--envs", "general"]) == 3
    assert "no such weights file" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"not_a_setting": 1}')
    assert main(["tasknet", "train", "--config", str(bad)]) == 2
    assert "not_a_setting" in capsys.readouterr().err
    assert main(["tasknet", "train", "--segments", "no_such_house"]) == 2
