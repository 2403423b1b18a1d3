"""The fleet commands' side of config flags (perception_common/config.py builds them): bad
settings as UsageError (exit 2), and a service noun's flags and run."""
from __future__ import annotations

import argparse
import sys
from typing import Any

from perception_common.config import add_config_flags, config_from_args
from perception_common.runtime.service_cli import add_service_flags, service_runtime

__all__ = ["UsageError", "config_or_usage_error", "register_service"]


class UsageError(Exception):
    """Bad input on the command line: ``fleet.cli.main`` prints ``error: <message>`` and exits 2."""


def config_or_usage_error(cls: type, args: argparse.Namespace, extra: dict[str, Any] | None = None):
    """``config_from_args``, with a bad file, flag or value raised as UsageError (exit 2)."""
    try:
        return config_from_args(cls, args, extra)
    except (OSError, ValueError, TypeError) as e:
        raise UsageError(str(e)) from e


def register_service(parser: argparse.ArgumentParser, cls: type, run: Any, what: str) -> None:
    """A service noun (`fleet orchestrator`, `fleet worker`): every field of ``cls`` as a flag,
    then ``run(config) -> exit code``. Bad settings exit 2; a failure while running exits 1."""
    add_config_flags(parser, cls)
    add_service_flags(parser)

    def _run(args: argparse.Namespace) -> int:
        config = config_or_usage_error(cls, args)
        try:
            with service_runtime(args, what, getattr(config, "worker_id", None) or None):
                return run(config)
        except Exception as e:  # e.g. no router, registry unreachable
            print(f"error: {what} failed: {type(e).__name__}: {e}", file=sys.stderr)
            return 1

    parser.set_defaults(func=_run)
