"""Artifact stores: where adapter weights (safetensors files) live, addressed by sha256.

``ArtifactStore`` is the interface (five methods); ``DatabaseArtifactStore``
(adapter_registry/db_artifacts.py) keeps blobs in the registry database, so hosts share them
with no shared folder (``adapter_registry.opening.open_artifact_store`` picks one from a
setting); ``LocalArtifactStore``
is a content-addressed directory:
``ROOT/sha256/ab/abcdef....safetensors``. Writes are atomic (temporary file in the same
filesystem, fsync, rename, fsync of the directory), so a crash leaves either the whole file or
nothing. Every read re-hashes the bytes and raises ``ArtifactCorruptError`` on a mismatch.
"""
from __future__ import annotations

import hashlib
import json
import os
import struct
import tempfile
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from adapter_registry.errors import ArtifactCorruptError, ArtifactMissingError, InvalidArtifact, InvalidInput
from perception_common.private_files import private_dir

__all__ = ["ArtifactInfo", "ArtifactStore", "LocalArtifactStore", "check_digest", "check_safetensors",
           "MAX_SAFETENSORS_HEADER"]

MAX_SAFETENSORS_HEADER = 100 * 1024 * 1024  # the safetensors format's own limit


@dataclass(frozen=True)
class ArtifactInfo:
    sha256: str
    size: int
    uri: str


def check_safetensors(data: bytes) -> None:
    """Cheap structural check without loading tensors: 8-byte little-endian header length,
    a JSON object header, and every tensor's data_offsets inside the file."""
    if len(data) < 8:
        raise InvalidArtifact("artifact is not a safetensors file (shorter than its 8-byte header length)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > MAX_SAFETENSORS_HEADER or 8 + n > len(data):
        raise InvalidArtifact("artifact is not a safetensors file (header length past the end of the file)")
    try:
        header = json.loads(data[8:8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidArtifact(f"artifact is not a safetensors file (header is not JSON: {exc})") from None
    if not isinstance(header, dict):
        raise InvalidArtifact("artifact is not a safetensors file (header is not a JSON object)")
    body = len(data) - 8 - n
    for name, info in header.items():
        if name == "__metadata__":
            continue
        offsets = info.get("data_offsets") if isinstance(info, dict) else None
        if not (isinstance(offsets, list) and len(offsets) == 2 and 0 <= offsets[0] <= offsets[1] <= body):
            raise InvalidArtifact(f"artifact is not a safetensors file (tensor {name!r} has bad data_offsets)")


class ArtifactStore(ABC):
    """Content-addressed blob store. Blobs are immutable: the same bytes always get the same
    key, so putting a blob twice is free and deleting needs the caller's reference count."""

    @abstractmethod
    def put(self, data: bytes) -> ArtifactInfo:
        """Store ``data`` (idempotent) and return its digest, size and location."""

    @abstractmethod
    def get(self, sha256: str) -> bytes:
        """The verified bytes; raises ArtifactMissingError / ArtifactCorruptError."""

    @abstractmethod
    def exists(self, sha256: str) -> bool: ...

    @abstractmethod
    def delete(self, sha256: str) -> int:
        """Remove the blob; returns the bytes freed (0 if it was not there)."""

    @abstractmethod
    def iter_blobs(self) -> Iterator[tuple[str, int, float]]:
        """Every stored blob as (sha256, size, age in seconds), for garbage collection."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release connections (a folder has none)."""


def check_digest(sha256: str) -> str:
    if len(sha256) != 64 or any(c not in "0123456789abcdef" for c in sha256):
        raise InvalidInput(f"not a sha256 hex digest: {sha256!r}")
    return sha256


class LocalArtifactStore(ArtifactStore):
    SUFFIX = ".safetensors"

    def __init__(self, root: str | os.PathLike[str]):
        self.root = Path(root).resolve()
        self._blobs = self.root / "sha256"
        self._tmp = self.root / "tmp"

    def path(self, sha256: str) -> Path:
        check_digest(sha256)
        return self._blobs / sha256[:2] / f"{sha256}{self.SUFFIX}"

    def put(self, data: bytes) -> ArtifactInfo:
        digest = hashlib.sha256(data).hexdigest()
        dest = self.path(digest)
        info = ArtifactInfo(digest, len(data), dest.as_uri())
        if dest.exists():
            try:
                self.get(digest)
                os.utime(dest)  # "recently used": gc's grace period covers an in-flight registration
                return info
            except ArtifactCorruptError:
                pass  # a damaged copy: overwrite it with the good bytes below
        private_dir(dest.parent)  # robots' uploads and adapters: 0700 folders, 0600 files (mkstemp's mode)
        private_dir(self._tmp)
        fd, tmp_name = tempfile.mkstemp(dir=self._tmp, prefix=digest[:12], suffix=".part")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp_name, dest)  # atomic within one filesystem (tmp/ lives under root)
        except BaseException:
            Path(tmp_name).unlink(missing_ok=True)
            raise
        _fsync_dir(dest.parent)
        return info

    def get(self, sha256: str) -> bytes:
        path = self.path(sha256)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise ArtifactMissingError(sha256, f"missing from {self.root}") from None
        actual = hashlib.sha256(data).hexdigest()
        if actual != sha256:
            raise ArtifactCorruptError(sha256, f"corrupt: {path} hashes to {actual} ({len(data)} bytes)")
        return data

    def exists(self, sha256: str) -> bool:
        return self.path(sha256).exists()

    def delete(self, sha256: str) -> int:
        path = self.path(sha256)
        try:
            size = path.stat().st_size
            path.unlink()
        except FileNotFoundError:
            return 0
        return size

    def iter_blobs(self) -> Iterator[tuple[str, int, float]]:
        if not self._blobs.exists():
            return
        now = time.time()
        for sub in sorted(self._blobs.iterdir()):
            for p in sorted(sub.glob(f"*{self.SUFFIX}")):
                try:
                    st = p.stat()
                except FileNotFoundError:
                    continue
                yield p.name[: -len(self.SUFFIX)], st.st_size, now - st.st_mtime


def _fsync_dir(path: Path) -> None:
    """Make the rename itself durable (POSIX: the directory entry lives in the directory)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
