"""One configuration object per component: a dataclass, loadable from a JSON or TOML file and
overridable by command-line flags (flags win over the file, the file over the defaults).

Command-line flags are generated from the dataclass (``add_config_flags``), so every field can
be set from a file (``--config``) and overridden by a flag (``--field-name``).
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
import tomllib
from pathlib import Path
import typing
from typing import Any, TypeVar

T = TypeVar("T")


def load_config(cls: type[T], path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> T:
    """Build ``cls`` (a dataclass) from defaults, then ``path`` (.json or .toml), then
    ``overrides`` (entries whose value is None are ignored, so argparse defaults of None
    leave the file's value alone). Unknown keys are an error, not silently dropped."""
    values: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        text = p.read_text()
        data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
        if not isinstance(data, dict):
            raise ValueError(f"{p}: a config file must hold one object/table")
        values.update(data)
    if overrides:
        values.update({k: v for k, v in overrides.items() if v is not None})
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} setting(s): {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    return cls(**values)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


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
