"""`fleet demo`: the simulated fleet end to end on loopback (fleet/demo/run.py)."""
from __future__ import annotations

import argparse
import sys


def register(parser: argparse.ArgumentParser) -> None:
    from fleet.cli.config_flags import add_config_flags
    from fleet.demo.run import DemoConfig

    add_config_flags(parser, DemoConfig)
    parser.add_argument("--json", action="store_true", help="print the results as one JSON document (progress goes to stderr)")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from fleet.cli.config_flags import config_from_args
    from fleet.demo.run import DemoConfig, run_demo

    try:
        config = config_from_args(DemoConfig, args)
    except (OSError, ValueError, TypeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return run_demo(config, as_json=args.json)
