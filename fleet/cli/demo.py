"""`fleet demo`: the simulated fleet end to end on loopback (fleet/demo/run.py)."""
from __future__ import annotations

import argparse

from fleet.cli.config_flags import config_or_usage_error
from fleet.demo.run import DemoConfig, run_demo
from perception_common.config import add_config_flags

__all__ = ["register"]


def register(parser: argparse.ArgumentParser) -> None:
    add_config_flags(parser, DemoConfig)
    parser.add_argument("--json", action="store_true", help="print the results as one JSON document (progress goes to stderr)")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    return run_demo(config_or_usage_error(DemoConfig, args), as_json=args.json)
