"""The anchored adapter's image branch (r2snet/image_branch.py): its crops, an untrained branch
adds nothing, its tensors round-trip through safetensors (an adapter older than the door output
too), it trains on door proposals (the door output on the keepers), and its ONNX export matches
torch on a real frame."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load, save

from fleet.sim.environment import load_environment
from fleet.sim.render import render_frame
from perception_common.samples import Sample
from r2snet.adapters import load_refiner, state_from_bytes
from r2snet.anchored import N_FEATURES, AnchoredData, AnchoredHead, AnchoredRefiner, anchored_residual, head_state
from r2snet.export import TOLERANCE, example_proposals, export_adapter
from r2snet.image_branch import ClassImageBranch, branch_from_state, branch_state, load_branch_prior, proposal_crops
from r2snet.image_branch_training import ImageBranchTrainConfig, build_branch_data, fit_branch, train_branch
from robot_agent.onnx_refiner import load_onnx_refiner


def _trained_looking(module: torch.nn.Module, std: float = 0.3, door: bool = False) -> torch.nn.Module:
    """An untrained last layer is 0: give it weights, as training would (with ``door``, the
    image branch's door output too)."""
    torch.manual_seed(1)
    for layer in (module.out, module.door_out) if door else (module.out,):
        torch.nn.init.normal_(layer.weight, std=std)
        torch.nn.init.normal_(layer.bias, std=std)
    return module.eval()


def _frame():
    """A simulated frame and TaskNet-like proposals around its doors (plus clutter) [60, 7]."""
    s = render_frame(load_environment("house1"), 100_000)
    h, w = s.image.shape[:2]
    rows = []
    for (x0, y0, x1, y1), label in zip(s.boxes, s.labels):
        for j in range(5):
            p_open = 0.7 if label == 1 else 0.2
            rows.append([(x0 + x1) / 2 / w + 0.01 * j, (y0 + y1) / 2 / h, (x1 - x0) / w, (y1 - y0) / h, 0.9 - 0.1 * j,
                         (1 - p_open) * 0.98, p_open * 0.98])
    p = np.concatenate([np.asarray(rows, np.float32).reshape(-1, 7), example_proposals(60, seed=3)[0]])[:60]
    return s.image, np.clip(p, 0.0, 1.0).astype(np.float32)


def test_crops_cut_the_enlarged_box():
    # a horizontal ramp image: a crop's columns sample the ramp where the enlarged box lies
    w = 160
    ramp = torch.arange(w, dtype=torch.float32).expand(1, 3, 120, w).contiguous()
    p = torch.tensor([[[0.5, 0.5, 0.25, 0.5, 0.9, 0.5, 0.4]]])
    crop = proposal_crops(ramp, p, (8, 4), context=1.0)  # [1, 1, 3, 8, 4]
    assert crop.shape == (1, 1, 3, 8, 4)
    # the box spans x in [60, 100) px: 4 cells of 10 px, centres at 65, 75, 85, 95 (minus the half pixel)
    np.testing.assert_allclose(crop[0, 0, 0, 0].numpy(), [64.5, 74.5, 84.5, 94.5], atol=1e-3)
    wide = proposal_crops(ramp, p, (8, 4), context=1.3)
    assert wide[0, 0, 0, 0, 0] < crop[0, 0, 0, 0, 0] and wide[0, 0, 0, 0, -1] > crop[0, 0, 0, 0, -1]  # the ring
    # outside the image: zeros (the normalised mean colour)
    out = proposal_crops(ramp, torch.tensor([[[1.2, 0.5, 0.1, 0.1, 0.9, 0.5, 0.4]]]), (8, 4))
    assert float(out.abs().max()) == 0.0
    # the mirrored box on the mirrored image is the mirrored crop
    img = torch.randn(2, 3, 120, 160)
    q = torch.rand(2, 5, 7) * torch.tensor([1, 1, 0.4, 0.4, 1, 1, 1])
    m = q.clone()
    m[..., 0] = 1 - m[..., 0]
    torch.testing.assert_close(proposal_crops(img.flip(-1), m), proposal_crops(img, q).flip(-1), atol=1e-4, rtol=0)


def test_untrained_branch_reproduces_the_anchored_detections():
    """A zero last layer adds nothing: the adapter with an untrained branch gives the anchored
    adapter's detections (bit for bit), with a trained-looking head; and a trained branch changes
    the class only (the same boxes, ranked by P(door) in the single-label decoding)."""
    image, proposals = _frame()
    head = _trained_looking(AnchoredHead())
    for decoding in ("argmax", "dual"):
        state = head_state(head, 30, 0.2, 0.5, decoding)
        plain = load_refiner(state)
        untrained = load_refiner({**state, **branch_state(ClassImageBranch())})
        assert untrained.branch is not None and plain.branch is None
        a, b = plain.detect(image, proposals), untrained.detect(image, proposals)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    state = head_state(head, 30, 0.2, 0.5, "argmax")
    trained = load_refiner({**state, **branch_state(_trained_looking(ClassImageBranch(), 3.0))})
    (pb, ps, pl), (tb, ts, tl) = load_refiner(state).detect(image, proposals), trained.detect(image, proposals)
    np.testing.assert_array_equal(pb, tb)
    np.testing.assert_array_equal(ps, ts)
    assert (pl != tl).any()
    # with a trained door output, P(door) moves too
    rescored = load_refiner({**state, **branch_state(_trained_looking(ClassImageBranch(), 3.0, door=True))})
    assert not np.array_equal(np.sort(rescored.detect(image, proposals)[1]), np.sort(ps))


def test_an_adapter_file_older_than_the_door_output_loads_class_only():
    """Adapters written before the branch had a door output have no ``door_out`` tensors: they
    load with it at zero, and give the detections they gave (the class residual alone)."""
    image, proposals = _frame()
    state = {**head_state(_trained_looking(AnchoredHead()), 30, 0.2, 0.5), **branch_state(_trained_looking(ClassImageBranch(), 3.0))}
    old = {k: v for k, v in state.items() if not k.startswith("anchored.image.door_out.")}
    assert len(old) == len(state) - 2
    branch = branch_from_state(old)
    assert float(branch.door_out.weight.detach().abs().sum() + branch.door_out.bias.detach().abs().sum()) == 0.0
    for x, y in zip(load_refiner(old).detect(image, proposals), load_refiner(state).detect(image, proposals)):
        np.testing.assert_array_equal(x, y)
    crops, meta = torch.randn(5, 3, 48, 24), torch.randn(5, 6)
    with torch.no_grad():
        pair = branch.pair(crops, meta)
        assert float(pair[:, 0].abs().max()) == 0.0 and torch.equal(pair[:, 1], branch(crops, meta))


def test_branch_state_round_trips_through_safetensors():
    branch = _trained_looking(ClassImageBranch((8, 16, 16), 24, crop_hw=(32, 16), context=1.5))
    branch.mean.copy_(torch.arange(6.0))
    state = {**head_state(AnchoredHead(), 30, 0.2, 0.5), **branch_state(branch)}
    back = state_from_bytes(save(state))
    got = branch_from_state(back)
    assert got.crop_hw == (32, 16) and got.context == 1.5 and got.hidden.out_features == 24
    for (name, want), have in zip(branch.state_dict().items(), got.state_dict().values()):
        torch.testing.assert_close(have, want, rtol=0, atol=0, msg=name)
    refiner = AnchoredRefiner.from_state(back)
    assert refiner.branch is not None and refiner.kind == "r2snet_anchored"
    assert branch_from_state(head_state(AnchoredHead(), 30, 0.2, 0.5)) is None  # the plain anchored kind
    bad = dict(back)
    del bad["anchored.image.out.weight"]
    with pytest.raises(ValueError, match="malformed image branch"):
        load_refiner(bad)
    bad = dict(back)
    bad["anchored.image.out.bias"] = torch.tensor([float("nan")])
    with pytest.raises(ValueError, match="non-finite"):
        load_refiner(bad)


def _blank_pool(n: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Grey images [n, 40, 60, 3], proposals [n, k, 7], relabels [n, k] and samples, to fill in."""
    return np.full((n, 40, 60, 3), 128, np.uint8), np.zeros((n, k, 7), np.float32), np.zeros((n, k), np.int64), []


def _as_pool(images: np.ndarray, props: np.ndarray, relabel: np.ndarray, samples: list) -> tuple[AnchoredData, torch.Tensor]:
    n, k = relabel.shape
    data = AnchoredData(torch.zeros((n, k, N_FEATURES)), None, torch.from_numpy(props), torch.ones((n, k), dtype=torch.bool),
                        torch.from_numpy(relabel), samples)
    return data, torch.from_numpy(images)


def _toy_pool(n: int = 24, k: int = 4):
    """Images whose door proposals are bright (open) or dark (closed) in their box, and a TaskNet
    that always says closed: only the pixels tell the class."""
    rng = np.random.default_rng(0)
    images, props, relabel, samples = _blank_pool(n, k)
    for i in range(n):
        label = i % 2
        images[i, 10:30, 20:35] = 230 if label else 20
        for j in range(k):
            props[i, j] = [27.5 / 60 + rng.normal(0, 0.01), 0.5, 15 / 60, 0.5, 0.9 - 0.1 * j, 0.7, 0.25]
        relabel[i] = 1 + label
        samples.append(Sample(images[i][:, :, ::-1].copy(), np.array([[20, 10, 35, 30]], np.float32), np.array([label]), f"s{i}"))
    return _as_pool(images, props, relabel, samples)


@pytest.mark.integration  # a real training (30 epochs) and a cross-validated fit
def test_branch_learns_the_class_from_the_pixels():
    data, images = _toy_pool()
    cfg = ImageBranchTrainConfig(crop_hw=(16, 8), epoch_grid=(0, 30), folds=2, lr=1e-2, jitter=0.1, batch_size=16)
    bdata = build_branch_data(data, images, AnchoredHead(), cfg.crop_hw, cfg.context)
    assert bdata.crops.shape == (24, 4, 3, 16, 8) and float(bdata.head_residual.abs().max()) == 0.0
    branch, _, history = train_branch(bdata, 30, cfg)
    assert history[-1] < history[0]
    r = branch(bdata.crops, bdata.meta)
    is_open = bdata.relabel == 2
    ratio = torch.log(bdata.proposals[..., 6]) - torch.log(bdata.proposals[..., 5])
    assert ((ratio + r > 0) == is_open).float().mean() == 1.0  # every label right; the TaskNet had half
    branch, info = fit_branch(bdata, cfg)  # cross-validated: training must win over no branch
    assert info["epochs"] == 30 and info["decoding"] in ("argmax", "dual")
    assert info["door_epochs"] in (0, 5, 10)
    assert set(info["cv_tp_at_bfd"]) == ({f"{e}/{d}" for e in (0, 30) for d in ("argmax", "dual")}
                                         | {f"{e}+door/{d}" for e in (5, 10) for d in ("argmax", "dual")})
    assert info["cv_tp_at_bfd"][f"30/{info['decoding']}"] > info["cv_tp_at_bfd"]["0/dual"]


def test_building_a_branch_draws_no_random_numbers_for_its_door_output():
    """The door output is drawn outside the global RNG stream, so a class-only branch trains
    with the dropout masks it had before the door output existed (the same seed, the same
    adapter): after building a branch the stream is where the layers of a class-only branch
    leave it."""
    torch.manual_seed(0)
    ClassImageBranch((8, 16, 16), 24)
    after_branch = torch.rand(4)
    torch.manual_seed(0)
    c_in = 3
    for c in (8, 16, 16):
        torch.nn.Conv2d(c_in, c, 3, stride=2, padding=1)
        c_in = c
    torch.nn.Linear(c_in + 6, 24), torch.nn.Linear(24, 1)
    torch.testing.assert_close(after_branch, torch.rand(4), rtol=0, atol=0)


def _door_pool(n: int = 24, k: int = 6):
    """Images with one door (bright) and grey wall; per image 3 proposals on the door and 3 on
    the wall, all with the same TaskNet confidence and label: only the pixels tell a door box
    from a wall box."""
    rng = np.random.default_rng(1)
    images, props, relabel, samples = _blank_pool(n, k)
    for i in range(n):
        x0 = 5 + 40 * (i % 2)  # the door left or right, the wall boxes on the other side
        images[i, 10:30, x0:x0 + 12] = 230
        wall = 65 - x0 - 12
        for j in range(k):
            cx = (x0 + 6 if j < 3 else wall + 6) / 60 + rng.normal(0, 0.004)
            props[i, j] = [cx, 0.5 + rng.normal(0, 0.004), 12 / 60, 0.5, 0.6, 0.5, 0.45]
        relabel[i, :3] = 2
        samples.append(Sample(images[i][:, :, ::-1].copy(), np.array([[x0, 10, x0 + 12, 30]], np.float32), np.array([1]), f"d{i}"))
    return _as_pool(images, props, relabel, samples)


@pytest.mark.integration  # real trainings and a cross-validated fit
def test_door_output_learns_doors_from_the_pixels_and_is_chosen_where_it_helps():
    """The door output, trained on the keepers (each door's best box positive, the wall boxes
    negative), ranks the door above the wall where the TaskNet's confidence cannot; the class-only
    branch leaves the door logit alone; and the cross-validation picks the door output here."""
    data, images = _door_pool()
    cfg = ImageBranchTrainConfig(crop_hw=(16, 8), epoch_grid=(0, 10), door_epoch_grid=(0, 20), folds=2, lr=1e-2,
                                 jitter=0.1, batch_size=16)
    bdata = build_branch_data(data, images, AnchoredHead(), cfg.crop_hw, cfg.context)
    assert int(bdata.door_target.sum()) == 24 and torch.equal(bdata.door_weight[:, 3:], torch.ones(24, 3))
    class_only, _, _ = train_branch(bdata, 10, cfg)
    assert float(class_only.pair(bdata.crops, bdata.meta)[..., 0].detach().abs().max()) == 0.0
    branch, _, history = train_branch(bdata, 20, cfg, door=True)
    assert history[-1] < history[0]
    r_door = branch.pair(bdata.crops, bdata.meta)[..., 0].detach()
    keeper = bdata.door_target > 0
    assert (r_door[keeper].min() > r_door[:, 3:].max())  # every door's best box above every wall box
    _, info = fit_branch(bdata, cfg)
    assert info["door_epochs"] == 20 and info["epochs"] == 20
    assert info["cv_tp_at_bfd"][f"20+door/{info['decoding']}"] > max(info["cv_tp_at_bfd"][f"{e}/{d}"]
                                                                     for e in (0, 10) for d in ("argmax", "dual"))


def test_a_prior_branch_starts_the_features_adds_nothing_untrained_and_l2sp_holds_it(tmp_path):
    """A pre-trained branch (fleet/experiments/image_branch_prior.py) gives the convolutions,
    hidden layer and meta statistics; the last layer still starts at zero (an untrained adapter
    is the TaskNet), and L2-SP keeps the features near the prior's."""
    from safetensors.torch import save_file

    prior = _trained_looking(ClassImageBranch(crop_hw=(16, 8)))
    prior.mean.fill_(0.3)
    path = tmp_path / "prior.safetensors"
    save_file(branch_state(prior), str(path))
    state = load_branch_prior(str(path))
    data, images = _toy_pool()
    cfg = ImageBranchTrainConfig(crop_hw=(16, 8), lr=1e-2, batch_size=16, prior=state)
    bdata = build_branch_data(data, images, AnchoredHead(), cfg.crop_hw, cfg.context)
    fresh = cfg.new_branch().eval()
    assert torch.equal(fresh.conv[0].weight, prior.conv[0].weight) and torch.equal(fresh.hidden.weight, prior.hidden.weight)
    assert float(fresh(bdata.crops, bdata.meta).detach().abs().max()) == 0.0 and float(prior.out.weight.detach().abs().sum()) > 0
    drift = {}
    for l2sp in (0.0, 100.0):
        cfg.l2sp = l2sp
        branch, _, _ = train_branch(bdata, 20, cfg)
        assert torch.equal(branch.mean, prior.mean)  # the prior's statistics, not the pool's
        drift[l2sp] = float((branch.conv[0].weight - prior.conv[0].weight).detach().abs().sum())
    assert 0 < drift[100.0] < 0.5 * drift[0.0]
    with pytest.raises(ValueError, match="does not fit channels"):
        ImageBranchTrainConfig(channels=(8, 8, 8), prior=state).new_branch()
    save_file({"anchored.w1": torch.zeros(2)}, str(tmp_path / "none.safetensors"))
    with pytest.raises(ValueError, match="no image branch"):
        load_branch_prior(str(tmp_path / "none.safetensors"))


@pytest.mark.slow  # a full export (~15-30 s on 2 cores)
def test_image_branch_export_matches_torch_on_a_real_frame(tmp_path):
    head = _trained_looking(AnchoredHead())
    state = {**head_state(head, 30, 0.2, 0.5), **branch_state(_trained_looking(ClassImageBranch(), 1.0, door=True))}
    data = save(state)
    report = export_adapter(data, tmp_path / "onnx" / "ib.onnx")
    assert report.kind == "r2snet_anchored" and report.max_abs_diff["residual"] <= TOLERANCE
    image, proposals = _frame()
    onnx_refiner = load_onnx_refiner(data, Path(report.path).read_bytes())
    torch_refiner = AnchoredRefiner.from_state(load(data), precision="float32", nms_iou=0.5)
    # the residual itself, on the frame's own crops (the branch's part included)
    from r2snet.preprocess import preprocess_array
    from r2snet.refine import pad_proposals

    padded, _ = pad_proposals(proposals, 30)
    x = preprocess_array([image], onnx_refiner.image_size)
    got = onnx_refiner.session.run(["residual"], {"image": x, "proposals": padded[None]})[0]
    with torch.inference_mode():
        xt, pt = torch.from_numpy(x), torch.from_numpy(padded[None])
        feats = torch_refiner.model.bfnet(xt)
        want = torch_refiner.outputs(feats, pt, xt)["residual"].numpy()
        plain = anchored_residual(torch_refiner.model, torch_refiner.head, None, xt, feats, pt).numpy()
    assert np.abs(want - plain)[..., 1].max() > 0.1 and np.abs(want - plain)[..., 0].max() > 0.1  # the branch: class and door
    np.testing.assert_allclose(got, want, atol=TOLERANCE)
    (gb, gs, gl), (wb, ws, wl) = onnx_refiner.detect(image, proposals), torch_refiner.detect(image, proposals)
    np.testing.assert_allclose(gb, wb, atol=1e-3)
    np.testing.assert_allclose(gs, ws, atol=1e-3)
    np.testing.assert_array_equal(gl, wl)
