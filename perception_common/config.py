"""One configuration object per component: a dataclass whose fields carry their flag's help text,
loadable from a JSON or TOML file and overridable by command-line flags (flags win over the
file, the file over the defaults), checked in its ``__post_init__``.

The one path from a config dataclass to a process's settings:

- fields are declared with ``setting(default, "help text")`` (``dataclasses.field`` with the
  help in ``metadata["help"]``);
- ``add_config_flags(parser, cls)`` turns every field into a flag ``--field-name``, plus
  ``--config FILE``;
- ``config_from_args(cls, args)`` reads the file, applies the flags given and builds the
  dataclass; ``load_config(cls, path, overrides)`` does the same without argparse;
- the dataclass's ``__post_init__`` calls ``check_types`` and its own rules and raises
  ``ConfigError`` naming the field, so a config built in code, from a file or from flags is
  checked the same way; the commands print it and exit 2.

Flag types: str / int / float take one value; bool fields get ``--x`` / ``--no-x``; dict and
list fields take JSON text (e.g. ``--adaptation '{"epochs": 5}'``); ``X | None`` fields accept
``none`` for None; ``tuple[X, ...]`` fields take one or more values (``--ks 10 30``). A field
declared ``repeatable`` may be given several times: a string's values are joined with commas
(the Zenoh endpoints: zenoh_config reads a comma-separated list, in failover order), a tuple's
are collected.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import tomllib
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

__all__ = ["T", "HELP", "REPEATABLE", "FLAG", "CHOICES", "ConfigError", "setting", "field_help",
           "check_types", "require", "require_valid", "read_config_file", "build_config", "load_config",
           "flag_name", "add_config_flags", "config_from_args"]

T = TypeVar("T")
HELP = "help"
REPEATABLE = "repeatable"
FLAG = "flag"
CHOICES = "choices"


class ConfigError(ValueError):
    """A setting whose value is not allowed; the message starts with ``<Config>.<field>``."""


def setting(default: Any = dataclasses.MISSING, help_text: str = "", *, factory: Callable[[], Any] | Any = dataclasses.MISSING,
            repeatable: bool = False, flag: str = "", choices: tuple = ()) -> Any:
    """A dataclass field with the help text of its flag (``factory`` for a mutable default;
    ``repeatable``: the flag may be given several times, its values joined with commas (a tuple
    field: collected); ``flag``: the flag's spelling when it is not ``--field-name``;
    ``choices``: the values allowed, each one for a tuple field: its flag's choices, and checked
    by ``check_types``)."""
    metadata = {HELP: help_text, REPEATABLE: repeatable, FLAG: flag, CHOICES: choices}
    if factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def field_help(f: dataclasses.Field) -> str:
    return str(f.metadata.get(HELP, ""))


def _allowed_types(hint: Any) -> tuple[tuple[type, ...], bool]:
    """A field's annotation -> (the types its value may have, whether None is allowed)."""
    args = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    allowed = tuple(typing.get_origin(a) or a for a in args if a is not type(None))
    if float in allowed:  # a file's `fps = 3` is a float setting
        allowed += (int,)
    if tuple in allowed:  # JSON and TOML have lists only; the dataclass makes it a tuple
        allowed += (list,)
    return allowed, type(None) in args


def check_types(cfg: Any) -> None:
    """Every field of the dataclass ``cfg`` holds a value of its annotated type, and one of its
    ``choices`` where it declares them (each item, for a tuple), else ConfigError naming the
    field: a file's ``workers = "3"`` fails at load, not at the first request, and a file's
    value is held to the choices its flag is."""
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        allowed, optional = _allowed_types(hints[f.name])
        if value is None and optional or Any in allowed:
            continue
        if isinstance(value, bool) and bool not in allowed or not isinstance(value, allowed):
            names = " or ".join(t.__name__ for t in allowed if t is not int or float not in allowed) + (" or None" if optional else "")
            raise ConfigError(f"{type(cfg).__name__}.{f.name} must be {names}, got {value!r}")
        choices = f.metadata.get(CHOICES)
        if choices and isinstance(value, tuple | list):
            require(cfg, f.name, all(v in choices for v in value), f"must be among {', '.join(choices)}")
        elif choices:
            require(cfg, f.name, value in choices, f"must be one of {', '.join(choices)}")


def require(cfg: Any, name: str, ok: bool, rule: str) -> None:
    """ConfigError ``<Config>.<name> <rule>, got <value>`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"{type(cfg).__name__}.{name} {rule}, got {getattr(cfg, name)!r}")


def require_valid(cfg: Any, name: str, check: Callable[[Any], Any]) -> None:
    """``check(value)`` of another module; its ValueError as the ConfigError naming the field."""
    try:
        check(getattr(cfg, name))
    except ValueError as e:
        raise ConfigError(f"{type(cfg).__name__}.{name}: {e}") from None


def read_config_file(path: str | Path) -> dict[str, Any]:
    """A .toml or .json file holding one table/object -> its settings."""
    p = Path(path)
    text = p.read_text()
    try:
        data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{p}: not valid {'TOML' if p.suffix == '.toml' else 'JSON'} ({e})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: a config file must hold one object/table")
    return data


def build_config(cls: type[T], values: dict[str, Any]) -> T:
    """``cls(**values)``; unknown keys are a ConfigError, not silently dropped."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} setting(s): {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    return cls(**values)


def load_config(cls: type[T], path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> T:
    """Build ``cls`` (a dataclass) from defaults, then ``path`` (.json or .toml), then
    ``overrides`` (entries whose value is None are ignored, so argparse defaults of None
    leave the file's value alone)."""
    values = read_config_file(path) if path is not None else {}
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return build_config(cls, values)


# -- flags ---------------------------------------------------------------------------------------
class _NoneValue:
    """Marks an explicit ``none`` on the command line (argparse's None means 'not given')."""


_NONE = _NoneValue()


def _flag_type(hint: Any) -> type:
    allowed, _ = _allowed_types(hint)
    return allowed[0]


def _parser_for(t: type) -> Callable[[str], Any]:
    if t in (dict, list):
        def parse_json(text: str) -> Any:
            try:
                value = json.loads(text)
            except json.JSONDecodeError as e:
                raise argparse.ArgumentTypeError(f"not JSON: {e}") from None
            if not isinstance(value, t):
                raise argparse.ArgumentTypeError(f"expected a JSON {t.__name__}")
            return value
        return parse_json

    def parse_scalar(text: str) -> Any:
        if text.lower() in ("none", "null"):
            return _NONE
        return t(text)
    parse_scalar.__name__ = t.__name__  # argparse names it: "invalid int value: 'ten'"
    return parse_scalar


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else None


def flag_name(f: dataclasses.Field) -> str:
    return f.metadata.get(FLAG) or "--" + f.name.replace("_", "-")


def _tuple_items(hint: Any) -> tuple[type, int | str] | None:
    """``tuple[X, ...]`` -> (X, "+"), ``tuple[X, X]`` -> (X, 2); None for other annotations."""
    members = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    args = next((typing.get_args(m) for m in members if typing.get_origin(m) is tuple), None)
    if not args:
        return None
    return (args[0], "+") if len(args) == 2 and args[1] is Ellipsis else (args[0], len(args))


def add_config_flags(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = ()) -> None:
    """``--config FILE`` and one flag per field of ``cls`` not in ``skip`` (argparse default
    None: a flag not given leaves the file's value or the field's default)."""
    parser.add_argument("--config", dest="config_file", metavar="FILE", help=f"{cls.__name__} file (.json or .toml); flags override it")
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        t, items = _flag_type(hints[f.name]), _tuple_items(hints[f.name])
        text = f"{field_help(f)} (default {_default(f)!r})".strip().replace("%", "%%")
        common: dict[str, Any] = {"dest": f.name, "default": None, "help": text}
        if f.metadata.get(CHOICES):
            common["choices"] = f.metadata[CHOICES]
        if t is bool:
            parser.add_argument(flag_name(f), action=argparse.BooleanOptionalAction, **common)
        elif items is not None and not f.metadata.get(REPEATABLE):  # a tuple: several values after the flag
            parser.add_argument(flag_name(f), type=items[0], nargs=items[1], **common)
        elif f.metadata.get(REPEATABLE):  # one value each time; a tuple collects them
            parser.add_argument(flag_name(f), action="append", type=items[0] if items else str,
                                **{**common, "help": f"{text}; repeatable"})
        else:
            parser.add_argument(flag_name(f), type=_parser_for(t), **common)


def config_from_args(cls: type[T], args: argparse.Namespace, extra: dict[str, Any] | None = None) -> T:
    """Defaults <- ``--config`` file <- flags given (<- ``extra``, entries of None ignored)."""
    path = getattr(args, "config_file", None)
    values = read_config_file(path) if path is not None else {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        value = getattr(args, f.name, None)
        if value is None:
            continue
        if isinstance(value, list):  # a tuple field's values, or a repeated flag's
            value = tuple(value) if _tuple_items(hints[f.name]) else ",".join(value)
        values[f.name] = None if value is _NONE else value
    values.update({k: v for k, v in (extra or {}).items() if v is not None})
    return build_config(cls, values)
