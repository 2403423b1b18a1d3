"""One configuration object per component: a dataclass, loadable from a JSON or TOML file and
overridable by command-line flags (flags win over the file, the file over the defaults)."""
from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path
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
