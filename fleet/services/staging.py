"""Start-up cleanup of the orchestrator's upload staging area (``<upload_root>/.staging``).

Uploads in progress live only in the orchestrator's memory (``fleet.services.uploads``), so an
orchestrator that starts has none: whatever ``.staging`` holds was left by one that died while
receiving or committing an upload (measured: 52 MB, 203 files from one killed commit) and
would otherwise stay for ever. Accepted uploads live outside ``.staging``
(``<upload_root>/<robot>/<upload_id>``, moved there by one rename) and are never touched.
One orchestrator per upload root (the layout fleet.services.uploads documents).
"""
from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

__all__ = ["STAGING", "StagingCleanup", "clean_staging"]

log = logging.getLogger("fleet.services.staging")

STAGING = ".staging"


@dataclass(frozen=True)
class StagingCleanup:
    entries: int  # top-level entries removed (one folder per abandoned upload)
    files: int
    bytes: int


def _size(path: Path) -> tuple[int, int]:
    """(files, bytes) under ``path``, symlinks counted but not followed."""
    if path.is_symlink() or not path.is_dir():
        return 1, path.lstat().st_size
    files = size = 0
    for dirpath, _dirs, names in os.walk(path):
        for n in names:
            try:
                size += (Path(dirpath) / n).lstat().st_size
                files += 1
            except OSError:
                pass
    return files, size


def clean_staging(upload_root: str | Path) -> StagingCleanup:
    """Remove everything in ``upload_root/.staging`` (kept, empty); nothing else is touched.
    Symlinks are removed, never followed."""
    staging = Path(upload_root) / STAGING
    entries = files = size = 0
    if not staging.is_dir():
        return StagingCleanup(0, 0, 0)
    for entry in list(staging.iterdir()):
        try:
            f, b = _size(entry)
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        except OSError as e:  # one unremovable entry must not stop the start-up
            log.warning("could not remove stale staging entry %s: %s", entry.name, e)
            continue
        entries, files, size = entries + 1, files + f, size + b
    return StagingCleanup(entries, files, size)
