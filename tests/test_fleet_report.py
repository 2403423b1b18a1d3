"""The demo's HTML report and its results table from a synthetic results document."""
from __future__ import annotations

import json

import numpy as np

from fleet.demo.run import print_table, robot_result
from fleet.demo.report import write_report


def _results(tmp_path):
    import cv2

    img = np.full((60, 80, 3), 90, np.uint8)
    cv2.imwrite(str(tmp_path / "f.png"), img)
    summary = {"robot_id": "robot1", "environment": "e1_dark_corridor", "adapter_version": 2, "frames": 50,
               "rss_mb": 300.0, "frame_ms_median": 40.0,
               "events": [{"event": "onboarded", "t": 10.0, "upload_s": 2.0}, {"event": "adapter_ready", "t": 50.0, "fetch_s": 0.5},
                          {"event": "adapter_installed", "t": 51.0}],
               "metrics": {"frames": 40, "tasknet": {"map": 20.0, "map_full": 30.0, "tp": 25.0, "fp": 5.0, "bfd": 30.0},
                           "adapted": {"map": 35.0, "map_full": 45.0, "tp": 40.0, "fp": 4.0, "bfd": 10.0}},
               "examples": [{"image": str(tmp_path / "f.png"), "truth": [[5, 5, 20, 50, 0]],
                             "tasknet": [[6, 6, 21, 50, 0.8, 1]], "adapted": [[5, 5, 20, 50, 0.9, 0]], "adapter_version": 2}]}
    r = robot_result(summary, {"outcome": "champion", "message": "adapted map 35 > TaskNet 20", "seconds": 30.0})
    return {"wall_s": 120.0, "router": "tcp/127.0.0.1:1", "robots": [r], "report": None}


def test_robot_result_and_report(tmp_path, capsys):
    res = _results(tmp_path)
    r = res["robots"][0]
    assert r["timings"]["onboarding_to_champion_s"] == 43.0  # installed at 51 s, upload began at 8 s
    assert r["adapted"]["map"] == 35.0 and r["gate"] == "champion"
    path = write_report(res, tmp_path / "report")
    text = path.read_text()
    assert "robot1" in text and "35.0" in text and "robot1_example0.png" in text
    for name in ("robot1_chart.png", "fleet_map.png", "robot1_example0.png"):
        assert (tmp_path / "report" / name).stat().st_size > 1000
    assert json.loads((tmp_path / "report" / "results.json").read_text())["wall_s"] == 120.0
    print_table(res)
    out = capsys.readouterr().out
    assert "e1_dark_corridor" in out and "champion" in out
