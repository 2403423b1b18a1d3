"""`fleet demo --json` end to end in real processes (slow: about 2-4 minutes on 2 cores).

Uses an untrained TaskNet (``random:0``) and a seeded untrained R2SNet base when the trained
weights are absent, so the figures are meaningless but every path runs: processes, onboarding,
adaptation, gate, fetch, evaluation, report, shutdown."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from perception_common.runtime import child_processes
from r2snet.model import R2SNet, default_pretrained_path, save_weights

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_demo_json(tmp_path):
    tasknet = ROOT / "weights" / "tasknet_general.safetensors"
    r2s = default_pretrained_path()
    if not r2s.is_file():
        torch.manual_seed(0)
        r2s = tmp_path / "r2s_base.safetensors"
        save_weights(R2SNet(), r2s)
    cmd = [sys.executable, "-m", "fleet", "demo", "--robots", "2", "--onboard-samples", "12", "--eval-frames", "3",
           "--tasknet-weights", str(tasknet) if tasknet.is_file() else "random:0", "--r2snet-weights", str(r2s),
           "--adaptation", '{"epochs": 2, "flip": false}', "--min-samples", "8", "--out-dir", str(tmp_path / "demo"),
           "--timeout-s", "500", "--json"]
    p = child_processes.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=580)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(p.stdout)
    assert res["secure"] is True and res["router"].startswith("tls/")  # the shipped default: mTLS + access control
    assert len(res["robots"]) == 2 and res["wall_s"] > 0 and set(res["phases"]) >= {"infra_up_s", "robots_done_s"}
    for r in res["robots"]:
        assert r["environment"] and r["eval_frames"] == 3 and r["gate"] in ("champion", "kept")
        for detector in ("tasknet", "recalibrated", "adapted"):  # all three detectors per robot
            assert {"map_full", "map_full_lo", "map_full_hi", "map", "tp", "fp", "bfd", "threshold"} <= set(r[detector])
        assert r["runs"] in ("r2snet_anchored", "recalibrated_tasknet") and r["gate_reason"]
        assert r["timings"]["adaptation_s"] > 0 and r["agent_rss_mb"] > 0
    html = Path(res["report"])
    assert html.is_file() and "TaskNet" in html.read_text()
    assert not list((tmp_path / "demo" / "logs").glob("*.log")) == []
    # every process it started is gone
    ps = child_processes.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(tmp_path / "demo") not in ps


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_demo_two_rounds(tmp_path):
    """`fleet demo --rounds 2`: round 1 onboards, then every robot records its operation
    (`fleet agent --record`), 8 recorded frames are selected, labelled by the simulated labeller and
    uploaded again (a second job, version 2 gated), and the report shows both rounds."""
    from fleet.demo.run import agent_records

    if not agent_records():
        pytest.skip("`fleet agent` has no --record flag yet (the recording branch)")
    r2s = default_pretrained_path()
    if not r2s.is_file():
        torch.manual_seed(0)
        r2s = tmp_path / "r2s_base.safetensors"
        save_weights(R2SNet(), r2s)
    tasknet = ROOT / "weights" / "tasknet_general.safetensors"
    cmd = [sys.executable, "-m", "fleet", "demo", "--robots", "1", "--onboard-samples", "12", "--eval-frames", "3",
           "--tasknet-weights", str(tasknet) if tasknet.is_file() else "random:0", "--r2snet-weights", str(r2s),
           "--adaptation", '{"epochs": 2, "flip": false}', "--min-samples", "8", "--out-dir", str(tmp_path / "demo"),
           "--rounds", "2", "--record-frames", "12", "--select-frames", "8", "--no-secure", "--timeout-s", "800", "--json"]
    p = child_processes.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=880)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(p.stdout)
    assert [rd["round"] for rd in res["rounds"]] == [1, 2]
    lab = res["rounds"][1]["labelling"]["robot1"]
    assert lab["recorded"] == 12 and lab["selected"] == 8 and lab["uploaded"] == 8  # the new frames only
    gains = [g for g in res["round_gains"] if g["robot_id"] == "robot1"]
    assert [g["round"] for g in gains] == [1, 2] and gains[1]["gain_tp_at_bfd"] is not None
    assert gains[0]["version"] == 1 and gains[1]["version"] in (1, 2)  # v2 runs only when the gate promoted it
    assert res["rounds"][1]["robots"][0]["eval_frames"] == 3
    assert "<h2>Rounds</h2>" in Path(res["report"]).read_text()
