"""`fleet agent|orchestrator|worker|demo` bad input: clear messages and the documented exit codes,
before anything connects anywhere."""
from __future__ import annotations

import argparse

import pytest

from fleet.cli.main import main
from perception_common.config import add_config_flags, config_from_args
from robot_agent.agent_config import AgentConfig


@pytest.mark.parametrize("argv, code, text", [
    (["agent"], 2, "--robot ID is required"),
    (["agent", "--robot", "bad/id"], 2, "invalid robot id"),
    (["agent", "--robot", "r1", "--environment", "atlantis"], 3, "atlantis"),
    (["agent", "--robot", "r1", "--source", "/no/such/place"], 3, "frame source"),
    (["agent", "--robot", "r1", "--source", "folder:/no/such/dir"], 3, "no such folder"),
    (["agent", "--robot", "r1", "--k", "ten"], 2, "invalid"),
    (["agent", "--robot", "r1", "--precision", "fp8"], 2, "precision must be one of"),
    (["agent", "--robot", "r1", "--config", "/no/such.json"], 2, "No such file"),
    (["orchestrator", "--adaptation", "[1, 2]"], 2, "expected a JSON dict"),
    (["demo", "--environments", "[\"atlantis\"]"], 2, "atlantis"),
    (["demo", "--tasknet-weights", "/no/such.safetensors"], 2, "TaskNet weights not found"),
])
@pytest.mark.usefixtures("record_zenoh_sessions")  # should one of them connect after all
def test_bad_input(argv, code, text, capsys):
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own usage errors
        rc = e.code
    err = capsys.readouterr().err
    assert rc == code, err
    assert text.lower() in err.lower()


def test_config_file_then_flags(tmp_path):
    f = tmp_path / "agent.toml"
    f.write_text('robot_id = "r7"\nk = 50\nfps = 3.0\n')
    p = argparse.ArgumentParser()
    add_config_flags(p, AgentConfig)
    cfg = config_from_args(AgentConfig, p.parse_args(["--config", str(f), "--k", "20", "--fps", "none", "--no-publish-detections"]))
    assert (cfg.robot_id, cfg.k, cfg.fps, cfg.publish_detections) == ("r7", 20, None, False)
    f.write_text('robot = "r7"\n')
    with pytest.raises(ValueError, match="unknown AgentConfig setting"):
        config_from_args(AgentConfig, p.parse_args(["--config", str(f)]))
