"""`fleet registry` CLI: every query answers with --json (data alone on stdout), pagination,
stable exit codes (0 ok, 2 bad input, 3 not found, 4 corrupt artifact, 5 conflict).

The CLI is a thin layer over the store (whose tests run on both backends): the detailed CLI
tests use SQLite, and one end-to-end CLI flow runs on SQLite and PostgreSQL."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from adapter_registry.opening import open_store
from fleet.cli.main import main
from perception_common.runtime import child_processes

try:
    from registry_fixtures import make_artifact, make_metrics, register, registry_url
except ImportError:  # tests/ imported as a package
    from tests.registry_fixtures import make_artifact, make_metrics, register, registry_url  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]


def _filled_cli(registry_url, tmp_path, capsys):
    """Fill a registry, return run(*args) -> (exit code, parsed stdout JSON or text, stderr)."""
    art = tmp_path / "artifacts"
    with open_store(registry_url, art) as s:
        for i in range(5):
            s.ensure_robot(f"robot-{i}", "lab", {"i": str(i)})
        for seed, m in ((1, 0.55), (2, 0.65), (3, 0.60)):
            register(s, "robot-0", seed, adapted_map=m)
        s.set_alias("robot-0", "champion", 1, "first")
        s.set_alias("robot-0", "champion", 2, "better")
    capsys.readouterr()

    def run(*args: str):
        code = main(["registry", *args, "--db", registry_url, "--artifacts", str(art)])
        out, err = capsys.readouterr()
        data = json.loads(out) if "--json" in args and out.strip() else out
        return code, data, err

    run.store_args = (registry_url, art)  # type: ignore[attr-defined]
    return run


@pytest.fixture
def cli(tmp_path, capsys):
    return _filled_cli(f"sqlite:///{tmp_path}/cli.db", tmp_path, capsys)


def test_cli_flow_on_both_backends(registry_url, tmp_path, capsys):
    run = _filled_cli(registry_url, tmp_path, capsys)
    assert run("show", "robot-0", "--json")[1]["champion"]["version"] == 2
    assert run("promote", "robot-0/3", "--json")[1]["to_version"] == 3
    assert run("rollback", "robot-0", "--json")[1]["to_version"] == 2
    assert [e["action"] for e in run("history", "robot-0", "--json")[1]] == ["set", "set", "set", "rollback"]
    assert run("robots", "list", "--page-size", "2", "--json")[1]["pages"] == 3
    assert run("show", "robot-0/7", "--json")[0] == 3


def test_robots_and_versions_lists_are_paged_json(cli):
    code, data, err = cli("robots", "list", "--page", "2", "--page-size", "2", "--json")
    assert code == 0 and [r["id"] for r in data["items"]] == ["robot-2", "robot-3"]
    assert (data["total"], data["pages"], data["page"]) == (5, 3, 2) and "page 2/3" in err
    code, data, _ = cli("versions", "list", "robot-0", "--json")
    assert code == 0 and [v["version"] for v in data["items"]] == [3, 2, 1]
    assert data["items"][1]["aliases"] == ["champion"]
    code, text, _ = cli("versions", "list", "robot-0")
    assert code == 0 and "champion" in text and "0.6500" in text


def test_show_robot_version_and_alias(cli):
    code, data, _ = cli("show", "robot-0", "--json")
    assert code == 0 and data["champion"]["version"] == 2 and data["aliases"] == {"champion": 2}
    assert (data["version_count"], data["latest_version"], data["robot"]["environment"]) == (3, 3, "lab")
    code, data, _ = cli("show", "robot-0/3", "--json")
    assert code == 0 and data["metrics"]["adapted"]["map"] == 0.60 and data["config"]["epochs"] == 3
    assert len(data["artifact_sha256"]) == 64 and data["artifact_size"] > 0
    code, data, _ = cli("show", "robot-0@champion", "--json")
    assert code == 0 and data["version"] == 2
    code, text, _ = cli("show", "robot-0")
    assert code == 0 and "champion=2" in text


def test_promote_rollback_history_diff(cli):
    code, data, _ = cli("promote", "robot-0/3", "--reason", "new TaskNet", "--json")
    assert code == 0 and (data["from_version"], data["to_version"], data["action"]) == (2, 3, "set")
    code, data, _ = cli("rollback", "robot-0", "--reason", "regressed", "--json")
    assert code == 0 and (data["from_version"], data["to_version"], data["action"]) == (3, 2, "rollback")
    code, data, _ = cli("history", "robot-0", "--json")
    assert code == 0 and [(e["to_version"], e["reason"]) for e in data] == [
        (1, "first"), (2, "better"), (3, "new TaskNet"), (2, "regressed")]
    code, data, _ = cli("diff", "robot-0/1", "robot-0@champion", "--json")
    delta = {m["name"]: m["delta"] for m in data["metrics"]}
    assert code == 0 and delta["adapted.map"] == pytest.approx(0.10) and data["b"] == "robot-0/2"
    code, text, _ = cli("diff", "robot-0/1", "robot-0/2")
    assert code == 0 and "+0.1000" in text


def test_gc_dry_run_and_real(cli):
    code, data, _ = cli("gc", "--keep-last", "1", "--dry-run", "--json")
    assert code == 0 and data["deleted_versions"] == [] and data["kept_aliased"] == 2  # 1 champion, 2 rollback target
    cli("promote", "robot-0/3")
    cli("promote", "robot-0/2")  # champion 2, rollback target 3: version 1 is free to go
    code, data, _ = cli("gc", "--keep-last", "1", "--artifact-grace", "0", "--json")
    assert code == 0 and data["deleted_versions"] == ["robot-0/1"] and data["deleted_artifacts"] == 1
    code, data, _ = cli("versions", "list", "robot-0", "--json")
    assert [v["version"] for v in data["items"]] == [3, 2]


def test_exit_codes_and_json_errors(cli):
    code, data, err = cli("show", "robot-9", "--json")
    assert code == 3 and data["error"]["type"] == "UnknownRobot" and "robot-9" in err
    assert cli("show", "robot-0/9", "--json")[0] == 3
    assert cli("show", "robot-0@canary", "--json")[0] == 3
    assert cli("versions", "list", "ghost", "--json")[0] == 3
    assert cli("jobs", "show", "77", "--json")[0] == 3
    assert cli("show", "robot-0/zero", "--json")[0] == 2
    assert cli("robots", "list", "--page-size", "0", "--json")[0] == 2
    assert cli("promote", "robot-0", "--json")[0] == 2
    assert cli("rollback", "robot-1", "--json")[0] == 3  # no champion at all
    cli("rollback", "robot-0")
    code, data, _ = cli("rollback", "robot-0", "--json")
    assert code == 5 and data["error"]["type"] == "NothingToRollback"
    with pytest.raises(SystemExit) as exc:
        main(["registry", "show"])  # argparse usage error
    assert exc.value.code == 2


def test_verify_detects_a_corrupt_artifact(cli, tmp_path):
    code, data, _ = cli("verify", "robot-0/2", "--output", str(tmp_path / "out.safetensors"), "--json")
    assert code == 0 and data["ok"] and (tmp_path / "out.safetensors").read_bytes() == make_artifact(2)
    sha = data["sha256"]
    blob = next((tmp_path / "artifacts").rglob(f"{sha}.safetensors"))
    blob.write_bytes(blob.read_bytes()[:-1] + b"\x00")
    code, data, err = cli("verify", "robot-0/2", "--json")
    assert code == 4 and data["error"]["type"] == "ArtifactCorruptError" and "corrupt" in err


def test_register_and_jobs_commands(cli, tmp_path):
    path = tmp_path / "new.safetensors"
    path.write_bytes(make_artifact(42))
    metrics = json.dumps(make_metrics(0.5, 0.8))
    code, data, _ = cli("register", "robot-7", str(path), "--metrics", metrics, "--environment", "hall", "--promote",
                        "--json")
    assert code == 0 and (data["robot_id"], data["version"], data["aliases"]) == ("robot-7", 1, ["champion"])
    assert cli("register", "robot-8", str(path), "--metrics", metrics, "--json")[0] == 3  # unknown robot
    assert cli("register", "robot-7", str(path), "--metrics", "[1]", "--json")[0] == 2

    with open_store(*cli.store_args) as s:
        job = s.jobs.enqueue("robot-7", {"samples": 3})
    code, data, _ = cli("jobs", "list", "--robot", "robot-7", "--json")
    assert code == 0 and data["items"][0]["state"] == "queued"
    code, data, _ = cli("jobs", "cancel", str(job.id), "--json")
    assert code == 0 and data["state"] == "cancelled"
    code, data, _ = cli("jobs", "show", str(job.id), "--json")
    assert code == 0 and data["payload"] == {"samples": 3}
    code, data, _ = cli("migrate", "--json")
    assert code == 0 and data["revision"] == data["head"]


def test_json_stdout_is_pure_data_in_a_real_process(tmp_path):
    """Through the console entry point: stdout parses as JSON, messages go to stderr."""
    url = f"sqlite:///{tmp_path}/r.db"
    proc = child_processes.run([sys.executable, "-m", "fleet", "registry", "robots", "list", "--json", "--db", url],
                               cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["total"] == 0 and "page 1/1" in proc.stderr
