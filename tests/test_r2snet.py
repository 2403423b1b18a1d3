"""R2SNet model, masks, targets, refinement output and weights round trip (fast)."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from r2snet import packed_conv
from r2snet.model import (
    R2SNet,
    R2SNetConfig,
    box_grid_corners,
    box_masks,
    fuse_for_inference,
    load_weights,
    masked_pool,
    model_from_adapter_state,
    parameter_summary,
    preprocess,
    save_weights,
)
from r2snet.packed_conv import PackedConv2d, prepack_convolutions
from r2snet.refine import (
    Detections,
    R2SNetRefiner,
    RefineConfig,
    decode_heads,
    native_bfloat16,
    pad_proposals,
    refine_outputs,
    resolve_precision,
    tasknet_baseline,
)


@pytest.fixture(scope="module")
def model() -> R2SNet:
    torch.manual_seed(0)
    # small input keeps the tests fast; the parameter count does not depend on it
    return R2SNet(R2SNetConfig(image_size=(96, 128))).eval()


def test_parameter_count(model):
    s = parameter_summary(model)
    print("R2SNet parameters:", s)
    # reference: about 8.36 M in all, about 1.44 M in the MLPs and heads, the rest BFNet
    assert 8.2e6 < s["total"] < 8.5e6
    assert 1.40e6 < s["mlps_and_heads"] < 1.48e6
    assert 6.85e6 < s["bfnet"] < 6.95e6


def test_shapes(model):
    x = torch.randn(2, 3, 96, 128)
    p = torch.rand(2, 13, 7)
    with torch.no_grad():
        feats = model.bfnet(x)
        out = model(x, p)
    assert feats.shape == (2, 8, 32, 32) and (feats >= 0).all()
    assert out["relabel"].shape == (2, 13, 3)
    assert out["rescore"].shape == (2, 13, 10)
    assert out["suppress"].shape == (2, 13, 2)
    assert model.bfnet.segment_logits(feats).shape == (2, 32, 32)


def test_permutation_equivariance(model):
    """PointNet property: permuting the proposals permutes the outputs."""
    f = torch.rand(1, 8, 32, 32)
    p = torch.rand(1, 20, 7)
    perm = torch.randperm(20)
    with torch.no_grad():
        a = model.forward_features(f, p)
        b = model.forward_features(f, p[:, perm])
    for name in a:
        torch.testing.assert_close(a[name][:, perm], b[name], atol=1e-5, rtol=1e-4)


def _naive_mask(box, grid=32):
    cx, cy, w, h = [float(v) for v in box]
    x0 = min(max(round((cx - w / 2) * grid), 0), grid)
    y0 = min(max(round((cy - h / 2) * grid), 0), grid)
    x1 = min(max(round((cx + w / 2) * grid), 0), grid)
    y1 = min(max(round((cy + h / 2) * grid), 0), grid)
    x0, y0 = min(x0, grid - 1), min(y0, grid - 1)
    x1, y1 = max(x1, x0 + 1), max(y1, y0 + 1)
    m = np.zeros((grid, grid), np.float32)
    for row in range(grid):
        for col in range(grid):
            if x0 <= col < x1 and y0 <= row < y1:
                m[row, col] = 1
    return m


def test_masks_match_naive_loop():
    rng = np.random.default_rng(0)
    boxes = np.concatenate([
        rng.uniform(0, 1, (40, 4)) * [1, 1, 0.6, 0.6],
        [[0.5, 0.5, 0.001, 0.001], [0.0, 0.0, 0.1, 0.1], [1.0, 1.0, 0.2, 0.2], [0.5, 0.5, 2.0, 2.0]],
    ]).astype(np.float32)
    # torch.round is half-to-even, Python round too: identical on .5 ties
    masks = box_masks(torch.from_numpy(boxes)[None])[0].numpy()
    for i, b in enumerate(boxes):
        np.testing.assert_array_equal(masks[i], _naive_mask(b), err_msg=f"box {i}: {b}")
        assert masks[i].sum() >= 1


def test_mask_alignment_rows_are_y():
    """A wide, short box in the top-left covers many columns (x) and few rows (y)."""
    box = torch.tensor([[[0.25, 0.0625, 0.5, 0.125]]])  # x 0..0.5, y 0..0.125
    m = box_masks(box)[0, 0]
    assert m[:4, :16].all() and m.sum() == 4 * 16
    feats = torch.zeros(1, 8, 32, 32)
    feats[0, :, 0:4, 0:16] = 1.0  # IF[row=y, col=x]
    assert torch.allclose(masked_pool(feats, m[None, None], "mean"), torch.ones(1, 1, 8))
    assert torch.allclose(masked_pool(feats, m[None, None], "max"), torch.ones(1, 1, 8))
    corners = box_grid_corners(box)[0, 0].tolist()
    assert corners == [0, 0, 16, 4]


def test_masked_pool_max_vs_mean():
    feats = torch.zeros(1, 1, 32, 32)
    feats[0, 0, 0, 0] = 4.0
    m = torch.zeros(1, 1, 32, 32)
    m[0, 0, :2, :2] = 1
    assert masked_pool(feats, m, "mean").item() == pytest.approx(1.0)
    assert masked_pool(feats, m, "max").item() == pytest.approx(4.0)


def test_pooling_config_changes_descriptors():
    torch.manual_seed(0)
    a = R2SNet(R2SNetConfig(pooling="mean")).eval()
    b = R2SNet(R2SNetConfig(pooling="max")).eval()
    b.load_state_dict(a.state_dict())
    f = torch.rand(1, 8, 32, 32)
    p = torch.tensor([[[0.5, 0.5, 0.5, 0.5, 0.9, 0.8, 0.1]]])
    assert not torch.allclose(a.image_descriptors(f, p), b.image_descriptors(f, p))
    with pytest.raises(ValueError):
        R2SNetConfig(pooling="median")


def test_weights_round_trip(tmp_path, model):
    path = tmp_path / "r2s.safetensors"
    save_weights(model, path, {"seed": 3})
    loaded = load_weights(path)
    assert loaded.config == model.config
    x = torch.randn(1, 3, 96, 128)
    p = torch.rand(1, 5, 7)
    with torch.no_grad():
        a, b = model(x, p), loaded(x, p)
    for name in a:
        torch.testing.assert_close(a[name], b[name])
    (tmp_path / "bad.safetensors").write_bytes(b"not a file")
    with pytest.raises(ValueError, match="not a safetensors file"):
        load_weights(tmp_path / "bad.safetensors")
    with pytest.raises(FileNotFoundError):
        load_weights(tmp_path / "missing.safetensors")


def test_adapter_state_uses_base_bfnet(model):
    """An adapter holding only the MLPs and heads takes BFNet from the base model."""
    state = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("bfnet.")}
    state["relabel_head.linears.0.bias"] += 1.0
    state["adapter.k"] = torch.tensor([50])
    rebuilt, settings = model_from_adapter_state(state, model)
    assert settings == {"k": 50.0}
    torch.testing.assert_close(rebuilt.bfnet.stem[0].weight, model.bfnet.stem[0].weight)
    assert not torch.equal(rebuilt.relabel_head.linears[0].bias, model.relabel_head.linears[0].bias)
    with pytest.raises(ValueError):
        model_from_adapter_state({"nonsense.weight": torch.zeros(2)}, model)


# ------------------------------------------------------------------------- refinement
def _logits(labels, bins, sup):
    k = len(labels)
    rel = np.full((k, 3), -5.0, np.float32)
    rel[np.arange(k), labels] = 5.0
    res = np.full((k, 10), -5.0, np.float32)
    res[np.arange(k), bins] = 5.0
    s = np.full((k, 2), -5.0, np.float32)
    s[np.arange(k), sup] = 5.0
    return {"relabel": rel, "rescore": res, "suppress": s}


def test_refinement_rules():
    # four proposals: two overlapping (NMS keeps the higher new score), one relabelled to
    # background, one suppressed, in a 100 x 100 image
    props = np.array([
        [0.30, 0.50, 0.20, 0.60, 0.90, 0.9, 0.1],
        [0.31, 0.50, 0.20, 0.60, 0.80, 0.2, 0.8],
        [0.80, 0.50, 0.10, 0.40, 0.70, 0.5, 0.5],
        [0.60, 0.20, 0.10, 0.20, 0.60, 0.5, 0.5],
    ], np.float32)
    out = _logits(labels=[1, 2, 0, 2], bins=[6, 8, 9, 9], sup=[1, 1, 1, 0])
    d = refine_outputs(props, out, np.ones(4, bool), 100, 100, RefineConfig(k=4))
    assert isinstance(d, Detections) and len(d) == 1
    assert d.labels.tolist() == [1]  # relabelled "open" (head class 2 -> label 1)
    assert d.scores.tolist() == pytest.approx([0.8])
    np.testing.assert_allclose(d.boxes[0], [21, 20, 41, 80], atol=1e-4)
    # threshold: bin 4 (0.4) is dropped at rho_c = 0.5, kept at 0.38
    out2 = _logits(labels=[1, 1, 1, 1], bins=[4, 4, 4, 4], sup=[1, 1, 1, 1])
    assert len(refine_outputs(props, out2, np.ones(4, bool), 100, 100, RefineConfig(k=4))) == 0
    assert len(refine_outputs(props, out2, np.ones(4, bool), 100, 100, RefineConfig(k=4, conf_threshold=0.38))) == 3
    # padded rows never come out
    assert len(refine_outputs(props, out2, np.zeros(4, bool), 100, 100, RefineConfig(k=4, conf_threshold=0.0))) == 0
    # ablation: without relabel / rescore the TaskNet's label and confidence are kept
    labels, conf = decode_heads(props, out, RefineConfig(k=4, heads=("suppress",)))
    assert labels.tolist() == [0, 1, 0, -1] and conf.tolist() == pytest.approx(props[:, 4].tolist())
    # expected-value confidence is continuous
    _, conf = decode_heads(props, out, RefineConfig(k=4, confidence="expected"))
    assert conf[0] == pytest.approx(0.6, abs=1e-3)
    # soft decoding drops nothing: background / suppressed boxes just rank low
    labels, conf = decode_heads(props, out, RefineConfig(k=4, confidence="soft"))
    assert (labels >= 0).all() and labels[1] == 1
    assert conf[3] < 0.01 and conf[2] < 0.01 and conf[1] > 0.7
    assert len(refine_outputs(props, out, np.ones(4, bool), 100, 100, RefineConfig(k=4, conf_threshold=0.0, confidence="soft"))) == 3


def test_tasknet_baseline_and_padding():
    # rows [cx, cy, w, h, conf, p_closed, p_open]: one box at conf 0.70 and 0.95, the same box
    # shifted a little at 0.90, another box apart at 0.80
    box, shifted, apart = [0.5, 0.5, 0.2, 0.2], [0.51, 0.5, 0.2, 0.2], [0.1, 0.1, 0.1, 0.1]
    props = np.array([box + [0.70, 0.1, 0.9], box + [0.95, 0.9, 0.1], shifted + [0.90, 0.1, 0.9],
                      apart + [0.80, 0.1, 0.9]], np.float32)
    d = tasknet_baseline(props, 200, 100, k=2)
    assert d.scores.tolist() == pytest.approx([0.95])  # top-2 = 0.95, 0.90; NMS removes 0.90
    assert d.labels.tolist() == [0]
    d = tasknet_baseline(props, 200, 100, k=4)  # 0.70 overlaps 0.95 (and is < 0.75)
    assert d.scores.tolist() == pytest.approx([0.95, 0.80])
    padded, valid = pad_proposals(props, 6)
    assert padded.shape == (6, 7) and valid.tolist() == [True] * 4 + [False] * 2
    assert padded[0, 4] == pytest.approx(0.95)
    empty, valid = pad_proposals(np.zeros((0, 7), np.float32), 3)
    assert empty.shape == (3, 7) and not valid.any()
    with pytest.raises(ValueError):
        pad_proposals(np.zeros((3, 6)), 3)
    with pytest.raises(ValueError):
        pad_proposals(np.full((2, 7), np.nan), 3)


def test_refiner_end_to_end(model):
    img = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    props = np.random.default_rng(1).uniform(0.1, 0.5, (50, 7)).astype(np.float32)
    r = R2SNetRefiner(model, RefineConfig(k=30, conf_threshold=0.0))
    d = r.refine(img, props)
    assert d.boxes.shape[1] == 4 and d.boxes.dtype == np.float32 and d.labels.dtype == np.int64
    assert set(d.labels.tolist()) <= {0, 1} and (np.diff(d.scores) <= 1e-6).all()
    boxes, scores, labels = r.detect(img, props)
    assert len(boxes) == len(scores) == len(labels)
    x = preprocess([img, img[:120, :160]], model.config)
    assert x.shape == (2, 3, 96, 128)
    assert math.isfinite(float(x.mean()))


def test_fused_inference_model_matches(model):
    m = copy_with_random_bn(model)
    fused = fuse_for_inference(m)
    assert not any(isinstance(x, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)) for x in fused.modules())
    x, p = torch.randn(2, 3, 96, 128), torch.rand(2, 20, 7)
    with torch.no_grad():
        a, b = m(x, p), fused(x, p)
    for name in a:
        torch.testing.assert_close(a[name], b[name], atol=1e-5, rtol=1e-4)


def copy_with_random_bn(model):
    m = copy.deepcopy(model).eval()
    g = torch.Generator().manual_seed(0)
    for mod in m.modules():
        if isinstance(mod, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            n = mod.num_features
            mod.running_mean.copy_(torch.rand(n, generator=g) * 0.4 - 0.2)
            mod.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            mod.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
    return m


def test_refiner_bfloat16_close_to_float32(model):
    """precision bfloat16 runs BFNet in bfloat16 on the refiner's own copy: the caller's model
    stays float32, the image features move by bfloat16 rounding only, and the heads see them
    in float32."""
    m = copy_with_random_bn(model)
    img = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    props = np.random.default_rng(1).uniform(0.1, 0.5, (50, 7)).astype(np.float32)
    r32 = R2SNetRefiner(m, RefineConfig(k=30, conf_threshold=0.0))
    r16 = R2SNetRefiner(m, RefineConfig(k=30, conf_threshold=0.0, precision="bfloat16"))
    assert all(p.dtype == torch.float32 for p in m.parameters())
    assert r16.model.bfnet.stem[0].weight.dtype == torch.bfloat16
    x = preprocess([img], m.config).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        f32 = r32.model.bfnet(x)
        f16 = r16.model.bfnet(x.to(torch.bfloat16)).float()
    scale = float(f32.abs().max())
    assert scale > 0 and float((f32 - f16).abs().max()) <= 0.05 * scale
    d = r16.refine(img, props)
    assert d.scores.dtype == np.float32 and set(d.labels.tolist()) <= {0, 1}
    assert resolve_precision("auto") == ("bfloat16" if native_bfloat16() else "float32")
    with pytest.raises(ValueError, match="precision"):
        RefineConfig(precision="fp8")
    with pytest.raises(ValueError, match="fuse"):
        R2SNetRefiner(m, RefineConfig(precision="bfloat16"), fuse=False)


@pytest.mark.skipif(not __import__("r2snet.packed_conv").packed_conv.packing_available(), reason="torch built without oneDNN")
def test_prepacked_convolutions_match_plain_ones(model):
    """The R2SNetRefiner's BFNet with every convolution prepacked (and the ReLU after a conv inside
    a Sequential fused into it) gives the plain fused BFNet's features, for the packed batch
    size and another one; the caller's model keeps its plain layers."""
    plain = fuse_for_inference(copy_with_random_bn(model))
    plain.bfnet.to(memory_format=torch.channels_last)
    packed = copy.deepcopy(plain)
    h, w = model.config.image_size
    x = torch.randn(2, 3, h, w).contiguous(memory_format=torch.channels_last)
    n = prepack_convolutions(packed.bfnet, x[:1])
    n_conv = sum(isinstance(m, torch.nn.Conv2d) for m in plain.bfnet.modules()) - 1  # seg_head is not run
    assert n == n_conv and sum(isinstance(m, PackedConv2d) for m in packed.bfnet.modules()) == n
    assert any(m.attr == "relu" for m in packed.bfnet.modules() if isinstance(m, PackedConv2d))
    assert not any(isinstance(m, torch.nn.ReLU) for m in packed.bfnet.stem)  # fused into the stem conv
    with torch.inference_mode():
        for batch in (x[:1], x):
            torch.testing.assert_close(packed.bfnet(batch), plain.bfnet(batch), atol=1e-4, rtol=1e-4)
    r = R2SNetRefiner(model, RefineConfig(k=30))
    assert r.packed_layers == n_conv
    assert not any(isinstance(m, PackedConv2d) for m in model.modules())


@pytest.mark.skipif(not __import__("r2snet.packed_conv").packed_conv.packing_available(), reason="torch built without oneDNN")
def test_a_layer_geometry_is_checked_once_and_a_failed_one_stays_plain(monkeypatch):
    conv = torch.nn.Conv2d(8, 16, 3, padding=1).eval()
    shape = (1, 8, 6, 6)
    monkeypatch.setattr(packed_conv, "_CHECKED", {})
    runs = []
    monkeypatch.setattr(torch.nn.Conv2d, "_conv_forward", lambda self, x, w, b: runs.append(1) or
                        torch.nn.functional.conv2d(x, w, b, self.stride, self.padding, self.dilation, self.groups))
    assert isinstance(packed_conv._checked(conv, shape, False, 1e-2), PackedConv2d) and len(runs) == 1
    other = torch.nn.Conv2d(8, 16, 3, padding=1).eval()  # other weights, same geometry: not run again
    layer = packed_conv._checked(other, shape, False, 1e-2)
    assert isinstance(layer, PackedConv2d) and len(runs) == 1
    x = torch.randn(shape).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        torch.testing.assert_close(layer(x), torch.nn.functional.conv2d(x, other.weight, other.bias, padding=1),
                                   atol=1e-4, rtol=1e-4)
    # a geometry whose packed output differed keeps its plain layer from then on, unchecked
    packed_conv._CHECKED.clear()
    monkeypatch.setattr(PackedConv2d, "forward", lambda self, x: torch.zeros(1))
    assert packed_conv._checked(conv, shape, True, 1e-2) is None and len(runs) == 2
    assert packed_conv._checked(other, shape, True, 1e-2) is None and len(runs) == 2
