"""One path from a config dataclass to a process's settings (perception_common/config.py): every
field of every service and experiment config is a flag of its command with the field's help
text, a file and flags combine (flags win), and a bad value is refused with exit 2, naming the
field, whether it came from a flag or a file."""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import pytest

from cloud_tasknet.responder import ResponderConfig
from fleet.cli.main import build_parser, main
from fleet.cli.router import RouterConfig
from fleet.demo.run import DemoConfig
from fleet.experiments.anchored_prior import AnchoredPriorConfig
from fleet.experiments.paper import ExperimentConfig
from fleet.experiments.selection import SelectionExperimentConfig
from fleet.experiments.yardstick import YardstickConfig
from fleet.labelling.export import ExportConfig
from fleet.labelling.importing import ImportConfig
from fleet.labelling.selection import SelectionConfig
from fleet.pipelines.r2snet_pretrain import PretrainConfig
from fleet.services.orchestrator import OrchestratorConfig
from fleet.services.worker import WorkerConfig
from perception_common.config import (
    CHOICES,
    ConfigError,
    add_config_flags,
    config_from_args,
    field_help,
    flag_name,
    load_config,
    setting,
)
from r2snet.adaptation import AdaptationConfig
from robot_agent.agent_config import AgentConfig

# command words -> the config dataclass every one of whose fields is a flag of that command
COMMANDS = [
    (("agent",), AgentConfig),
    (("tasknet", "serve"), ResponderConfig),
    (("orchestrator",), OrchestratorConfig),
    (("worker",), WorkerConfig),
    (("router",), RouterConfig),
    (("demo",), DemoConfig),
    (("experiments", "run"), ExperimentConfig),
    (("experiments", "yardstick"), YardstickConfig),
    (("experiments", "anchored-prior"), AnchoredPriorConfig),
    (("experiments", "selection"), SelectionExperimentConfig),
    (("samples", "select"), SelectionConfig),
    (("samples", "export"), ExportConfig),
    (("samples", "import"), ImportConfig),
    (("r2snet", "pretrain"), PretrainConfig),
    (("r2snet", "adapt"), AdaptationConfig),
]
COMMAND_IDS = [" ".join(words) for words, _ in COMMANDS]
# what a command needs besides its config's flags
REQUIRED_ARGS = {("r2snet", "adapt"): ["samples/", "--out", "adapter.safetensors"], ("samples", "select"): ["recording/"],
                 ("samples", "export"): ["recording/"], ("samples", "import"): ["annotations.xml"]}


def command_parser(words: tuple[str, ...]) -> argparse.ArgumentParser:
    """The parser of `fleet WORDS...` as the console script builds it."""
    parser = build_parser(words[0])
    for word in words:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[word]
    return parser


@pytest.mark.parametrize("words, cls", COMMANDS, ids=COMMAND_IDS)
def test_every_field_is_a_flag_with_its_help(words, cls) -> None:
    actions = {a.dest: a for a in command_parser(words)._actions}
    assert actions["config_file"].option_strings == ["--config"]
    for f in dataclasses.fields(cls):
        assert field_help(f), f"{cls.__name__}.{f.name} has no help text"
        assert f.name in actions, f"{cls.__name__}.{f.name} has no flag in `fleet {' '.join(words)}`"
        action = actions[f.name]
        assert flag_name(f) in action.option_strings
        assert action.help.startswith(field_help(f).replace("%", "%%")), (f.name, action.help)


@pytest.mark.parametrize("words, cls", COMMANDS, ids=COMMAND_IDS)
def test_a_file_of_every_field_rebuilds_the_config(words, cls, tmp_path) -> None:
    """Every field loads from a file: a JSON file of the defaults gives the default config."""
    defaults = cls()
    f = tmp_path / "config.json"
    f.write_text(json.dumps(dataclasses.asdict(defaults)))
    argv = ["--config", str(f), *REQUIRED_ARGS.get(words, [])]
    assert config_from_args(cls, command_parser(words).parse_args(argv)) == defaults


def test_file_then_flags_round_trip(tmp_path) -> None:
    f = tmp_path / "worker.toml"
    f.write_text('lease_seconds = 30.0\npoll_s = 2.0\nmax_jobs = 4\nrouter = "tcp/127.0.0.1:7001"\nadaptation = {epochs = 5}\n')
    args = command_parser(("worker",)).parse_args(
        ["--config", str(f), "--poll-s", "3", "--max-jobs", "none", "--router", "tcp/127.0.0.1:7002",
         "--router", "tcp/127.0.0.1:7003", "--gate", "always"])
    cfg = config_from_args(WorkerConfig, args)
    assert cfg == dataclasses.replace(WorkerConfig(), lease_seconds=30.0, poll_s=3.0, max_jobs=None, gate="always",
                                      router="tcp/127.0.0.1:7002,tcp/127.0.0.1:7003", adaptation={"epochs": 5})
    # the file's values come back from a file written from the config
    again = tmp_path / "again.json"
    again.write_text(json.dumps(dataclasses.asdict(cfg)))
    assert load_config(WorkerConfig, again) == cfg


@pytest.mark.parametrize("argv, field", [
    (["worker", "--lease-seconds", "0"], "WorkerConfig.lease_seconds"),
    (["worker", "--gate", "sometimes"], "WorkerConfig.gate"),
    (["orchestrator", "--max-open-uploads", "0"], "OrchestratorConfig.max_open_uploads"),
    (["tasknet", "serve", "--max-queue-wait-ms", "0"], "ResponderConfig.max_queue_wait_ms"),
    (["tasknet", "serve", "--responder-id", "bad/id"], "ResponderConfig.responder_id"),
    (["agent", "--robot", "r1", "--nms-iou", "2"], "AgentConfig.nms_iou"),
    (["agent", "--robot", "bad/id"], "AgentConfig.robot_id"),
    (["router", "--lease-ms", "0"], "RouterConfig.lease_ms"),
    (["router", "--listen", "udp/127.0.0.1:1"], "RouterConfig.listen"),
    (["demo", "--robots", "0"], "DemoConfig.robots"),
])
@pytest.mark.usefixtures("record_zenoh_sessions")  # should one of them connect after all
def test_a_bad_flag_value_exits_2_naming_the_field(argv, field, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and field in err, err


@pytest.mark.parametrize("words, text, field", [
    (("worker",), 'heartbeat_s = "often"\n', "WorkerConfig.heartbeat_s must be float"),
    (("orchestrator",), "min_samples = 2.5\n", "OrchestratorConfig.min_samples must be int"),
    (("tasknet", "serve"), "workers = true\n", "ResponderConfig.workers must be int"),
    (("agent",), 'robot_id = "r1"\nframes = "ten"\n', "AgentConfig.frames must be int or None"),
])
@pytest.mark.usefixtures("record_zenoh_sessions")
def test_a_bad_file_value_exits_2_naming_the_field(words, text, field, tmp_path, capsys) -> None:
    f = tmp_path / "config.toml"
    f.write_text(text)
    assert main([*words, "--config", str(f)]) == 2
    assert field in capsys.readouterr().err


def test_tuple_fields_take_several_values(tmp_path) -> None:
    args = command_parser(("experiments", "run")).parse_args(
        ["--envs", "e1_dark_corridor", "e2_wood_apartment", "--env-file", "a.json", "--env-file", "b.json",
         "--fractions", "0.25", "0.5", "--ks", "10", "30", "--no-ablation"])
    cfg = config_from_args(ExperimentConfig, args)
    assert (cfg.envs, cfg.env_files, cfg.fractions, cfg.ks, cfg.ablation) == (
        ("e1_dark_corridor", "e2_wood_apartment"), ("a.json", "b.json"), (0.25, 0.5), (10, 30), False)
    pretrain = command_parser(("r2snet", "pretrain"))
    cfg = config_from_args(PretrainConfig, pretrain.parse_args(["--only", "bfnet", "r2snet", "--image-size", "60", "80"]))
    assert (cfg.only, cfg.image_size) == (("bfnet", "r2snet"), (60, 80))
    with pytest.raises(SystemExit):  # argparse: invalid choice
        pretrain.parse_args(["--only", "everything"])


def test_a_config_built_in_code_is_checked_the_same_way() -> None:
    with pytest.raises(ConfigError, match="WorkerConfig.gate must be one of yardstick, always"):
        WorkerConfig(gate="sometimes")
    with pytest.raises(ConfigError, match="ResponderConfig.queue_size must be >= 1, got 0"):
        ResponderConfig(queue_size=0)
    with pytest.raises(ConfigError, match="unknown ResponderConfig setting"):
        load_config(ResponderConfig, None, {"queue": 3})


CHOICE_FIELDS = [(cls, f.name) for _, cls in COMMANDS for f in dataclasses.fields(cls) if f.metadata.get(CHOICES)]


@pytest.mark.parametrize("cls, name", CHOICE_FIELDS, ids=[f"{c.__name__}.{n}" for c, n in CHOICE_FIELDS])
def test_a_file_value_outside_a_fields_choices_is_refused(cls, name) -> None:
    """The choices a field declares hold for a file's value as for its flag (check_types)."""
    tuple_field = isinstance(getattr(cls(), name), tuple)
    with pytest.raises(ConfigError, match=f"{cls.__name__}.{name} must be {'among' if tuple_field else 'one of'} "):
        load_config(cls, None, {name: ["not-a-choice"] if tuple_field else "not-a-choice"})


@dataclasses.dataclass
class _Endpoints:
    router: str | None = setting(None, "endpoints", repeatable=True)
    name: str = setting("x", "a 100% name", flag="--label")


def test_repeatable_and_renamed_flags() -> None:
    p = argparse.ArgumentParser()
    add_config_flags(p, _Endpoints)
    cfg = config_from_args(_Endpoints, p.parse_args(["--router", "tcp/a:1", "--router", "tcp/b:2,tcp/c:3", "--label", "y"]))
    assert (cfg.router, cfg.name) == ("tcp/a:1,tcp/b:2,tcp/c:3", "y")
    assert "a 100% name" in p.format_help()


def test_one_default_registry(monkeypatch) -> None:
    """`fleet orchestrator`, `fleet worker` and `fleet registry` open the same registry and the
    same artifacts unless told otherwise."""
    # lazy: loads SQLAlchemy, as `fleet registry` does
    from adapter_registry import DEFAULT_URL
    from adapter_registry.opening import default_artifact_root, default_url

    monkeypatch.delenv("FLEET_REGISTRY_URL", raising=False)
    monkeypatch.delenv("FLEET_ARTIFACT_ROOT", raising=False)
    assert WorkerConfig().registry_url == OrchestratorConfig().registry_url == default_url() == DEFAULT_URL
    assert default_artifact_root(DEFAULT_URL) == Path(WorkerConfig().artifact_root) == Path(OrchestratorConfig().artifact_root)


def test_the_shipped_config_files_load() -> None:
    """configs/ (README: `fleet r2snet pretrain --config configs/r2snet_pretrain.json`)."""
    root = Path(__file__).resolve().parents[1] / "configs"
    assert load_config(PretrainConfig, root / "r2snet_pretrain.json").image_size == (120, 160)
