"""Files and folders only their owner may read or enter: 0600 and 0700, whatever the umask.

Everything the fleet keeps about a robot (the registry database and its WAL / SHM, upload
staging, accepted uploads and adapters in the artifact store, signatures, the agent's caches,
credentials) goes through these helpers. A mode given to ``open`` / ``mkdir`` is only an upper
bound (the umask clears bits from it) and ``Path.mkdir(parents=True)`` gives the parents it
creates the umask's default, so each helper sets the exact mode with ``chmod`` / ``fchmod`` on
what it creates. Existing folders above the ones created here (the current directory, /tmp)
are never touched.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["FILE_MODE", "DIR_MODE", "private_dir", "private_file", "write_private", "open_private"]

FILE_MODE = 0o600
DIR_MODE = 0o700


def private_dir(path: str | Path, *, own_existing: bool = True) -> Path:
    """Create ``path`` and any missing parents with mode 0700 -> ``path``. An existing ``path``
    is set to 0700 too unless ``own_existing`` is False (a folder the caller only puts files in,
    such as the one that holds a database file)."""
    path = Path(path)
    missing = []
    p = path
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    for folder in reversed(missing):
        try:
            folder.mkdir(mode=DIR_MODE)
        except FileExistsError:  # made meanwhile by another process: its mode is set below all the same
            pass
        os.chmod(folder, DIR_MODE)
    if own_existing and not missing:
        os.chmod(path, DIR_MODE)
    return path


def private_file(path: str | Path) -> Path:
    """Make sure ``path`` exists with mode 0600 (created empty if absent) -> ``path``; its
    folder must exist. For files another library writes afterwards (SQLite's database)."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, FILE_MODE)
    try:
        os.fchmod(fd, FILE_MODE)
    finally:
        os.close(fd)
    return path


def open_private(path: str | Path, mode: str = "wb"):
    """``open(path, mode)`` for writing ("wb", "r+b", "ab"), the file created or left 0600."""
    flags = {"wb": os.O_WRONLY | os.O_CREAT | os.O_TRUNC, "ab": os.O_WRONLY | os.O_CREAT | os.O_APPEND,
             "r+b": os.O_RDWR | os.O_CREAT}[mode]
    fd = os.open(path, flags, FILE_MODE)
    try:
        os.fchmod(fd, FILE_MODE)
        return os.fdopen(fd, mode)
    except BaseException:
        os.close(fd)
        raise


def write_private(path: str | Path, data: bytes | str, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (a temporary file beside it, renamed into place),
    mode 0600; the folder is created private if missing -> ``path``."""
    path = Path(path)
    private_dir(path.parent, own_existing=False)
    raw = data.encode() if isinstance(data, str) else bytes(data)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")  # mkstemp: 0600 already
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), FILE_MODE)
            f.write(raw)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
