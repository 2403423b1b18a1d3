"""Frame selection (fleet/labelling/selection.py) on hand-built frames whose scores are known:
each strategy picks what it promises, and `fleet samples select` writes the selection beside
the frames."""
from __future__ import annotations

import json

import numpy as np
import pytest

from fleet.cli.main import main
from fleet.labelling.embeddings import embed_images, image_embedding
from fleet.labelling.errors import LabellingError
from fleet.labelling.selection import (
    SelectionConfig,
    frame_uncertainty,
    k_centre_greedy,
    read_selection,
    select_indices,
    select_recording,
)
from perception_common.recording import encode_frame, read_recording, write_frame

W, H = 64, 48
CFG = SelectionConfig()
DOOR = [8.0, 8.0, 24.0, 40.0]  # pixel xyxy
OTHER = [40.0, 4.0, 60.0, 44.0]


def _proposal(box, conf, label):
    x0, y0, x1, y1 = box
    p_cls = [0.9, 0.1] if label == 0 else [0.1, 0.9]
    return [(x0 + x1) / 2 / W, (y0 + y1) / 2 / H, (x1 - x0) / W, (y1 - y0) / H, conf, *p_cls]


def _props(*rows):
    return np.asarray([_proposal(*r) for r in rows], np.float32).reshape(-1, 7)


def _dets(*rows):
    return np.asarray([[*box, score, label] for box, score, label in rows], np.float32).reshape(-1, 6)


# (name, proposals, published detections, expected (unmatched tasknet, unmatched published, flips, near))
CASES = [
    ("agree", _props((DOOR, 0.95, 0)), _dets((DOOR, 0.9, 0)), (0, 0, 0, 0.0)),
    ("label flip", _props((DOOR, 0.95, 0)), _dets((DOOR, 0.9, 1)), (0, 0, 1, 0.0)),
    ("tasknet only", _props((DOOR, 0.95, 0)), _dets(), (1, 0, 0, 0.0)),
    ("published only", _props((DOOR, 0.2, 0)), _dets((DOOR, 0.9, 0)), (0, 1, 0, 0.0)),
    ("both at their thresholds", _props((DOOR, 0.75, 0)), _dets((DOOR, 0.5, 0)), (0, 0, 0, 2.0)),
    ("half a band away", _props((OTHER, 0.675, 1)), _dets(), (0, 0, 0, 0.5)),
    ("two doors, one missed, one flipped", _props((DOOR, 0.95, 0), (OTHER, 0.95, 1)), _dets((OTHER, 0.9, 0)), (1, 0, 1, 0.0)),
]


@pytest.mark.parametrize("name,props,dets,expected", CASES, ids=[c[0] for c in CASES])
def test_frame_uncertainty_counts_disagreement_and_near_threshold(name, props, dets, expected):
    u = frame_uncertainty(props, dets, W, H, CFG)
    assert (u.unmatched_tasknet, u.unmatched_published, u.label_flips) == expected[:3]
    assert u.near_threshold == pytest.approx(expected[3], abs=1e-5)
    assert u.score == pytest.approx(sum(expected), abs=1e-5)


def test_overlapping_proposals_are_one_tasknet_detection():
    shifted = [DOOR[0] + 1, DOOR[1], DOOR[2] + 1, DOOR[3]]
    u = frame_uncertainty(_props((DOOR, 0.95, 0), (shifted, 0.9, 0)), _dets((DOOR, 0.9, 0)), W, H, CFG)
    assert u.score == 0  # NMS leaves one box, and it matches


def _image(level: int, stripe: int | None = None) -> np.ndarray:
    im = np.full((H, W, 3), level, np.uint8)
    if stripe is not None:
        im[:, stripe:stripe + 8] = 255 - level
    return im


def _recording(tmp_path, frames):
    """frames: [(image, proposals, detections)] -> the recording's folder."""
    for seq, (image, props, dets) in enumerate(frames):
        write_frame(tmp_path / "rec", seq, *encode_frame(image, props, dets, source_id=f"sim:e:{seq}", mode="adapted",
                                                         adapter_version=1, frame=seq))
    return tmp_path / "rec"


def test_uncertainty_picks_the_highest_scores_and_writes_them(tmp_path):
    rec = _recording(tmp_path, [(_image(100), p, d) for _, p, d, _ in CASES])
    doc = select_recording(rec, SelectionConfig(n=3, strategy="uncertainty"))
    expected = sorted(range(len(CASES)), key=lambda i: (-sum(CASES[i][3]), i))[:3]
    assert [r["seq"] for r in doc["selected"]] == expected  # at both thresholds (2), two doors (2), then the first of the 1s
    assert [r["rank"] for r in doc["selected"]] == [0, 1, 2]
    on_disk = json.loads((rec / "selection.json").read_text())
    assert on_disk["selected"] == doc["selected"] and len(on_disk["scores"]) == len(CASES) == doc["pool"]
    assert on_disk["scores"][1]["label_flips"] == 1 and on_disk["selected"][0]["image"] == "frames/0000000004.png"
    assert [f.seq for f in read_selection(rec / "selection.json", read_recording(rec))] == expected


def test_k_centre_greedy_takes_one_frame_per_cluster():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    emb = np.concatenate([c + 0.1 * rng.standard_normal((5, 2)) for c in centres])
    chosen, gaps = k_centre_greedy(emb, 3)
    assert sorted(i // 5 for i in chosen) == [0, 1, 2]
    assert gaps[0] == np.inf and all(g > 5 for g in gaps[1:])
    more, _ = k_centre_greedy(emb, 20)
    assert sorted(more) == list(range(15))  # never picks a frame twice; stops at the pool


def test_diverse_picks_frames_that_look_different(tmp_path):
    looks = [_image(30), _image(32), _image(31), _image(200, 10), _image(202, 10), _image(90, 40)]
    rec = _recording(tmp_path, [(im, _props(), _dets()) for im in looks])
    doc = select_recording(rec, SelectionConfig(n=3, strategy="diverse"))
    picked = {r["seq"] for r in doc["selected"]}
    assert len(picked & {0, 1, 2}) == 1 and len(picked & {3, 4}) == 1 and 5 in picked
    assert doc["selected"][1]["kcentre_distance"] > 0


def test_embedding_tells_layout_and_lighting_apart():
    a, b, c = image_embedding(_image(100, 8)), image_embedding(_image(104, 8)), image_embedding(_image(100, 48))
    assert np.linalg.norm(a - b) < np.linalg.norm(a - c)
    assert embed_images([]).shape == (0, a.size) and a.dtype == np.float32


def test_random_is_seeded_and_draws_distinct_frames():
    scores = np.arange(50.0)
    a, _ = select_indices("random", 10, scores, seed=1)
    assert a == select_indices("random", 10, scores, seed=1)[0] != select_indices("random", 10, scores, seed=2)[0]
    assert len(set(a)) == 10 and a != list(range(49, 39, -1))


def test_uncertainty_plus_diverse_spreads_over_the_uncertain_pool():
    # frames 0-3 are the most uncertain; 0, 1, 2 look alike, 3 looks different; 4-5 are certain
    scores = np.array([9.0, 8.0, 7.0, 6.0, 0.0, 0.0])
    emb = np.array([[0.0, 0], [0.1, 0], [0.0, 0.1], [5.0, 5], [9.0, -9], [-9.0, 9]])
    chosen, _ = select_indices("uncertainty+diverse", 2, scores, emb, pool_factor=2.0)
    assert chosen == [0, 3]  # the most uncertain, then the uncertain frame unlike it (not frame 1)
    assert select_indices("uncertainty", 2, scores)[0] == [0, 1]


def test_bad_recording_and_selection_are_coded_errors(tmp_path):
    with pytest.raises(LabellingError) as e:
        select_recording(tmp_path, SelectionConfig(n=1))
    assert e.value.code == "bad_recording"
    rec = _recording(tmp_path, [(_image(10), _props(), _dets())])
    (tmp_path / "sel.json").write_text('{"selected": [{"seq": 5}]}')
    with pytest.raises(LabellingError, match=r"bad_selection: sel.json: selected\[0\].seq 5"):
        read_selection(tmp_path / "sel.json", read_recording(rec))
    (tmp_path / "sel.json").write_text("[1, 2")
    with pytest.raises(LabellingError, match="bad_selection: sel.json: not readable JSON"):
        read_selection(tmp_path / "sel.json", read_recording(rec))


def test_fleet_samples_select_command(tmp_path, capsys):
    rec = _recording(tmp_path, [(_image(100), p, d) for _, p, d, _ in CASES])
    assert main(["samples", "select", str(rec), "--n", "2", "--strategy", "uncertainty+diverse", "--out",
                 str(tmp_path / "s.json")]) == 0
    assert json.loads((tmp_path / "s.json").read_text())["strategy"] == "uncertainty+diverse"
    assert "selected 2 of 7 frames" in capsys.readouterr().out
    assert main(["samples", "select", str(tmp_path / "nothing"), "--n", "2"]) == 2
    assert "bad_recording" in capsys.readouterr().err
    assert main(["samples", "select", str(rec), "--n", "0"]) == 2
