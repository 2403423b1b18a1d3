"""`fleet orchestrator`: accept onboarding uploads, queue adaptation jobs, publish job status,
serve adapters (fleet/orchestrator.py). Every OrchestratorConfig field is a flag."""
from __future__ import annotations

import argparse
import sys


def register(parser: argparse.ArgumentParser) -> None:
    from fleet.config_flags import add_config_flags
    from fleet.orchestrator import OrchestratorConfig

    add_config_flags(parser, OrchestratorConfig)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import logging

    from fleet.config_flags import config_from_args
    from fleet.orchestrator import OrchestratorConfig, run

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        config = config_from_args(OrchestratorConfig, args)
    except (OSError, ValueError, TypeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        return run(config)
    except Exception as e:  # e.g. no router, registry unreachable
        print(f"error: orchestrator failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
