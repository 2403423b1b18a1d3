"""The demo's HTML report and its results table from a synthetic results document."""
from __future__ import annotations

import json

import cv2
import numpy as np

from fleet.demo.report import write_report
from fleet.demo.run import print_table, robot_result


def _results(tmp_path):
    img = np.full((60, 80, 3), 90, np.uint8)
    cv2.imwrite(str(tmp_path / "f.png"), img)
    summary = {"robot_id": "robot1", "environment": "e1_dark_corridor", "adapter_version": 2, "frames": 50,
               "rss_mb": 300.0, "frame_ms_median": 40.0,
               "events": [{"event": "onboarded", "t": 10.0, "upload_s": 2.0}, {"event": "adapter_ready", "t": 50.0, "fetch_s": 0.5},
                          {"event": "adapter_installed", "t": 51.0}],
               "metrics": {"frames": 40, "tasknet": {"map": 20.0, "map_full": 30.0, "tp": 25.0, "fp": 5.0, "bfd": 30.0},
                           "recalibrated": {"map": 28.0, "map_full": 31.0, "map_full_lo": 25.0, "map_full_hi": 37.0,
                                            "tp": 35.0, "fp": 5.0, "bfd": 12.0},
                           "adapted": {"map": 35.0, "map_full": 45.0, "map_full_lo": 39.5, "map_full_hi": 50.0,
                                       "tp": 40.0, "fp": 4.0, "bfd": 10.0, "tp_at_bfd": 38.5, "tp_at_bfd_lo": 30.0,
                                       "tp_at_bfd_hi": 46.0, "curve": {"bfd": [0, 0.5, 1, 2, 4, 8, 16],
                                                                       "tp": [20, 30, 35, 38, 42, 47, 50]}}},
               "examples": [{"image": str(tmp_path / "f.png"), "truth": [[5, 5, 20, 50, 0]],
                             "tasknet": [[6, 6, 21, 50, 0.8, 1]], "adapted": [[5, 5, 20, 50, 0.9, 0]], "adapter_version": 2}]}
    r = robot_result(summary, {"outcome": "champion", "message": "adapter beats the recalibrated TaskNet over the full curve",
                               "seconds": 30.0, "metrics": {"kind": "r2snet_anchored",
                                                            "gate": {"reasons": ["adapter full-curve mAP 45.0 vs 31.0"]}}})
    return {"wall_s": 120.0, "router": "tcp/127.0.0.1:1", "robots": [r], "report": None}


def test_robot_result_and_report(tmp_path, capsys):
    res = _results(tmp_path)
    r = res["robots"][0]
    assert r["timings"]["onboarding_to_champion_s"] == 43.0  # installed at 51 s, upload began at 8 s
    assert r["adapted"]["map"] == 35.0 and r["gate"] == "champion" and r["runs"] == "r2snet_anchored"
    assert r["recalibrated"]["map_full"] == 31.0 and r["tasknet"]["map_full"] == 30.0
    path = write_report(res, tmp_path / "report")
    text = path.read_text()
    assert "robot1" in text and "45.0 [39.5, 50.0]" in text and "robot1_example0.png" in text
    assert "recalibrated TaskNet" in text and "adapter full-curve mAP 45.0 vs 31.0" in text
    assert "38.5 [30.0, 46.0]" in text and "robot1_curve.png" in text  # TP@BFD and the operating curve
    for name in ("robot1_chart.png", "robot1_curve.png", "fleet_map.png", "robot1_example0.png"):
        assert (tmp_path / "report" / name).stat().st_size > 1000
    assert json.loads((tmp_path / "report" / "results.json").read_text())["wall_s"] == 120.0
    print_table(res)
    out = capsys.readouterr().out
    assert "e1_dark_corridor" in out and "r2snet_anchored" in out and "why: adapter beats" in out
    assert "TP@BFD: TaskNet @0.75 -, recalibrated TaskNet -, adapted 38.5" in out


def test_the_report_without_curve_figures(tmp_path):
    """Results of an agent older than the operating curve: no curve chart, the rest as before."""
    res = _results(tmp_path)
    for key in ("tp_at_bfd", "tp_at_bfd_lo", "tp_at_bfd_hi", "curve"):
        res["robots"][0]["adapted"][key] = None
    text = write_report(res, tmp_path / "report").read_text()
    assert "robot1_curve.png" not in text and "45.0 [39.5, 50.0]" in text
