"""An upload bundle: a set of files sent as one byte stream in fixed-size chunks, described by a
manifest with the sha256 of every file and of the whole stream.

Zenoh drops messages over its cap silently (``perception_common.transport.zenoh_config.MAX_MESSAGE_SIZE``),
so nothing big travels in one message: the sender sends the manifest first, then chunks of
``chunk_size`` bytes (1 MiB by default, far below the 16 MiB cap), then a commit. The receiver
writes each chunk at its offset (so a retried chunk is harmless) and checks every sha256 before
it looks at the content.

Stream layout: the files' bytes back to back, in manifest order.
Both sides use this module: the robot's upload client builds bundles, the orchestrator checks
and unpacks them.
"""
from __future__ import annotations

import hashlib
import json
import posixpath
from dataclasses import asdict, dataclass, field
from pathlib import Path

from perception_common.private_files import open_private, private_dir

__all__ = ["DEFAULT_CHUNK_SIZE", "MAX_CHUNK_SIZE", "BundleError", "BundleFile", "Manifest", "safe_name",
           "check_manifest", "bundle_from_files", "bundle_from_folder", "iter_chunks",
           "expected_chunk_length", "unpack_stream"]

DEFAULT_CHUNK_SIZE = 1 << 20  # 1 MiB
MAX_CHUNK_SIZE = 4 << 20  # a receiver refuses larger chunks (the Zenoh cap is 16 MiB)


class BundleError(ValueError):
    """A manifest or chunk that cannot be accepted; the message says why."""


@dataclass
class BundleFile:
    name: str  # relative POSIX path, e.g. "images/000001.png"
    size: int
    sha256: str


@dataclass
class Manifest:
    files: list[BundleFile]
    chunk_size: int = DEFAULT_CHUNK_SIZE
    format: str = "coco"  # coco | voc | yolo: how the receiver reads the files
    sha256: str = ""  # of the whole stream
    meta: dict = field(default_factory=dict)  # e.g. {"environment": "dark_corridor"}

    @property
    def total_size(self) -> int:
        return sum(f.size for f in self.files)

    @property
    def n_chunks(self) -> int:
        return max(1, -(-self.total_size // self.chunk_size))

    def to_json(self) -> str:
        d = asdict(self)
        d["total_size"] = self.total_size
        d["n_chunks"] = self.n_chunks
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str | bytes) -> Manifest:
        """Parse a manifest strictly: every malformed field is a BundleError naming it (never a
        TypeError / OverflowError / ZeroDivisionError from the values)."""
        try:
            d = json.loads(text)
        except (ValueError, RecursionError) as e:
            raise BundleError(f"malformed manifest (not JSON: {e})") from None
        if not isinstance(d, dict) or not isinstance(d.get("files"), list):
            raise BundleError("malformed manifest: must be an object with a 'files' list")
        files = []
        for i, f in enumerate(d["files"]):
            if not isinstance(f, dict):
                raise BundleError(f"malformed manifest: files[{i}] must be an object")
            files.append(BundleFile(_text(f, "name", f"files[{i}]"), _count(f, "size", f"files[{i}]"),
                                    _text(f, "sha256", f"files[{i}]")))
        meta = d.get("meta") or {}
        if not isinstance(meta, dict):
            raise BundleError("malformed manifest: 'meta' must be an object")
        chunk_size = _count(d, "chunk_size", "manifest", DEFAULT_CHUNK_SIZE)
        if chunk_size < 1:
            raise BundleError(f"chunk_size {chunk_size} outside 1..{MAX_CHUNK_SIZE} bytes")
        m = cls(files, chunk_size, _text(d, "format", "manifest", "coco"), _text(d, "sha256", "manifest", ""), dict(meta))
        for key in ("total_size", "n_chunks"):
            if key in d and _count(d, key, "manifest") != getattr(m, key):
                raise BundleError(f"manifest {key} {_short(d[key])} does not match its file list ({_short(getattr(m, key))})")
        return m


def _count(d: dict, key: str, where: str, default: int | None = None) -> int:
    """A non-negative integer field (not a bool, not a float such as 1e999)."""
    value = d.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise BundleError(f"malformed manifest: {where}.{key} must be a non-negative integer, got {_short(value)}")
    return value


def _text(d: dict, key: str, where: str, default: str | None = None) -> str:
    value = d.get(key, default)
    if not isinstance(value, str):
        raise BundleError(f"malformed manifest: {where}.{key} must be a string, got {_short(value)}")
    return value


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def safe_name(name: str) -> str:
    """A file name from a manifest, checked to stay inside the upload folder."""
    if not name or "\\" in name or "\x00" in name or name.startswith("/"):
        raise BundleError(f"bad file name {name!r} in manifest")
    norm = posixpath.normpath(name)
    if norm.startswith("..") or norm == "." or norm != name:
        raise BundleError(f"bad file name {name!r} in manifest (must be a plain relative path)")
    return norm


def check_manifest(m: Manifest, max_total: int, max_files: int = 100_000) -> None:
    """Raise BundleError unless ``m`` is well-formed and within limits."""
    if not m.files:
        raise BundleError("empty upload: the manifest lists no files")
    if len(m.files) > max_files:
        raise BundleError(f"upload lists {len(m.files)} files; the limit is {max_files}")
    if not 1 <= m.chunk_size <= MAX_CHUNK_SIZE:
        raise BundleError(f"chunk_size {m.chunk_size} outside 1..{MAX_CHUNK_SIZE} bytes")
    seen = set()
    for f in m.files:
        safe_name(f.name)
        if f.name in seen:
            raise BundleError(f"file {f.name!r} listed twice in the manifest")
        seen.add(f.name)
        if f.size < 0:
            raise BundleError(f"file {f.name!r} has a negative size")
        if len(f.sha256) != 64 or any(c not in "0123456789abcdef" for c in f.sha256):
            raise BundleError(f"file {f.name!r}: sha256 must be 64 lowercase hex digits")
    if m.total_size > max_total:
        raise BundleError(f"upload of {m.total_size / 2**20:.1f} MiB exceeds the limit of {max_total / 2**20:.1f} MiB")
    if len(m.sha256) != 64:
        raise BundleError("manifest has no sha256 of the whole stream")


def bundle_from_files(files: dict[str, bytes], fmt: str, chunk_size: int = DEFAULT_CHUNK_SIZE,
                      meta: dict | None = None) -> tuple[Manifest, bytes]:
    """In-memory files -> (manifest, stream bytes)."""
    entries, parts = [], []
    whole = hashlib.sha256()
    for name, data in files.items():
        entries.append(BundleFile(safe_name(name), len(data), hashlib.sha256(data).hexdigest()))
        parts.append(data)
        whole.update(data)
    return Manifest(entries, chunk_size, fmt, whole.hexdigest(), dict(meta or {})), b"".join(parts)


def bundle_from_folder(folder: str | Path, fmt: str, chunk_size: int = DEFAULT_CHUNK_SIZE,
                       meta: dict | None = None) -> tuple[Manifest, bytes]:
    """Every regular file under ``folder`` (sorted) -> (manifest, stream bytes)."""
    folder = Path(folder)
    files = {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}
    return bundle_from_files(files, fmt, chunk_size, meta)


def iter_chunks(stream: bytes, chunk_size: int):
    """-> (index, bytes) for each chunk; an empty stream still has one (empty) chunk."""
    n = max(1, -(-len(stream) // chunk_size))
    for i in range(n):
        yield i, stream[i * chunk_size:(i + 1) * chunk_size]


def expected_chunk_length(m: Manifest, index: int) -> int:
    if not 0 <= index < m.n_chunks:
        raise BundleError(f"chunk index {index} outside 0..{m.n_chunks - 1}")
    return min(m.chunk_size, m.total_size - index * m.chunk_size)


def unpack_stream(m: Manifest, stream_path: Path, out_dir: Path, block: int = 1 << 20) -> None:
    """Check the stream's sha256 and every file's, then write the files under ``out_dir``.
    Reads ``block`` bytes at a time, so memory does not grow with the upload; on a mismatch the
    files written so far stay in ``out_dir`` (the caller's staging folder, discarded)."""
    size = stream_path.stat().st_size
    if size != m.total_size:
        raise BundleError(f"received {size} bytes, the manifest announced {m.total_size}")
    whole = hashlib.sha256()
    with open(stream_path, "rb") as src:
        for f in m.files:
            path = out_dir / safe_name(f.name)
            private_dir(path.parent, own_existing=False)
            digest = hashlib.sha256()
            with open_private(path, "wb") as dst:
                left = f.size
                while left:
                    part = src.read(min(block, left))
                    if not part:
                        raise BundleError(f"stream ends inside {f.name}")
                    left -= len(part)
                    digest.update(part)
                    whole.update(part)
                    dst.write(part)
            if digest.hexdigest() != f.sha256:
                raise BundleError(f"sha256 of {f.name} does not match the manifest")
    if whole.hexdigest() != m.sha256:
        raise BundleError("sha256 of the received stream does not match the manifest")
