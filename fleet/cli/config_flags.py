"""Command-line flags generated from a config dataclass, so every field of OrchestratorConfig,
WorkerConfig, AgentConfig and DemoConfig can be set from a file (``--config``) and overridden
by a flag (``--field-name``), with flags winning (``perception_common.config.load_config``).

Types: str / int / float take one value; bool fields get ``--x`` / ``--no-x``; dict and list
fields take JSON text (e.g. ``--adaptation '{"epochs": 5}'``); ``X | None`` fields accept
``none`` for None. Fields in ``REPEATABLE`` (``router``) may be given several times; the values
are joined with commas (zenoh_config reads a comma-separated endpoint list: failover order).
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import re
import sys
import typing
from typing import Any

from perception_common.config import load_config
from perception_common.runtime.service_cli import add_service_flags, service_runtime


def _base_type(hint: Any) -> type:
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if args:
        hint = args[0]
    return typing.get_origin(hint) or hint


def _parser_for(t: type):
    if t in (dict, list):
        def parse(text: str):
            try:
                value = json.loads(text)
            except json.JSONDecodeError as e:
                raise argparse.ArgumentTypeError(f"not JSON: {e}") from None
            if not isinstance(value, t):
                raise argparse.ArgumentTypeError(f"expected a JSON {t.__name__}")
            return value
        return parse

    def parse_scalar(text: str):
        if text.lower() in ("none", "null"):
            return _NONE
        return t(text)
    return parse_scalar


class _NoneValue:
    """Marks an explicit ``none`` on the command line (argparse's None means 'not given')."""


_NONE = _NoneValue()
REPEATABLE = frozenset({"router"})


def field_comments(cls: type) -> dict[str, str]:
    """``name: type = default  # comment`` lines of a dataclass's source -> {name: comment}."""
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    out = {}
    for line in src.splitlines():
        m = re.match(r"\s+(\w+)\s*:[^#]*#\s*(.+)$", line)
        if m:
            out[m.group(1)] = m.group(2).strip()
    return out


def add_config_flags(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = (),
                     help_overrides: dict[str, str] | None = None) -> None:
    parser.add_argument("--config", dest="config_file", help=f"{cls.__name__} file (.json or .toml); flags override it")
    hints = typing.get_type_hints(cls)
    comments = field_comments(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        t = _base_type(hints[f.name])
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)  # type: ignore[misc]
        text = (help_overrides or {}).get(f.name) or comments.get(f.name, "")
        text = f"{text} (default {default!r})".strip().replace("%", "%%")
        if t is bool:
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None, help=text)
        elif f.name in REPEATABLE:
            parser.add_argument(flag, dest=f.name, action="append", default=None, help=f"{text}; repeatable")
        else:
            parser.add_argument(flag, dest=f.name, type=_parser_for(t), default=None, help=text)


class UsageError(Exception):
    """Bad input on the command line: ``fleet.cli.main`` prints ``error: <message>`` and exits 2."""


def config_from_args(cls: type, args: argparse.Namespace, extra: dict[str, Any] | None = None):
    """Defaults <- --config file <- flags (<- ``extra``)."""
    names = {f.name for f in dataclasses.fields(cls)}
    overrides = {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}
    overrides.update({n: ",".join(v) for n, v in overrides.items() if n in REPEATABLE and isinstance(v, list)})
    overrides.update({k: v for k, v in (extra or {}).items() if v is not None})
    cfg = load_config(cls, getattr(args, "config_file", None), {k: v for k, v in overrides.items() if v is not _NONE})
    for k, v in overrides.items():  # explicit "none" on the command line
        if v is _NONE:
            setattr(cfg, k, None)
    return cfg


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
