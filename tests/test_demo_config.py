"""What `fleet demo` asks of its processes (fleet/demo/run.py), without starting them: the
onboarding split the jobs adapt and are gated on, the agents' flags, and a demo process that
never imports torch."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from fleet.demo.run import DemoConfig, _evaluating, _Plan, _start_services
from perception_common.config import load_config
from perception_common.runtime import child_processes
from r2snet.adaptation import AdaptationConfig, split_indices

ROOT = Path(__file__).resolve().parents[1]


class _RecordingSupervisor:
    """Records what would be started (a unit-test stand-in for fleet.services.supervisor.Supervisor)."""

    def __init__(self) -> None:
        self.started: dict[str, list[str]] = {}

    def start(self, name: str, args: list[str], **_kw) -> None:
        self.started[name] = list(args)


def _plan(config: DemoConfig, tmp_path: Path) -> _Plan:
    return _Plan(config, True, 0.0, tmp_path / "r2s.safetensors", tmp_path, [("robot1", "e1_dark_corridor")],
                 "tcp/127.0.0.1:7447", {})


def _job_adaptation(config: DemoConfig, tmp_path: Path) -> AdaptationConfig:
    """The AdaptationConfig a job of this demo runs with (the orchestrator's --adaptation)."""
    sup = _RecordingSupervisor()
    _start_services(_plan(config, tmp_path), sup)
    args = sup.started["orchestrator"]
    return load_config(AdaptationConfig, None, json.loads(args[args.index("--adaptation") + 1]))


def test_the_gate_judges_75_held_out_frames_and_the_pool_is_100(tmp_path):
    config = DemoConfig()
    cfg = _job_adaptation(config, tmp_path)
    train, test = split_indices(config.onboard_samples, cfg.holdout, cfg.split_seed)
    assert (len(train), len(test)) == (100, 75)


def test_an_adaptation_override_of_the_holdout_wins(tmp_path):
    cfg = _job_adaptation(DemoConfig(adaptation={"holdout": 0.25, "epochs": 3}), tmp_path)
    assert cfg.holdout == 0.25 and cfg.epochs == 3


def test_the_jobs_cross_validate_the_image_branch_over_2_folds_and_epochs_up_to_10(tmp_path):
    # the image branch's cross-validation was most of a job's CPU (3 folds over 0 / 5 / 10 / 15,
    # then a class-only and a door training per fold)
    branch = _job_adaptation(DemoConfig(), tmp_path).image_branch
    assert (branch["folds"], branch["epoch_grid"], branch["door_epoch_grid"]) == (2, [0], [0, 5, 10])


def test_the_jobs_mirror_the_branch_crops_but_not_the_pool_images(tmp_path):
    # the mirrored BFNet pass over the pool was ~8 CPU-s of every job
    cfg = _job_adaptation(DemoConfig(), tmp_path)
    assert not cfg.flip and cfg.image_branch["flip"] is True


def test_an_adaptation_override_of_the_image_branch_wins(tmp_path):
    cfg = _job_adaptation(DemoConfig(adaptation={"image_branch": {"epochs": 4}}), tmp_path)
    assert cfg.image_branch == {"epochs": 4}


def test_the_agents_drift_reference_follows_the_config(tmp_path):
    for frames in (0, 50):
        flags = _evaluating(_plan(DemoConfig(drift_pool_frames=frames), tmp_path), 0, "sim:175")
        assert flags[flags.index("--drift-pool-frames") + 1] == str(frames)


def test_robots_started_with_the_services_wait_for_the_orchestrator_as_long_as_the_demo(tmp_path):
    flags = _evaluating(_plan(DemoConfig(timeout_s=321.0), tmp_path), 0, "sim:175")
    assert float(flags[flags.index("--orchestrator-wait-s") + 1]) == 321.0


def test_checking_the_inputs_imports_no_torch():
    code = ("import sys; from fleet.demo.run import DemoConfig, _check_inputs; _check_inputs(DemoConfig()); "
            "print('torch' in sys.modules)")
    out = child_processes.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"


def test_the_workers_share_one_folder_of_onnx_templates(tmp_path):
    sup = _RecordingSupervisor()
    _start_services(_plan(DemoConfig(workers=2), tmp_path), sup)
    folders = {a[a.index("--onnx-templates") + 1] for name, a in sup.started.items() if name.startswith("worker")}
    assert folders == {str(tmp_path / "onnx-templates")}


def test_the_responder_answers_the_two_workers_first_jobs_on_two_threads(tmp_path):
    # with one dispatcher the first jobs' proposals (2 x 175 frames) came while a core idled
    sup = _RecordingSupervisor()
    _start_services(_plan(DemoConfig(), tmp_path), sup)
    args = sup.started["tasknet"]
    assert args[args.index("--workers") + 1] == "2"
