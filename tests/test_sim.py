"""The simulated door world: determinism, ground-truth validity, environment files, COCO, CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest

from fleet.cli.main import main
from fleet.sim.dataset import frame_seed, general_samples, load_or_render, render_samples
from fleet.sim.environment import (
    GENERAL_SEGMENTS,
    TARGET_ENVIRONMENTS,
    Environment,
    EnvironmentSpecError,
    list_environments,
    load_environment,
)
from fleet.sim.presets import PRESETS, build
from fleet.sim.render import H, W, render_frame
from perception_common.samples import read_coco, validate_sample, write_coco


@pytest.fixture(scope="module")
def house():
    return load_environment("house1")


@pytest.fixture(scope="module")
def batch(house):
    return render_samples(house, 40, seed=7)


def test_same_seed_identical_different_seed_different(house):
    a, b, c = render_frame(house, 11), render_frame(house, 11), render_frame(house, 12)
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.boxes, b.boxes) and np.array_equal(a.labels, b.labels)
    assert np.array_equal(a.difficult, b.difficult)
    assert not np.array_equal(a.image, c.image)


def test_environment_seed_separates_environments(house):
    other = Environment.from_dict({**house.to_dict(), "seed": house.seed + 1})
    assert not np.array_equal(render_frame(house, 3).image, render_frame(other, 3).image)


def test_shapes_dtypes_and_valid_boxes(batch):
    for s in batch:
        assert s.image.shape == (H, W, 3) == (240, 320, 3) and s.image.dtype == np.uint8
        assert s.boxes.dtype == np.float32 and s.labels.dtype == np.int64 and s.difficult.dtype == bool
        validate_sample(s, s.image_id)  # finite, inside the image, x1 > x0, known classes
        assert (s.boxes[:, [0, 2]] >= 0).all() and (s.boxes[:, [0, 2]] <= W).all()
        assert (s.boxes[:, [1, 3]] >= 0).all() and (s.boxes[:, [1, 3]] <= H).all()
        assert s.meta["env"] == "house1" and len(s.meta["doors"]) == len(s.boxes)
    labels = np.concatenate([s.labels for s in batch])
    assert {0, 1} <= set(labels.tolist()), "both closed and open doors must occur"
    assert 0.2 < labels.mean() < 0.8
    assert len({s.image_id for s in batch}) == len(batch)
    # difficult follows the VOC-style rule: tiny or mostly hidden
    for s in batch:
        for box, diff, info in zip(s.boxes, s.difficult, s.meta["doors"]):
            if abs(info["visible"] - 0.4) > 1e-3:  # meta keeps 3 decimals
                assert diff == (info["visible"] < 0.4 or box[3] - box[1] < 16)


def test_box_matches_the_drawn_door():
    """Black doors on an all-white world, seen from the front: the box holds the dark pixels."""
    white = [[[0, 360], [0.0, 0.0], [0.95, 0.95]]]
    env = Environment.from_dict({
        "name": "contrast", "corridor_prob": 0.0, "camera_yaw": [0.0, 0.0], "camera_tilt": [0.0, 0.0],
        "camera_roll": [0.0, 0.0], "doors_per_frame": [0, 1, 0, 0, 0], "open_prob": 0.0, "distractor_rate": 0.0,
        "occluder_prob": 0.0, "shadow_prob": 0.0, "wall_colors": white, "floor_colors": white, "ceiling_colors": white,
        "door_colors": [[[0, 360], [0.0, 0.0], [0.05, 0.05]]], "door_wall_blend": [0.0, 0.0], "door_gloss": [0.0, 0.0],
        "door_styles": {"flush": 1}, "frame_contrast": [0.0, 0.0], "noise_sigma": [0.0, 0.0], "blur_prob": 0.0,
        "motion_blur_prob": 0.0, "jpeg_prob": 0.0, "skirting_prob": 0.0, "handrail_prob": 0.0, "vignette": [0.0, 0.0],
        "exposure": [1.0, 1.0], "ambient": [1.0, 1.0]})
    checked = 0
    for seed in range(6):
        s = render_frame(env, seed)
        dark = s.image.max(axis=2) < 60
        for (x0, y0, x1, y1), diff in zip(s.boxes.astype(int), s.difficult):
            inside = np.zeros_like(dark)
            inside[y0:y1, x0:x1] = True
            assert dark[~inside].mean() < 0.01, "dark door pixels outside its box"
            if not diff:
                assert dark[inside].mean() > 0.5, "box mostly not door"
                checked += 1
    assert checked >= 3


def test_set_independent_of_workers_and_frame_seeds(house):
    a = render_samples(house, 3, seed=2)
    assert np.array_equal(a[1].image, render_frame(house, frame_seed(2, 1)).image)
    assert frame_seed(2, 1) != frame_seed(1, 2)
    b = render_samples(house, 8, seed=2, workers=2)
    assert np.array_equal(a[2].image, b[2].image) and [s.image_id for s in a] == [s.image_id for s in b[:3]]


def test_shipped_environments_load_and_render():
    names = list_environments()
    assert set(GENERAL_SEGMENTS) <= set(names) and set(TARGET_ENVIRONMENTS) <= set(names)
    assert len(GENERAL_SEGMENTS) >= 5 and len(TARGET_ENVIRONMENTS) >= 4
    means = {}
    for name in names:
        env = load_environment(name)
        assert env.name == name
        ss = [render_frame(env, i) for i in range(6)]
        means[name] = np.mean([s.image.mean() for s in ss])
        assert sum(len(s.boxes) for s in ss) > 0, f"{name} rendered no doors"
    # the lighting shifts are real: the dark corridor is darker and the hospital brighter than houses
    house_mean = np.mean([means[n] for n in GENERAL_SEGMENTS])
    assert means["e1_dark_corridor"] < house_mean - 30 < house_mean + 30 < means["e4_bright_hospital"]


def test_environment_json_round_trip_and_custom_file(tmp_path):
    env = load_environment("e3_glass_office")
    p = env.to_json(tmp_path / "copy.json")
    assert Environment.from_json(p) == env
    assert Environment.from_json(p).fingerprint() == env.fingerprint()
    # a new building described only in JSON (missing fields take the defaults)
    custom = tmp_path / "my_lab.json"
    custom.write_text(json.dumps({"name": "my_lab", "corridor_prob": 1.0, "open_prob": 1.0,
                                  "doors_per_frame": [0, 0, 0, 1, 0], "wall_colors": [[[100, 140], [0.5, 0.8], [0.4, 0.7]]]}))
    lab = load_environment(str(custom))
    ss = render_samples(lab, 6, seed=0)
    assert all(s.meta["layout"] == "corridor" for s in ss)
    labels = np.concatenate([s.labels for s in ss])
    assert len(labels) > 0 and (labels == 1).all()


@pytest.mark.parametrize("content, words", [
    ("{not json", "not valid JSON"),
    ('["a list"]', "JSON object"),
    ('{"name": "x", "open_prob": 3}', "open_prob"),
    ('{"name": "x", "door_width": [1.2, 0.8]}', "door_width"),
    ('{"name": "x", "wall_textures": {"marble": 1}}', "marble"),
    ('{"name": "x", "wall_colors": [[[0, 360], [0, 2], [0, 1]]]}', "saturation"),
    ('{"name": "x", "colour": 1}', "unknown field"),
])
def test_bad_environment_file_is_a_clear_error(tmp_path, content, words):
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(EnvironmentSpecError, match=words):
        load_environment(str(p))


def test_unknown_environment_name():
    with pytest.raises(EnvironmentSpecError, match="unknown environment"):
        load_environment("no_such_building")


def test_coco_round_trip_png(tmp_path, batch):
    samples = batch[:8]
    write_coco(samples, tmp_path / "coco")
    back = read_coco(tmp_path / "coco")
    assert len(back) == len(samples)
    for a, b in zip(samples, back):
        assert b.image_id == a.image_id
        assert np.array_equal(a.image, b.image)
        np.testing.assert_allclose(a.boxes, b.boxes, atol=1e-4)
        assert np.array_equal(a.labels, b.labels) and np.array_equal(a.difficult, b.difficult)


def test_cache_round_trip_and_corrupt_file(tmp_path, house):
    a = load_or_render(house, 5, seed=3, cache_dir=tmp_path)
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1 and not list(tmp_path.glob("*.tmp"))
    b = load_or_render(house, 5, seed=3, cache_dir=tmp_path)
    for x, y in zip(a, b):
        assert np.array_equal(x.image, y.image) and np.array_equal(x.boxes, y.boxes)
        assert x.meta == y.meta and x.image_id == y.image_id
    files[0].write_bytes(b"truncated")
    c = load_or_render(house, 5, seed=3, cache_dir=tmp_path)
    assert np.array_equal(c[4].image, a[4].image)


def test_general_samples_tagged_by_segment(tmp_path):
    ss = general_samples(2, seed=0, cache_dir=tmp_path)
    assert [s.meta["segment"] for s in ss] == [n for n in GENERAL_SEGMENTS for _ in range(2)]


def test_cli_render_preview_stats_and_bad_file(tmp_path, capsys):
    assert main(["sim", "list"]) == 0
    assert "e1_dark_corridor" in capsys.readouterr().out
    assert main(["sim", "render", "--env", "house2", "--n", "3", "--seed", "1", "--out", str(tmp_path / "c")]) == 0
    assert len(read_coco(tmp_path / "c")) == 3
    assert main(["sim", "preview", "--env", "house2", "--n", "4", "--out", str(tmp_path / "g.png")]) == 0
    assert (tmp_path / "g.png").stat().st_size > 1000
    assert main(["sim", "stats", "--env", "house2", "--n", "10"]) == 0
    assert "open ratio" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "b", "camera_fov": [60, 700]}')
    assert main(["sim", "render", "--env", str(bad), "--n", "1", "--out", str(tmp_path / "d")]) == 2
    assert "camera_fov" in capsys.readouterr().err


def test_shipped_json_files_match_presets():
    """fleet/sim/environments/*.json are generated from fleet/sim/presets.py: they must not drift."""
    assert set(PRESETS) <= set(list_environments())
    for name in PRESETS:
        assert load_environment(name) == build(name), f"{name}.json differs from presets.py; run python -m fleet.sim.presets"


@pytest.mark.parametrize("extreme", [
    {"doors_per_frame": [0, 0, 0, 0, 1], "distractor_rate": 10.0, "occluder_prob": 1.0, "corridor_prob": 1.0},
    {"doors_per_frame": [1, 0, 0, 0, 0], "distractor_rate": 0.0, "corridor_prob": 0.0, "camera_fov": [120.0, 120.0]},
    {"camera_tilt": [-30.0, 30.0], "camera_roll": [-15.0, 15.0], "camera_yaw": [-80.0, 80.0], "camera_height": [0.2, 2.0],
     "exposure": [0.05, 4.0], "noise_sigma": [60.0, 60.0], "jpeg_prob": 1.0, "jpeg_quality": [5, 5], "blur_prob": 1.0},
])
def test_extreme_environments_still_give_valid_frames(extreme):
    env = Environment.from_dict({"name": "extreme", **extreme})
    for seed in range(8):
        s = render_frame(env, seed)
        assert s.image.shape == (240, 320, 3)
        validate_sample(s, f"extreme seed {seed}")
    if extreme.get("doors_per_frame") == [1, 0, 0, 0, 0]:
        assert len(s.boxes) == 0
