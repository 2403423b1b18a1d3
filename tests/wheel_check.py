"""Build this checkout's wheel, install it into a fresh venv and run it from a folder with no
weights/ of its own: ``python tests/wheel_check.py OUT_DIR`` writes ``OUT_DIR/report.json``
(what each step printed) for tests/test_packaging.py to check. It runs as one of that module's
early commands (tests/early_commands.py), beside the tests before it.

Nothing is downloaded: the wheel is built without build isolation and installed with --no-deps
--no-index; its dependencies (torch, zenoh, ...) come from this project's venv through a .pth
file. The project's own packages are not on that path (the editable install's finder lives in a
.pth that this one does not run)."""
from __future__ import annotations

import json
import os
import shutil
import sys
import sysconfig
import zipfile
from pathlib import Path

from perception_common import weights_path
from perception_common.runtime import child_processes

ROOT = Path(__file__).resolve().parents[1]
# nothing in the environment may point back at the checkout
WEIGHTS_ENV = ("PYTHONPATH", weights_path.ENV_DIR, "R2SNET_PRETRAINED")
WHERE_END = "-- end of where --"


def source_copy(dest: Path) -> Path:
    """The files git would commit (tracked and new, not ignored): no build/ leftovers."""
    listed = child_processes.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                                       capture_output=True, check=True).stdout.decode().split("\0")
    for rel in filter(None, listed):
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    return dest


def clean_env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in WEIGHTS_ENV}
    env["PIP_NO_INDEX"] = "1"  # never ask an index
    return env


def _run(argv: list, **kwargs) -> dict:
    p = child_processes.run([str(a) for a in argv], capture_output=True, text=True, env=clean_env(), timeout=300, **kwargs)
    return {"returncode": p.returncode, "stdout": p.stdout, "stderr": p.stderr[-4000:]}


def check(out: Path) -> dict:
    """-> the report: the wheel's name, size and file list, the venv's site-packages, and the
    output of ``fleet --version``, of an import that says where things resolve, and of
    ``fleet tasknet eval`` run from ``out/elsewhere``."""
    report: dict = {}
    src = source_copy(out / "src")
    dist = out / "dist"
    report["build"] = _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "--no-index",
                            "-w", dist, src])
    wheels = sorted(dist.glob("door_fleet-*.whl"))
    if report["build"]["returncode"] != 0 or len(wheels) != 1:
        return report
    (wheel,) = wheels
    report["wheel"] = {"name": wheel.name, "bytes": wheel.stat().st_size, "files": sorted(zipfile.ZipFile(wheel).namelist())}

    venv = out / "venv"
    child_processes.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, env=clean_env(), timeout=120)
    python = venv / "bin" / "python"
    site = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"])["stdout"].strip())
    (site / "project_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    report["site"] = str(site)
    report["install"] = _run([sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps", "--no-index", wheel])

    elsewhere = out / "elsewhere"
    elsewhere.mkdir()
    report["elsewhere"] = str(elsewhere)
    report["version"] = _run([venv / "bin" / "fleet", "--version"], cwd=elsewhere)
    report["where"], report["eval"] = _where_then_eval(python, venv / "bin" / "fleet", out / "cache", elsewhere)
    return report


def _where_then_eval(python: Path, script: Path, cache: Path, cwd: Path) -> tuple[dict, dict]:
    """(where fleet and the R2SNet weights resolve, `fleet tasknet eval`'s run): one interpreter
    for both, since each imports torch (~3 CPU-s); the eval runs the installed console script
    itself (runpy), whose own start `fleet --version` checks."""
    argv = [str(script), "tasknet", "eval", "--n", "5", "--workers", "1", "--threads", "1", "--cache-dir", str(cache)]
    code = (f"import runpy, sys\nimport fleet, r2snet.model as m\nprint(fleet.__file__)\nprint(m.default_pretrained_path())\n"
            f"print({WHERE_END!r}, flush=True)\nsys.argv = {argv!r}\nrunpy.run_path({str(script)!r}, run_name='__main__')\n")
    both = _run([python, "-c", code], cwd=cwd)
    where_out, found, eval_out = both["stdout"].partition(WHERE_END + "\n")
    if not found:  # the imports failed: the error is the "where" step's
        return both, {**both, "returncode": both["returncode"] or 1}
    return {**both, "returncode": 0, "stdout": where_out}, {**both, "stdout": eval_out}


if __name__ == "__main__":
    out_dir = Path(sys.argv[1])
    (out_dir / "report.json").write_text(json.dumps(check(out_dir), indent=1))
