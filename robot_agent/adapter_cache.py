"""The robot's adapter on disk (last good one) and in memory (hot swap between two frames).

Disk layout under ``folder`` (one robot's cache):

    adapter-v<version>-<sha8>.safetensors   the adapter bytes, as fetched and verified
    onnx/<onnx_sha256>.onnx                 the version's ONNX as fetched (meta "onnx_sha256", signed
                                            with the version: checked again before every load,
                                            robot_agent/adapter_updater.py)
    current.json                            {"version", "sha256", "file", "robot", "meta"}

``current.json`` is replaced atomically after the adapter file is complete, so a crash at any
moment leaves either the old or the new adapter in force, never half of one; the file's sha256
is checked again when it is loaded at start-up (a corrupt cache is ignored, not trusted).

In memory, ``AdapterSlot`` holds the refiner the frame loop uses (the registry's champion, newer
or older than the one before it). A new adapter is fetched and
loaded in a background thread and then *offered*; the frame loop calls ``for_frame()`` at the
start of every frame, which swaps in the offered one. So a swap happens exactly between two
frames, no frame waits for a download, and none is dropped.
"""
from __future__ import annotations

import hashlib
import json
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from perception_common.private_files import private_dir, write_private

__all__ = ["CachedAdapter", "AdapterCache", "Installed", "AdapterSlot"]


@dataclass
class CachedAdapter:
    version: int
    sha256: str
    data: bytes  # safetensors bytes
    meta: dict = field(default_factory=dict)  # "signature", "metrics", "onnx_sha256" (None: the version has no ONNX)
    onnx: bytes | None = None  # the ONNX bytes (from the cache: as on disk, not yet checked against onnx_sha256)


class AdapterCache:
    def __init__(self, folder: str | Path):
        self.folder = Path(folder)

    def load(self) -> CachedAdapter | None:
        """The last good adapter, or None when there is none or it fails its sha256."""
        cur = self.folder / "current.json"
        try:
            info = json.loads(cur.read_text())
            data = (self.folder / info["file"]).read_bytes()
        except (OSError, ValueError, KeyError, TypeError):
            return None
        if hashlib.sha256(data).hexdigest() != info.get("sha256"):
            return None
        meta = dict(info.get("meta") or {})
        return CachedAdapter(int(info["version"]), info["sha256"], data, meta, self._read_onnx(meta.get("onnx_sha256")))

    def onnx_path(self, onnx_sha256: str) -> Path:
        if len(onnx_sha256) != 64 or any(c not in "0123456789abcdef" for c in onnx_sha256):
            raise ValueError(f"not a sha256 digest: {onnx_sha256!r}")
        return self.folder / "onnx" / f"{onnx_sha256}.onnx"

    def _read_onnx(self, onnx_sha256: object) -> bytes | None:
        if not isinstance(onnx_sha256, str):
            return None
        try:
            return self.onnx_path(onnx_sha256).read_bytes()
        except (OSError, ValueError):
            return None

    def drop_onnx(self, onnx_sha256: str) -> None:
        """Remove a cached ONNX file that failed its digest (it is fetched again)."""
        self.onnx_path(onnx_sha256).unlink(missing_ok=True)

    def store(self, adapter: CachedAdapter) -> Path:
        """Write ``adapter`` and make it current; the files of the adapter current before stay
        (a rollback to it switches back without fetching: ``restore``), older ones are removed."""
        if hashlib.sha256(adapter.data).hexdigest() != adapter.sha256:
            raise ValueError("adapter bytes do not match their sha256; not caching")
        private_dir(self.folder)  # the robot's own: 0700, its files 0600, whatever the umask
        before = self._current_files()
        name = f"adapter-v{adapter.version}-{adapter.sha256[:8]}.safetensors"
        write_private(self.folder / name, adapter.data)
        onnx_sha = adapter.meta.get("onnx_sha256")
        if adapter.onnx is not None and isinstance(onnx_sha, str):
            if hashlib.sha256(adapter.onnx).hexdigest() != onnx_sha:
                raise ValueError("ONNX bytes do not match their sha256; not caching")
            write_private(self.onnx_path(onnx_sha), adapter.onnx)
        self._make_current(adapter.version, adapter.sha256, name, adapter.meta, before)
        return self.folder / name

    def _make_current(self, version: int, sha256: str, name: str, meta: dict, before: list[str]) -> None:
        """current.json names adapter file ``name``; the files of ``before`` stay, older ones go."""
        info = {"version": version, "sha256": sha256, "file": name, "meta": meta}
        write_private(self.folder / "current.json", json.dumps(info))
        keep = {name, f"{meta.get('onnx_sha256')}.onnx", *before}
        for p in [*self.folder.glob("adapter-v*.safetensors"), *self.folder.glob("onnx/*.onnx")]:
            if p.name not in keep:
                p.unlink(missing_ok=True)

    def restore(self, version: int, sha256: str, meta: dict) -> bool:
        """Make the adapter ``version`` (``sha256``) current again from its files kept here, with
        ``meta`` (its ONNX: ``meta["onnx_sha256"]``); False when they are gone or fail their
        digests (then nothing changes)."""
        name = f"adapter-v{version}-{sha256[:8]}.safetensors"
        try:
            data = (self.folder / name).read_bytes()
        except OSError:
            return False
        onnx_sha = meta.get("onnx_sha256")
        onnx = self._read_onnx(onnx_sha)
        if hashlib.sha256(data).hexdigest() != sha256 or (isinstance(onnx_sha, str) and (
                onnx is None or hashlib.sha256(onnx).hexdigest() != onnx_sha)):
            return False
        self._make_current(version, sha256, name, meta, self._current_files())  # the files are there: not written again
        return True

    def _current_files(self) -> list[str]:
        """The file names of the current adapter and its ONNX ([] when there is none)."""
        try:
            info = json.loads((self.folder / "current.json").read_text())
            return [str(info["file"]), f"{(info.get('meta') or {}).get('onnx_sha256')}.onnx"]
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return []


@dataclass
class Installed:
    version: int
    sha256: str
    refiner: Any  # whatever the agent refines with (r2snet.refine's model wrapper)
    onnx_sha256: str | None = None  # the signed digest of the ONNX it was loaded from (None: none)


class AdapterSlot:
    """The adapter in force, swapped only at frame boundaries (see module docstring)."""

    def __init__(self, current: Installed | None = None):
        self._current = current
        self._offered: Installed | None = None
        self._lock = threading.Lock()
        self.swaps = 0

    def offer(self, adapter: Installed) -> bool:
        """Offer a loaded adapter; ignored (False) when it is the current/offered one. An older
        version is taken too: the registry's champion is what runs, and a rollback goes down."""
        with self._lock:
            newest = self._offered or self._current
            if newest is not None and adapter.version == newest.version:
                return False
            self._offered = adapter
            return True

    def for_frame(self) -> Installed | None:
        """Called once at the start of each frame: the adapter to use for all of that frame."""
        with self._lock:
            if self._offered is not None:
                self._current, self._offered = self._offered, None
                self.swaps += 1
            return self._current

    @property
    def version(self) -> int | None:
        with self._lock:
            newest = self._offered or self._current
            return None if newest is None else newest.version
