"""The demo's later rounds (fleet/demo/rounds.py): a recording of simulated frames becomes the
next upload through selection, the pre-labelled export, the simulated labeller and the import;
each round's gain is worked out per robot and shown in the report and the table."""
from __future__ import annotations

import json

import numpy as np
import pytest

from fleet.demo.report import write_report
from fleet.demo.rounds import RoundPlan, corrections, label_round, round_gains
from fleet.demo.run import DemoConfig, print_table
from fleet.sim.environment import load_environment
from fleet.sim.render import render_frame
from perception_common.config import ConfigError
from perception_common.recording import encode_frame, write_frame
from perception_common.samples import read_coco

ENV = "e2_wood_apartment"


def _sim_recording(tmp_path, seeds):
    """Frames of ENV at ``seeds``, the 'published' detections: the truth with the first door's
    label flipped on even seeds (so some frames disagree with the TaskNet rows, which are the truth)."""
    env = load_environment(ENV)
    for seq, seed in enumerate(seeds):
        s = render_frame(env, seed)
        props = np.array([[(b[0] + b[2]) / 2 / s.width, (b[1] + b[3]) / 2 / s.height, (b[2] - b[0]) / s.width,
                           (b[3] - b[1]) / s.height, 0.95, 1.0 - lab, float(lab)] for b, lab in zip(s.boxes, s.labels)],
                         np.float32).reshape(-1, 7)
        labels = s.labels.copy()
        if seed % 2 == 0 and len(labels):
            labels[0] = 1 - labels[0]
        dets = np.concatenate([s.boxes, np.full((len(labels), 1), 0.9), labels[:, None]], 1).astype(np.float32)
        write_frame(tmp_path / "rec", seq, *encode_frame(s.image, props, dets, source_id=f"sim:{ENV}:{seed}",
                                                         mode="adapted", adapter_version=1, frame=seq))
    return tmp_path / "rec"


def test_label_round_turns_a_recording_into_the_next_upload(tmp_path):
    seeds = list(range(500, 512))
    rec = _sim_recording(tmp_path, seeds)
    done = label_round(rec, tmp_path / "work", RoundPlan(ENV, 4, "uncertainty"))
    uploaded = read_coco(done["upload"])
    assert done["recorded"] == 12 and done["selected"] == 4 and done["uploaded"] == len(uploaded) == 4  # the new frames only: the worker trains on the union
    selection = json.loads((rec / "selection.json").read_text())["selected"]
    assert all(int(r["source_id"].rsplit(":", 1)[1]) % 2 == 0 for r in selection if r["label_flips"])
    # the new frames carry the truth, not the robot's flipped pre-labels
    env = load_environment(ENV)
    for r, s in zip(selection, uploaded):
        truth = render_frame(env, int(r["source_id"].rsplit(":", 1)[1]))
        np.testing.assert_allclose(s.boxes, truth.boxes, atol=1e-3)
        assert s.labels.tolist() == truth.labels.tolist()
    flipped = sum(1 for r in selection if r["label_flips"])
    assert done["corrections"] == 2 * flipped  # each flipped pre-label: one box off, one true door missed
    assert (tmp_path / "work" / "task" / "annotations.json").is_file()


def test_corrections_counts_boxes_a_person_changes():
    truth = np.array([[0, 0, 10, 10], [20, 0, 30, 10]], np.float32)
    pre = np.array([[0, 0, 10, 10, 0.9, 0], [20, 0, 30, 10, 0.9, 0], [50, 50, 60, 60, 0.6, 1]], np.float32)
    assert corrections(pre, truth, np.array([0, 1])) == 3  # a flip (2) and a phantom (1)
    assert corrections(pre[:0], truth, np.array([0, 1])) == 2


def _robot(rid, version, runs, tp, mp, gate="champion"):
    return {"robot_id": rid, "environment": ENV, "adapter_version": version, "runs": runs, "gate": gate,
            "eval_frames": 5, "adapted": {"tp_at_bfd": tp, "map_full": mp}, "timings": {"adaptation_s": 2.0}}


def test_round_gains_report_and_table(tmp_path, capsys):
    rounds = [{"round": 1, "robots": [_robot("r1", 1, "r2snet_anchored", 40.0, 50.0), _robot("r2", 1, "r2snet_anchored", 30.0, 45.0)]},
              {"round": 2, "robots": [_robot("r1", 2, "r2snet_anchored", 46.5, 53.0),
                                      _robot("r2", 1, "r2snet_anchored", 30.0, 45.0, gate="kept")],
               "labelling": {"r1": {"recorded": 150, "selected": 60, "corrections": 31, "prelabels": 80, "true_doors": 75,
                                   "uploaded": 360}}}]
    gains = round_gains(rounds)
    r1 = [g for g in gains if g["robot_id"] == "r1"]
    assert r1[0]["gain_tp_at_bfd"] is None and r1[1]["gain_tp_at_bfd"] == 6.5 and r1[1]["gain_map_full"] == 3.0
    assert [g["gain_tp_at_bfd"] for g in gains if g["robot_id"] == "r2"] == [None, 0.0]
    results = {"robots": rounds[1]["robots"], "rounds": rounds, "round_gains": gains, "wall_s": 1.0, "router": "tcp/x"}
    html = write_report(results, tmp_path / "report").read_text()
    assert "<h2>Rounds</h2>" in html and "46.5 (+6.5)" in html and "31 (80 / 75)" in html
    print_table(results)
    out = capsys.readouterr().out
    assert "round 2 r1" in out and "TP@BFD 46.5 (+6.5)" in out and "gate kept" in out


def test_rounds_settings_are_checked():
    with pytest.raises(ConfigError, match="select_frames"):
        DemoConfig(rounds=2, record_frames=10, select_frames=20)
    with pytest.raises(ConfigError, match="at least min_samples"):  # a later round uploads the new frames only
        DemoConfig(rounds=2, min_samples=10, select_frames=6)
    DemoConfig(rounds=1, min_samples=10, select_frames=6)  # one round uploads no selection
    with pytest.raises(ConfigError, match="select_strategy"):
        DemoConfig(select_strategy="best")
