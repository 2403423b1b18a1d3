"""The wheel works outside the checkout: weights resolve from the installed package, `fleet
--version` reads the installed metadata, and `fleet tasknet eval` runs from a folder that has
no weights/ of its own. Nothing is downloaded: the wheel is built without build isolation and
installed with --no-deps --no-index; its dependencies come from this project's venv."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from importlib.metadata import version
from pathlib import Path

import pytest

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
def _source_copy(dest: Path) -> Path:
    """The files git would commit (tracked and new, not ignored): no build/ leftovers."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                            capture_output=True, check=True).stdout.decode().split("\0")
    for rel in filter(None, listed):
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    return dest


def _project_version() -> str:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]


def _clean_env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", weights_path.ENV_DIR, "R2SNET_PRETRAINED")}
    env["PIP_NO_INDEX"] = "1"  # never ask an index
    return env


def test_wheel_installs_and_runs_outside_the_checkout(tmp_path) -> None:
    env = _clean_env()
    src = _source_copy(tmp_path / "src")
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "--no-index",
                    "-w", str(dist), str(src)], check=True, env=env, capture_output=True, timeout=300)
    (wheel,) = dist.glob("door_fleet-*.whl")
    size_mb = wheel.stat().st_size / 2**20
    assert size_mb < MAX_WHEEL_MB, f"wheel of {size_mb:.1f} MiB"
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {f"perception_common/bundled_weights/{n}" for n in WEIGHTS} <= names
    assert "fleet/sim/environments/house1.json" in names
    assert not any(n.startswith(("tests/", "benchmarks/", "weights/", "build/")) for n in names)

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, env=env, timeout=120)
    site = Path(subprocess.run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True, env=env).stdout.strip())
    # dependencies (torch, zenoh, ...) from this project's venv; its own packages are not on
    # that path (the editable install's finder lives in a .pth that this line does not run)
    (site / "project_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "-q", "--no-deps",
                    "--no-index", str(wheel)], check=True, env=env, capture_output=True, timeout=300)

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    fleet = str(venv / "bin" / "fleet")
    out = subprocess.run([fleet, "--version"], cwd=elsewhere, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == f"fleet (door-fleet) {_project_version()}", out
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import fleet, r2snet.model as m; "
                            "print(fleet.__file__); print(m.default_pretrained_path())"],
                           cwd=elsewhere, env=env, capture_output=True, text=True, timeout=60, check=True).stdout.split()
    assert all(p.startswith(str(site)) for p in where), where
    ev = subprocess.run([fleet, "tasknet", "eval", "--n", "5", "--workers", "1", "--threads", "1", "--cache-dir", str(tmp_path / "cache")],
                        cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300)
    assert ev.returncode == 0, ev.stderr[-2000:]
    assert f"({site / 'perception_common' / 'bundled_weights' / 'tasknet_general.safetensors'})" in ev.stdout
    assert "general" in ev.stdout and "e1_dark_corridor" in ev.stdout
    assert not (elsewhere / "weights").exists()
