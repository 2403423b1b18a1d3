"""The wheel works outside the checkout: weights resolve from the installed package, `fleet
--version` reads the installed metadata, and `fleet tasknet eval` runs from a folder that has
no weights/ of its own (tests/wheel_check.py builds, installs and runs it; nothing is
downloaded)."""
from __future__ import annotations

import json
import os
import sys
import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest
from early_commands import early_result

from fleet.cli.main import main
from perception_common import weights_path
from perception_common.weights_path import resolve_weights

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ("tasknet_general.safetensors", "tasknet_general.json", "r2snet_pretrained.safetensors", "r2snet_pretrained.json")
MAX_WHEEL_MB = 40  # the weights are ~20 MB; much more means something was bundled by mistake


# -- resolution (fast) ----------------------------------------------------------------------
def test_weights_resolve_in_the_documented_order(tmp_path, monkeypatch) -> None:
    name = "tasknet_general.safetensors"
    explicit, cwd, bundled, tree = (tmp_path / d for d in ("explicit", "cwd", "bundled", "tree"))
    for d in (explicit, cwd / "weights", bundled, tree):
        d.mkdir(parents=True)
    monkeypatch.setattr(weights_path, "BUNDLED_DIR", bundled)
    monkeypatch.setattr(weights_path, "SOURCE_TREE_DIR", tree)
    monkeypatch.chdir(cwd)
    monkeypatch.delenv(weights_path.ENV_DIR, raising=False)
    assert resolve_weights(f"weights/{name}") == Path(f"weights/{name}")  # nowhere: unchanged
    for folder in (tree, bundled, cwd / "weights"):  # each later one shadows the earlier ones
        (folder / name).write_bytes(b"x")
        assert resolve_weights(f"weights/{name}") == folder / name
    (explicit / name).write_bytes(b"x")
    monkeypatch.setenv(weights_path.ENV_DIR, str(explicit))
    assert resolve_weights(f"weights/{name}") == explicit / name
    # any other path means exactly that file
    assert resolve_weights(tmp_path / "mine.safetensors") == tmp_path / "mine.safetensors"
    assert resolve_weights("models/x.safetensors") == Path("models/x.safetensors")


def test_fleet_version_and_weights_dir_flag(capsys, tmp_path, monkeypatch) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"fleet (door-fleet) {version('door-fleet')}"
    monkeypatch.delenv(weights_path.ENV_DIR, raising=False)
    monkeypatch.setattr(os, "environ", dict(os.environ))  # main() sets it process-wide
    assert main(["--weights-dir", str(tmp_path), "tasknet"]) == 2  # no verb: help, exit 2
    assert os.environ[weights_path.ENV_DIR] == str(tmp_path)


# -- the wheel, installed into a fresh venv ----------------------------------------------------
def _wheel_check_argv(out_dir: Path) -> list[str]:
    return [sys.executable, str(Path(__file__).with_name("wheel_check.py")), str(out_dir)]


# building, installing and running the wheel takes ~6 s, mostly in child processes: conftest
# starts it when collection ends, beside the rest of the suite
EARLY_COMMANDS = {"wheel_check": _wheel_check_argv}


def _project_version() -> str:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]


@pytest.mark.integration  # builds, installs and runs the wheel (~11 CPU-s)
def test_wheel_installs_and_runs_outside_the_checkout() -> None:
    returncode, _out, stderr, out_dir = early_result("wheel_check", _wheel_check_argv)
    assert returncode == 0, stderr[-2000:]
    report = json.loads((out_dir / "report.json").read_text())
    assert report["build"]["returncode"] == 0, report["build"]["stderr"]
    assert "wheel" in report, "the build wrote no door_fleet wheel, or more than one"
    wheel = report["wheel"]
    size_mb = wheel["bytes"] / 2**20
    assert size_mb < MAX_WHEEL_MB, f"wheel of {size_mb:.1f} MiB"
    names = set(wheel["files"])
    assert {f"perception_common/bundled_weights/{n}" for n in WEIGHTS} <= names
    assert "fleet/sim/environments/house1.json" in names
    assert not any(n.startswith(("tests/", "benchmarks/", "weights/", "build/")) for n in names)
    assert report["install"]["returncode"] == 0, report["install"]["stderr"]

    site, elsewhere = report["site"], Path(report["elsewhere"])
    version_run = report["version"]
    assert version_run["returncode"] == 0 and version_run["stdout"].strip() == f"fleet (door-fleet) {_project_version()}", version_run
    where = report["where"]["stdout"].split()
    assert report["where"]["returncode"] == 0 and len(where) == 2, report["where"]
    assert all(p.startswith(site) for p in where), where
    ev = report["eval"]
    assert ev["returncode"] == 0, ev["stderr"][-2000:]
    assert f"({Path(site) / 'perception_common' / 'bundled_weights' / 'tasknet_general.safetensors'})" in ev["stdout"]
    assert "general" in ev["stdout"] and "e1_dark_corridor" in ev["stdout"]
    assert not (elsewhere / "weights").exists()
