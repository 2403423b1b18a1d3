"""R2SNet targets, losses, and a tiny pre-train + adaptation run (fast, synthetic data)."""
from __future__ import annotations

import dataclasses
import json
import math
import threading

import numpy as np
import pytest
import torch

import fleet.pipelines.r2snet_pretrain as pretrain
from cloud_tasknet.model import TaskNet
from perception_common.samples import Sample
from perception_common.yardstick import Scored
from r2snet.adaptation import AdaptationCancelled, AdaptationConfig, adapt, adapter_state, save_adapter, split_indices
from r2snet.adapter_kinds import adapter_kind
from r2snet.adapters import load_refiner
from r2snet.anchored import AnchoredHead, head_state
from r2snet.model import R2SNet, R2SNetConfig, model_from_adapter_state
from r2snet.recalibrated import fit_recalibration, recalibrated_detections
from r2snet.recalibration import Recalibration
from r2snet.refine import tasknet_baseline
from r2snet.training import (
    R2STrainConfig,
    SegTrainConfig,
    build_data,
    compute_features,
    proposal_targets,
    r2s_losses,
    rescore_target,
    segmentation_target,
    train_bfnet_segmentation,
    train_r2snet,
)


# ----------------------------------------------------------------------------- targets
def test_rescore_target_gaussian_not_renormalised():
    t = rescore_target(np.array([0.0, 0.55, 0.99, 1.0]))
    assert t.shape == (4, 10)
    peak = 1 / math.sqrt(2 * math.pi)
    assert t[0, 0] == pytest.approx(peak) and t[1, 5] == pytest.approx(peak)
    assert t[2, 9] == pytest.approx(peak) and t[3, 9] == pytest.approx(peak)  # IoU 1.0 clips to bin 9
    assert t[1, 4] == pytest.approx(math.exp(-0.5) * peak) and t[1, 7] == pytest.approx(math.exp(-2) * peak)
    assert t[1].sum() < 1.0  # not renormalised


def test_proposal_targets_hand_built():
    gt = np.array([[0.1, 0.1, 0.3, 0.5], [0.6, 0.2, 0.8, 0.9]], np.float32)  # xyxy normalised
    labels = np.array([0, 1])
    props = np.array([
        [0.2, 0.3, 0.2, 0.4, 0.9, 1, 0],  # exactly GT 0 -> closed, IoU 1
        [0.7, 0.55, 0.2, 0.7, 0.9, 1, 0],  # exactly GT 1 -> open (TaskNet said closed)
        [0.25, 0.3, 0.2, 0.4, 0.9, 1, 0],  # shifted by a quarter width: IoU 0.6 -> closed, bin 6
        [0.3, 0.3, 0.2, 0.4, 0.9, 1, 0],  # shifted by half: IoU 1/3 -> background, bin 3
        [0.45, 0.8, 0.05, 0.1, 0.9, 1, 0],  # nowhere near -> background, IoU 0
    ], np.float32)
    t = proposal_targets(props, gt, labels)
    assert t["relabel"].tolist() == [1, 2, 1, 0, 0]
    assert t["suppress"].tolist() == [1, 1, 1, 0, 0]
    np.testing.assert_allclose(t["iou"], [1, 1, 0.6, 1 / 3, 0], atol=1e-5)
    assert np.argmax(t["rescore"], axis=1).tolist() == [9, 9, 6, 3, 0]
    # the reference's "cover" rule: a small box inside a door is an object for suppression
    inner = np.array([[0.2, 0.3, 0.05, 0.1, 0.5, 1, 0]], np.float32)
    assert proposal_targets(inner, gt, labels)["suppress"].tolist() == [0]
    assert proposal_targets(inner, gt, labels, suppress_rule="cover")["suppress"].tolist() == [1]
    # no GT at all: everything is background
    t = proposal_targets(props, np.zeros((0, 4)), np.zeros(0))
    assert t["relabel"].tolist() == [0] * 5 and t["iou"].tolist() == [0] * 5


def test_segmentation_target_cells():
    seg = segmentation_target(np.array([[0.0, 0.5, 0.25, 1.0]]))  # left quarter, bottom half
    assert seg.shape == (32, 32)
    assert seg[16:, :8].all() and seg.sum() == 16 * 8  # rows are y, columns x
    assert segmentation_target(np.zeros((0, 4))).sum() == 0


def test_losses_values_and_masking():
    k = 4
    out = {"relabel": torch.zeros(1, k, 3), "rescore": torch.zeros(1, k, 10), "suppress": torch.zeros(1, k, 2)}
    tgt = {"relabel": torch.tensor([[1, 0, 2, 0]]), "rescore": torch.from_numpy(rescore_target(np.array([0.9, 0, 0.5, 0])))[None],
           "suppress": torch.tensor([[1, 0, 1, 0]])}
    valid = torch.tensor([[True, True, True, False]])
    parts = r2s_losses(out, tgt, valid)
    assert parts["cls"].item() == pytest.approx(math.log(3), rel=1e-5)
    assert parts["sup"].item() == pytest.approx(math.log(2), rel=1e-5)
    l1 = np.abs(0.1 - rescore_target(np.array([0.9, 0, 0.5]))).sum(1).mean()
    assert parts["res"].item() == pytest.approx(l1, rel=1e-5)
    assert parts["total"].item() == pytest.approx(math.log(3) + math.log(2) + l1, rel=1e-5)
    only = r2s_losses(out, tgt, valid, heads=("relabel",))
    assert only["total"].item() == pytest.approx(math.log(3), rel=1e-5)


# ---------------------------------------------------------------------- synthetic world
SMALL = R2SNetConfig(image_size=(48, 64), grid=16)  # a coarser grid keeps BFNet cheap here


def synthetic_samples(n: int, seed: int) -> list[Sample]:
    """Grey frames with one bright 'door' (open: a dark inner panel) and a grey distractor."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img = np.full((48, 64, 3), 90, np.uint8) + rng.integers(0, 20, (48, 64, 3), dtype=np.uint8)
        x0, y0 = int(rng.integers(2, 40)), int(rng.integers(2, 14))
        w, h = int(rng.integers(8, 20)), int(rng.integers(20, 32))
        x1, y1 = min(x0 + w, 63), min(y0 + h, 47)
        label = int(rng.integers(0, 2))
        img[y0:y1, x0:x1] = 230
        if label == 1:
            img[y0 + 2:y1 - 2, x0 + 2:x1 - 2] = 20
        out.append(Sample(img, np.array([[x0, y0, x1, y1]], np.float32), np.array([label]), f"s{i}"))
    return out


def fake_tasknet(samples_by_id: dict, seed: int = 0):
    """A mock TaskNet: jittered GT boxes with the wrong label half of the time, plus clutter."""
    rng = np.random.default_rng(seed)

    def fn(images):
        out = []
        for img in images:
            s = samples_by_id[img.tobytes()[:4096]]
            rows = []
            for b, lab in zip(s.boxes, s.labels):
                for _ in range(6):
                    j = rng.normal(0, 2.0, 4)
                    x0, y0, x1, y1 = b + j
                    x0, x1 = min(x0, x1), max(x0, x1, min(x0, x1) + 1.0)  # a jitter never flips a box
                    y0, y1 = min(y0, y1), max(y0, y1, min(y0, y1) + 1.0)
                    conf = float(rng.uniform(0.3, 0.95))
                    wrong = rng.random() < 0.5
                    cls = 1 - lab if wrong else lab
                    pc = [conf, 0.1] if cls == 0 else [0.1, conf]
                    rows.append([(x0 + x1) / 128, (y0 + y1) / 96, (x1 - x0) / 64, (y1 - y0) / 48, conf, *pc])
            for _ in range(10):
                cx, cy = rng.uniform(0.1, 0.9, 2)
                conf = float(rng.uniform(0.3, 0.9))
                rows.append([cx, cy, 0.15, 0.4, conf, conf, 0.1])
            p = np.asarray(rows, np.float32)
            out.append(p[np.argsort(-p[:, 4])])
        return out

    return fn


@pytest.fixture(scope="module")
def tiny_world():
    torch.manual_seed(0)
    samples = synthetic_samples(20, 0)
    by_id = {s.image.tobytes()[:4096]: s for s in samples}
    return samples, fake_tasknet(by_id)


@pytest.fixture(scope="module")
def untrained():
    """A seeded, untrained R2SNet on the small input: the base of the tests that check
    mechanics (features, refusals, an untrained head), not what pre-training learnt."""
    torch.manual_seed(0)
    return R2SNet(SMALL).eval()


@pytest.fixture(scope="module")
def pretrained(tiny_world):
    samples, fn = tiny_world
    model = R2SNet(SMALL)
    data = build_data(samples, fn([s.image for s in samples]), 16, model.config)
    hist = train_bfnet_segmentation(model.bfnet, data, SegTrainConfig(epochs=3, batch_size=10))
    assert hist[-1] < hist[0], f"L_seg did not go down: {hist}"
    hist = train_r2snet(model, data, R2STrainConfig(epochs=4, batch_size=10))
    assert hist[-1] < hist[0], f"L_R2S did not go down: {hist}"
    return model


def test_split_is_seeded_and_disjoint():
    a, b = split_indices(240, 0.25, 0)
    assert len(b) == 60 and len(a) == 180 and not set(a) & set(b)
    assert split_indices(240, 0.25, 0) == (a, b) and split_indices(240, 0.25, 1) != (a, b)


@pytest.mark.integration  # pre-training and an adaptation: real trainings
def test_adaptation_lowers_loss_and_changes_predictions(tiny_world, pretrained, tmp_path):
    samples, fn = tiny_world
    seen = []
    cfg = AdaptationConfig(method="r2snet", k=16, epochs=6, batch_size=8, threads=None)
    res = adapt(samples, fn, cfg, progress=lambda f, m: seen.append(f), pretrained=pretrained)
    assert res.history[-1] < res.history[0]
    assert set(res.metrics) >= {"tasknet", "adapted", "n_train", "n_test"}
    for side in ("tasknet", "adapted"):
        assert set(res.metrics[side]) >= {"map", "map_full", "tp", "fp", "bfd"}
    assert res.metrics["n_test"] == 5 and res.seconds > 0
    assert seen and max(seen) == pytest.approx(1.0) and seen == sorted(seen)
    assert not any(k.startswith("bfnet.") for k in res.state_dict)  # frozen BFNet: not in the adapter
    # the adapter changes the predictions of the pre-trained model
    x = torch.randn(2, 3, 48, 64)
    p = torch.from_numpy(np.stack(fn([samples[0].image, samples[1].image]))[:, :16].copy())
    path = save_adapter(res.state_dict, tmp_path / "a.safetensors", {"robot": "r1", "metrics": res.metrics})
    refiner = load_refiner(path.read_bytes(), pretrained)
    assert refiner.config.k == 16 and json.loads(path.with_suffix(".json").read_text())["robot"] == "r1"
    with torch.no_grad():
        before = pretrained.eval()(x, p)["relabel"]
        after = refiner.model(x, p)["relabel"]
    assert not torch.allclose(before, after)
    d = refiner.refine(samples[0].image, fn([samples[0].image])[0])
    assert d.boxes.shape[1] == 4


def test_adaptation_cancel_and_bad_input(tiny_world, untrained):
    samples, fn = tiny_world
    cancel = threading.Event()
    cancel.set()
    with pytest.raises(AdaptationCancelled):
        adapt(samples, fn, AdaptationConfig(k=16, epochs=1, threads=None), cancel=cancel, pretrained=untrained)
    with pytest.raises(ValueError):
        adapt(samples[:1], fn, AdaptationConfig(k=16, epochs=1, threads=None), pretrained=untrained)
    with pytest.raises(ValueError):
        adapt(samples, lambda imgs: [np.zeros((3, 5))] * len(imgs), AdaptationConfig(k=16, epochs=1, threads=None),
              pretrained=untrained)


def test_flipped_features_are_mirrored_inputs(untrained, tiny_world):
    samples, fn = tiny_world
    data = build_data(samples[:2], fn([s.image for s in samples[:2]]), 8, untrained.config)
    a = compute_features(untrained.bfnet, data.images, flip=True)
    b = compute_features(untrained.bfnet, data.images.flip(2))
    torch.testing.assert_close(a, b)


@pytest.mark.integration  # a real pre-training, stopped and resumed
def test_pretrain_pipeline_resumes(tmp_path, monkeypatch, tiny_world):
    """The pipeline's stages write their outputs and are skipped when re-run (TaskNet training
    and rendering replaced by the synthetic world: this checks the pipeline, not the TaskNet)."""
    samples, fn = tiny_world
    samples = samples[:10]  # one batch per epoch: the stages and their resuming are under test, not the fit
    segs = ("segA", "segB")
    for i, s in enumerate(samples):
        s.meta["segment"] = segs[i % 2]
    monkeypatch.setattr(pretrain, "general_samples", lambda n, seed, cache, workers, segments: list(samples))
    calls = []

    class FakeProposalModel:
        model = TaskNet()
        metadata = {"train": {"steps": 1}}

        def propose_topk(self, images, k):
            return fn(images)

    def fake_train(segments, cfg, seed, log):
        calls.append(segments)
        return FakeProposalModel()

    monkeypatch.setattr(pretrain, "_train_loo_tasknet", fake_train)
    cfg = pretrain.PretrainConfig(run_dir=str(tmp_path / "run"), out=str(tmp_path / "w.safetensors"), segments=segs,
                                  bfnet_epochs=1, bfnet_batch_size=10, r2s_epochs=2, r2s_batch_size=10, k=16,
                                  image_size=(48, 64))
    # one process may take some folds only (fold 1 holds out segB: its TaskNet trains on segA)
    pretrain.run_pretrain(dataclasses.replace(cfg, only=("loo",), loo_folds=(1,)), log=lambda m: None)
    assert calls == [("segA",)]
    with pytest.raises(ValueError, match="out of range"):
        pretrain.run_pretrain(dataclasses.replace(cfg, loo_folds=(2,)), log=lambda m: None)
    meta = pretrain.run_pretrain(cfg, command="fleet r2snet pretrain --test", log=lambda m: None)
    assert calls == [("segA",), ("segB",)]  # leave-one-out: each TaskNet sees only the other segment
    assert pretrain.make_folds(("a", "b", "c", "d", "e"), 2) == [("a", "c", "e"), ("b", "d")]
    assert (tmp_path / "w.safetensors").is_file() and meta["command"] == "fleet r2snet pretrain --test"
    assert set(meta["stages"]) >= {"loo_segA", "loo_segB", "bfnet", "r2snet"}
    first = (tmp_path / "run" / "r2snet.safetensors").stat().st_mtime_ns
    pretrain.run_pretrain(cfg, command="again", log=lambda m: None)
    assert len(calls) == 2 and (tmp_path / "run" / "r2snet.safetensors").stat().st_mtime_ns == first


def test_full_adapter_rebuilds_its_own_input_size_without_a_base():
    model = R2SNet(SMALL).eval()
    state = adapter_state(model, AdaptationConfig(k=12, train_bfnet=True))
    rebuilt, settings = model_from_adapter_state(state)
    assert rebuilt.config.image_size == SMALL.image_size and rebuilt.config.grid == SMALL.grid and settings["k"] == 12
    # an adapter of the MLPs and heads only takes BFNet (and its input size) from the base
    partial = adapter_state(model, AdaptationConfig(k=12, train_bfnet=False))
    assert not any(k.startswith("bfnet.") for k in partial)
    assert model_from_adapter_state(partial, model)[0].config.image_size == SMALL.image_size


# ------------------------------------------------------------ anchored + recalibrated kinds
def _tasknet_dets(props, s, k):
    d = tasknet_baseline(props, s.width, s.height, k, 0.5, 0.0)
    return d.boxes, d.scores, d.labels


def test_untrained_anchored_adapter_reproduces_the_tasknet(tiny_world, untrained):
    samples, fn = tiny_world
    head = AnchoredHead()
    for decoding in ("argmax", "dual"):
        refiner = load_refiner(head_state(head, 16, 0.3, 0.5, decoding), untrained)
        assert refiner.kind == "r2snet_anchored" and refiner.operating_threshold == pytest.approx(0.3)
        for s in samples[:6]:
            props = fn([s.image])[0]
            boxes, scores, labels = refiner.detect(s.image, props)
            tb, ts, tl = _tasknet_dets(props, s, 16)
            if decoding == "argmax":  # exactly the TaskNet's detections
                np.testing.assert_array_equal(boxes, tb)
                np.testing.assert_array_equal(scores, ts)
                np.testing.assert_array_equal(labels, tl)
            else:  # the TaskNet's boxes, once per class, scored conf x P(class)
                assert len(boxes) == 2 * len(tb)
                top = np.argsort(-props[:16, 4], kind="stable")
                q_open = props[top, 6] / (props[top, 5] + props[top, 6])
                for b, c, lab in zip(boxes, scores, labels):
                    j = int(np.argmin(np.abs(tb - b).sum(1)))
                    row = int(np.argmin(np.abs(props[top, 4] - ts[j])))
                    want = ts[j] * (q_open[row] if lab == 1 else 1 - q_open[row])
                    if lab != tl[j]:  # the less likely class's copy ranks below the operating threshold
                        want = min(want, 0.3 - 1e-5)
                    assert c == pytest.approx(want, rel=1e-4, abs=1e-6)
                # above the operating threshold every box appears once, with the TaskNet's label
                above = scores >= refiner.operating_threshold
                assert len(np.unique(boxes[above], axis=0)) == above.sum()


def test_recalibration_fit_on_hand_built_scores():
    """The TaskNet calls every open door 'closed' a little more likely (p_open = 0.8 p_closed):
    the fitted class bias must turn them back, and the F1 threshold must fall between the doors'
    confidence (0.6-0.7) and the background boxes' (0.2-0.3)."""
    rng = np.random.default_rng(0)
    samples, props = [], []
    for i in range(12):
        lab = i % 2
        box = np.array([[10, 10, 30, 60]], np.float32)
        samples.append(Sample(np.zeros((96, 128, 3), np.uint8), box, np.array([lab]), f"s{i}"))
        conf = rng.uniform(0.6, 0.7)
        p_closed = 0.55 if lab == 1 else 0.9
        p_open = 0.8 * p_closed if lab == 1 else 0.05
        door = [20 / 128, 35 / 96, 20 / 128, 50 / 96, conf, p_closed, p_open]
        bg = [0.8, 0.5, 0.1, 0.3, rng.uniform(0.2, 0.3), 0.5, 0.4]
        props.append(np.array([door, bg], np.float32))
    recal, info = fit_recalibration(props, samples, k=30)
    assert recal.class_bias > 0 and info["pool_map_full"][0.0] < info["pool_map_full"][recal.class_bias]
    assert 0.3 < recal.threshold <= 0.7
    dets = recalibrated_detections(props, [(128, 96)] * 12, 30, 0.5, recal.class_bias)
    assert Scored.of(dets, samples).map_full() == pytest.approx(100.0)


@pytest.mark.integration  # pre-training and an anchored adaptation: real trainings
def test_anchored_adaptation_and_its_kinds(tiny_world, pretrained):
    samples, fn = tiny_world
    cfg = AdaptationConfig(k=16, threads=None, n_boot=50, anchored={"epoch_grid": (0, 2), "folds": 2})
    res = adapt(samples, fn, cfg, pretrained=pretrained)
    assert adapter_kind(res.state_dict) == "r2snet_anchored" and adapter_kind(res.recalibrated_state) == "recalibrated_tasknet"
    m = res.metrics
    assert m["kind"] == "r2snet_anchored" and m["anchored"]["epochs"] in (0, 2)
    for side in ("tasknet", "recalibrated", "adapted"):
        assert {"map_full", "map_full_lo", "map_full_hi", "map", "tp", "fp", "bfd", "threshold"} <= set(m[side])
        assert m[side]["map_full_lo"] <= m[side]["map_full"] <= m[side]["map_full_hi"]
    assert {"vs_recal", "vs_recal_lo", "vs_recal_hi", "bfd_ok"} <= set(m["adapted"])
    # the scored held-out detectors the gate reuses are the ones the metrics describe
    for side in ("recalibrated", "adapted"):
        scored, thr, kind = res.heldout[side]
        assert scored.map_full() == pytest.approx(m[side]["map_full"], nan_ok=True) and thr == m[side]["threshold"]
    assert res.heldout["adapted"][2] == "r2snet_anchored" and res.heldout["recalibrated"][2] == "recalibrated_tasknet"
    # both files load as refiners of their kind; the adapter also carries the recalibration
    assert load_refiner(res.state_dict, pretrained).kind == "r2snet_anchored"
    rec = load_refiner(res.recalibrated_state)
    assert rec.kind == "recalibrated_tasknet" and rec.operating_threshold == pytest.approx(m["recalibration"]["threshold"])
    d = rec.refine(samples[0].image, fn([samples[0].image])[0])
    assert (d.scores >= rec.operating_threshold - 1e-6).all()


@pytest.mark.integration  # pre-training and an image-branch adaptation: real trainings
def test_anchored_image_adaptation_trains_the_branch_inside_adapt(tiny_world, pretrained):
    """The fleet worker's path (``adapt``) with method anchored_image: the adapter holds the
    head and the branch, its epochs and decoding come from the pool's cross-validation, and it
    loads as an anchored refiner with its branch."""
    samples, fn = tiny_world
    cfg = AdaptationConfig(method="anchored_image", k=16, threads=None, n_boot=50,
                           anchored={"epoch_grid": (0, 2), "folds": 2},
                           image_branch={"epoch_grid": (0, 2), "door_epoch_grid": (0, 2), "folds": 2, "crop_hw": (16, 8)})
    res = adapt(samples, fn, cfg, pretrained=pretrained)
    assert adapter_kind(res.state_dict) == "r2snet_anchored" and res.metrics["kind"] == "r2snet_anchored"
    assert "anchored.image.out.weight" in res.state_dict and "anchored.image.door_out.weight" in res.state_dict
    assert "anchored.hidden.weight" in res.state_dict
    chosen = res.metrics["anchored"]["image_branch"]
    assert chosen["epochs"] in (0, 2) and chosen["decoding"] in ("argmax", "dual") and chosen["door_epochs"] in (0, chosen["epochs"])
    assert set(chosen["cv_tp_at_bfd"]) == ({f"{e}/{d}" for e in (0, 2) for d in ("argmax", "dual")}
                                           | {f"2+door/{d}" for d in ("argmax", "dual")})
    assert res.timings["train_image_branch"] > 0
    refiner = load_refiner(res.state_dict, pretrained)
    assert refiner.branch is not None and refiner.branch.crop_hw == (16, 8) and refiner.decoding == chosen["decoding"]
    assert refiner.operating_threshold == pytest.approx(res.metrics["anchored"]["threshold"])
    assert res.heldout["adapted"][1] == pytest.approx(res.metrics["anchored"]["threshold"])


def test_malformed_adapters_are_refused(untrained):
    state = head_state(AnchoredHead(), 16, 0.3, 0.5)
    state["anchored.threshold"] = torch.tensor([float("nan")], dtype=torch.float64)
    with pytest.raises(ValueError, match="non-finite"):
        load_refiner(state, untrained)
    bad = Recalibration().to_state()
    del bad["recalibration.class_bias"]
    with pytest.raises(ValueError, match="lacks"):
        load_refiner(bad)
    bad = Recalibration().to_state()
    bad["adapter.kind"] = torch.tensor([7])
    with pytest.raises(ValueError, match="unknown adapter kind"):
        load_refiner(bad)
    with pytest.raises(ValueError, match="not a safetensors"):
        load_refiner(b"garbage")
