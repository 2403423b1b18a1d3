"""`fleet` console script: noun-verb subcommands (e.g. `fleet tasknet serve`).

Only the module of the noun being run is imported, so each command pays only for what it uses.
Exit codes: 0 ok, 1 runtime failure, 2 usage or bad input (argparse's own convention), and
command-specific codes documented by each noun.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as dist_version

from fleet.cli.config_flags import UsageError

__all__ = ["DISTRIBUTION", "NOUNS", "version", "build_parser", "main"]

DISTRIBUTION = "door-fleet"  # the name in pyproject.toml

# noun -> (module defining register(parser), one-line help)
NOUNS: dict[str, tuple[str, str]] = {
    "sim": ("fleet.cli.sim", "render simulated door environments, export COCO"),
    "tasknet": ("fleet.cli.tasknet", "train, evaluate and serve the built-in TaskNet"),
    "router": ("fleet.cli.router", "run a Zenoh router on loopback"),
    "credentials": ("fleet.cli.credentials", "fleet CA, per-process identities and the router's access rules"),
    "r2snet": ("fleet.cli.r2snet", "pre-train and adapt R2SNet"),
    "samples": ("fleet.cli.samples", "choose recorded frames to label, export them with pre-labels, import the labels"),
    "experiments": ("fleet.cli.experiments", "the R2SNet paper's experiments on simulated environments"),
    "registry": ("adapter_registry.cli", "query and manage the adapter registry"),
    "orchestrator": ("fleet.cli.orchestrator", "run the onboarding orchestrator"),
    "worker": ("fleet.cli.worker", "run an adaptation worker"),
    "agent": ("fleet.cli.agent", "run a robot agent"),
    "demo": ("fleet.cli.demo", "run the simulated fleet demo end to end"),
}


def version() -> str:
    """The installed distribution's version (importlib.metadata), e.g. "0.1.0"."""
    try:
        return dist_version(DISTRIBUTION)
    except PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown (not installed)"


def _global_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--version", action="version", version=f"fleet ({DISTRIBUTION}) {version()}")
    parser.add_argument("--weights-dir", help="folder searched first for weights/<name> defaults "
                        "(sets $FLEET_WEIGHTS_DIR; see perception_common/weights_path.py)")


def _noun_index(argv: list[str]) -> int:
    """Index of the noun: the first argument that is neither an option nor an option's value."""
    i = 0
    while i < len(argv):
        if argv[i] == "--weights-dir":
            i += 2
        elif argv[i].startswith("-"):
            i += 1
        else:
            return i
    return len(argv)


def build_parser(noun: str | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fleet", description="Fleet-scale adaptation orchestrator for robot door detection.")
    _global_options(parser)
    sub = parser.add_subparsers(dest="noun", metavar="NOUN")
    for name, (module, help_text) in NOUNS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == noun:
            importlib.import_module(module).register(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    i = _noun_index(argv)
    noun = argv[i] if i < len(argv) else None
    parser = build_parser(noun if noun in NOUNS else None)
    args = parser.parse_args(argv)
    if args.weights_dir:  # process-wide, inherited by the services a command starts (the demo)
        os.environ["FLEET_WEIGHTS_DIR"] = os.path.abspath(args.weights_dir)
    func = getattr(args, "func", None)
    if func is None:
        (parser if args.noun is None else parser._subparsers._group_actions[0].choices[args.noun]).print_help()  # type: ignore[union-attr]
        return 2
    try:
        return int(func(args) or 0)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
