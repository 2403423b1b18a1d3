"""Where weight files are found, in a checkout and in an installed wheel.

Defaults name weights the way the checkout lays them out: ``weights/<name>`` (e.g.
``weights/tasknet_general.safetensors``). Such a path is looked up, first hit wins, in:

1. ``$FLEET_WEIGHTS_DIR/<name>`` (set by ``fleet --weights-dir DIR``): an explicit choice;
2. ``weights/<name>`` under the current directory (a checkout, or a folder where
   `fleet tasknet train` / `fleet r2snet pretrain` wrote their defaults);
3. the weights shipped inside the installed package (``perception_common/bundled_weights/``,
   copied there by setup.py when the wheel is built);
4. ``weights/<name>`` of the source tree this module comes from (an editable install run
   from elsewhere).

Any other path (absolute, or not under ``weights/``) means exactly that file. When nothing is
found the path comes back unchanged, so the caller's "not found" message names what was asked.
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["ENV_DIR", "DEFAULT_FOLDER", "BUNDLED_DIR", "SOURCE_TREE_DIR", "weights_dirs", "resolve_weights", "default_pretrained_path"]

ENV_DIR = "FLEET_WEIGHTS_DIR"
DEFAULT_FOLDER = "weights"
BUNDLED_DIR = Path(__file__).resolve().parent / "bundled_weights"
SOURCE_TREE_DIR = Path(__file__).resolve().parents[1] / DEFAULT_FOLDER


def weights_dirs() -> list[Path]:
    """The folders searched for a ``weights/<name>`` path, in order."""
    dirs = [Path(os.environ[ENV_DIR])] if os.environ.get(ENV_DIR) else []
    return dirs + [Path.cwd() / DEFAULT_FOLDER, BUNDLED_DIR, SOURCE_TREE_DIR]


def resolve_weights(path: str | Path) -> Path:
    """``path`` -> the file to load (see the module docstring for the search order)."""
    p = Path(path)
    if p.is_absolute() or len(p.parts) != 2 or p.parts[0] != DEFAULT_FOLDER:
        return p
    for folder in weights_dirs():
        candidate = folder / p.name
        if candidate.is_file():
            return candidate
    return p


def default_pretrained_path() -> Path:
    """weights/r2snet_pretrained.safetensors, found as the module docstring says (checkout,
    $FLEET_WEIGHTS_DIR or the installed wheel); env R2SNET_PRETRAINED overrides."""
    env = os.environ.get("R2SNET_PRETRAINED")
    return Path(env) if env else resolve_weights("weights/r2snet_pretrained.safetensors")
