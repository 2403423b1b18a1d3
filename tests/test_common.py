"""Shared building blocks: box geometry, NMS, samples and COCO I/O, key space, configs."""
import dataclasses
import json

import numpy as np
import pytest

from perception_common import boxes
from perception_common.config import load_config
from perception_common.samples import Sample, SampleError, read_coco, validate_sample, write_coco
from perception_common.transport import keys, zenoh_config


def test_box_conversions_round_trip():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 200, size=(50, 2))
    wh = rng.uniform(1, 100, size=(50, 2))
    b = np.concatenate([xy, xy + wh], 1).astype(np.float32)
    n = boxes.xyxy_to_cxcywh_norm(b, 320, 240)
    np.testing.assert_allclose(boxes.cxcywh_norm_to_xyxy(n, 320, 240), b, rtol=1e-5, atol=1e-3)


def test_iou_hand_cases():
    a = np.array([[0, 0, 10, 10]], np.float32)
    b = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30], [10, 0, 20, 10]], np.float32)
    np.testing.assert_allclose(boxes.pairwise_iou(a, b)[0], [1.0, 50 / 150, 0.0, 0.0], atol=1e-6)


def test_nms_hand_case_and_empty():
    b = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30], [0, 0, 10, 9]], np.float32)
    s = np.array([0.9, 0.8, 0.7, 0.95], np.float32)
    assert boxes.nms(b, s, 0.5).tolist() == [3, 2]
    assert boxes.nms(np.zeros((0, 4)), np.zeros(0)).tolist() == []
    with pytest.raises(ValueError):
        boxes.nms(b, s[:2])


def _sample(i=0):
    rng = np.random.default_rng(i)
    img = rng.integers(0, 255, size=(48, 64, 3), dtype=np.uint8)
    return Sample(img, [[1, 2, 20, 40], [30, 5, 60, 47]], [0, 1], image_id=f"s{i}", difficult=[False, True])


def test_coco_round_trip(tmp_path):
    samples = [_sample(i) for i in range(3)]
    write_coco(samples, tmp_path)
    back = read_coco(tmp_path)
    assert len(back) == 3
    for a, b in zip(samples, back):
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_allclose(a.boxes, b.boxes)
        assert a.labels.tolist() == b.labels.tolist()
        assert a.difficult.tolist() == b.difficult.tolist()


def test_coco_bad_inputs(tmp_path):
    write_coco([_sample()], tmp_path)
    doc = json.loads((tmp_path / "annotations.json").read_text())
    doc["categories"].append({"id": 9, "name": "window"})
    doc["annotations"][0]["category_id"] = 9  # an unused unknown category would be ignored
    (tmp_path / "annotations.json").write_text(json.dumps(doc))
    with pytest.raises(SampleError, match=r"categories\[2\]\.name: unknown class 'window'"):
        read_coco(tmp_path)
    (tmp_path / "annotations.json").write_text("{not json")
    with pytest.raises(SampleError, match="cannot read COCO"):
        read_coco(tmp_path)
    write_coco([_sample()], tmp_path)
    (tmp_path / "images" / "s0.png").write_bytes(b"corrupt")
    with pytest.raises(SampleError, match="not a decodable"):
        read_coco(tmp_path)


@pytest.mark.parametrize("boxes_, labels, msg", [
    ([[np.nan, 0, 5, 5]], [0], "finite"),
    ([[0, 0, 500, 5]], [0], "outside"),
    ([[5, 5, 1, 9]], [0], "x1 > x0"),
    ([[0, 0, 5, 5]], [7], "unknown class"),
])
def test_validate_sample_rejects(boxes_, labels, msg):
    s = Sample(np.zeros((48, 64, 3), np.uint8), boxes_, labels)
    with pytest.raises(SampleError, match=msg):
        validate_sample(s)


def test_keys_reject_injection_and_parse_back():
    assert keys.tasknet_proposals("r1") == "fleet/tasknet/r1/proposals"
    assert keys.tasknet_proposals("r1", "bot-7") == "fleet/tasknet/r1/proposals/bot-7"
    assert keys.tasknet_proposals_queryable("r1") == "fleet/tasknet/r1/proposals/**"
    assert keys.tasknet_caller("fleet/tasknet/r1/proposals/bot-7") == "bot-7"
    assert [keys.tasknet_caller(k) for k in ("fleet/tasknet/r1/proposals", "fleet/tasknet/r1/proposals/*",
                                             "fleet/robot/r1/proposals/x", "fleet/tasknet/r1/proposals/a/b")] == [None] * 4
    assert keys.robot_from_key(keys.detections("robot_7")) == "robot_7"
    assert keys.robot_from_key(keys.robot_presence("robot_7")) == "robot_7"
    for bad in ["a/b", "*", "$x", "", "@admin", "x" * 65]:
        with pytest.raises(ValueError):
            keys.onboard(bad)
    assert not any(v.startswith("@") for v in (keys.ALL_ONBOARD, keys.TASKNET_PRESENCE_PATTERN))


def test_zenoh_configs_obey_loopback_rule():
    for text in (zenoh_config.client_config_json("tcp/127.0.0.1:7000"), zenoh_config.router_config_json("tcp/127.0.0.1:7000")):
        cfg = json.loads(text)
        assert cfg["scouting"]["multicast"]["enabled"] is False
        assert cfg["scouting"]["gossip"]["enabled"] is False
        assert cfg["transport"]["shared_memory"]["enabled"] is False
        eps = cfg["listen"]["endpoints"] + cfg["connect"]["endpoints"]
        assert eps == ["tcp/127.0.0.1:7000"]
    with pytest.raises(ValueError):
        zenoh_config.client_config_json("127.0.0.1:7000")
    # The configs must be accepted by Zenoh itself (unknown keys raise there).
    zenoh_config.client_config("tcp/127.0.0.1:7000")
    zenoh_config.router_config("tcp/127.0.0.1:7000")


@dataclasses.dataclass
class _Cfg:
    a: int = 1
    b: str = "x"


def test_load_config_file_then_flags(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('a = 5\nb = "file"\n')
    assert load_config(_Cfg, p, {"b": "flag", "a": None}) == _Cfg(5, "flag")
    (tmp_path / "c.json").write_text('{"zzz": 1}')
    with pytest.raises(ValueError, match="unknown _Cfg setting"):
        load_config(_Cfg, tmp_path / "c.json")
