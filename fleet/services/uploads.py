"""The orchestrator's side of onboarding uploads, without Zenoh: open an upload from its
manifest, write chunks, and on commit check everything and store the samples atomically.

Layout under ``root`` (one folder per robot, one per accepted upload):

    root/.staging/<upload_id>/stream      chunks written at their offsets while receiving
    root/.staging/<upload_id>/files/...   the unpacked files, checked (sha256, samples)
    root/<robot>/<upload_id>/annotations.json + images/   the accepted samples, always COCO

A folder under ``root/<robot>/`` appears only by one ``os.replace`` of a complete, validated
folder, so nobody sees half an upload, and a rejected upload leaves nothing there. The
orchestrator then copies it into the artifact store, where workers read it
(fleet/services/upload_blobs.py), and removes the folder.

Limits: the whole upload (``max_upload_bytes``), each image file (``image_limits.max_bytes``,
refused at ``begin`` from the manifest, before a byte is sent) and each image's pixel count
(``image_limits.max_pixels``, read from its header at commit, before it is decoded). The
commit reads, checks and re-writes one sample at a time, so its memory does not grow with the
number of images. Error messages name files relative to the upload, never a server path.
"""
from __future__ import annotations

import shutil
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from perception_common.images import ImageLimits
from perception_common.sample_formats import FORMATS, IMAGE_EXTENSIONS, iter_samples
from perception_common.samples import CocoWriter, Sample, SampleError, read_coco
from perception_common.transport import keys, wire
from perception_common.transport.bundle import (
    BundleError,
    Manifest,
    check_manifest,
    expected_chunk_length,
    unpack_stream,
)

__all__ = ["UploadRefused", "Accepted", "MAX_ANNOTATION_FILE_BYTES", "STORED_IMAGE_LIMITS",
           "read_accepted", "UploadStore"]


class UploadRefused(wire.CodedError, ValueError):
    """An upload refused; ``code`` is short and stable (for clients), the message is for people.
    The orchestrator answers it with the wire message ``UploadError`` (same code and message)."""

    MAX_MESSAGE = 2000  # characters; the wire's UploadError allows 4096

    def __init__(self, code: str, message: str):
        super().__init__(code, message if len(message) <= self.MAX_MESSAGE else message[: self.MAX_MESSAGE - 3] + "...")


@dataclass
class _Open:
    upload_id: str
    robot: str
    manifest: Manifest
    folder: Path
    received: set = field(default_factory=set)
    touched: float = field(default_factory=time.monotonic)


@dataclass
class Accepted:
    upload_id: str
    robot: str
    folder: Path  # root/<robot>/<upload_id>
    n_samples: int
    meta: dict


# Annotation files (COCO JSON, VOC XML, YOLO txt, data.yaml) above this are refused at begin.
MAX_ANNOTATION_FILE_BYTES = 16 * 2**20
# An accepted upload holds the orchestrator's own PNGs of images already checked against the
# upload's caps; a lossless PNG of the largest accepted image may be far larger than the JPEG
# it came from, so the byte cap of an upload does not apply when a worker reads it back.
STORED_IMAGE_LIMITS = ImageLimits(max_bytes=2**31, max_pixels=2**31)


def read_accepted(folder: str | Path) -> list[Sample]:
    """The samples of an accepted upload (``Accepted.folder``, a job's ``upload``)."""
    return read_coco(folder, limits=STORED_IMAGE_LIMITS)


class UploadStore:
    def __init__(self, root: str | Path, max_upload_bytes: int, min_samples: int,
                 max_open: int = 16, idle_timeout_s: float = 300.0, image_limits: ImageLimits = ImageLimits()):
        self.root = Path(root)
        self.image_limits = image_limits
        self.max_upload_bytes = max_upload_bytes
        self.min_samples = min_samples
        self.max_open = max_open
        self.idle_timeout_s = idle_timeout_s
        self._open: dict[str, _Open] = {}
        self._lock = threading.Lock()
        (self.root / ".staging").mkdir(parents=True, exist_ok=True)

    # -- protocol steps
    def begin(self, robot: str, manifest: Manifest) -> str:
        try:
            keys.check_id(robot, "robot id")
        except ValueError as e:
            raise UploadRefused("bad_robot", str(e)) from None
        if manifest.format not in FORMATS:
            raise UploadRefused("bad_format", f"unknown sample format {manifest.format!r}; known: {', '.join(FORMATS)}")
        try:
            check_manifest(manifest, self.max_upload_bytes)
        except BundleError as e:
            code = "too_large" if "exceeds the limit" in str(e) else "bad_manifest"
            raise UploadRefused(code, str(e)) from None
        self._check_file_sizes(manifest)
        self.expire_idle()
        with self._lock:
            if len(self._open) >= self.max_open:
                raise UploadRefused("busy", f"{len(self._open)} uploads already in progress; try again later")
            upload_id = uuid.uuid4().hex[:16]
            folder = self.root / ".staging" / upload_id
            folder.mkdir(parents=True)
            with open(folder / "stream", "wb") as f:
                f.truncate(manifest.total_size)
            self._open[upload_id] = _Open(upload_id, robot, manifest, folder)
        return upload_id

    def _check_file_sizes(self, manifest: Manifest) -> None:
        """The per-file caps, from the manifest alone (so a 50 MB image is refused before it is sent)."""
        for f in manifest.files:
            is_image = Path(f.name).suffix.lower() in IMAGE_EXTENSIONS
            cap = self.image_limits.max_bytes if is_image else MAX_ANNOTATION_FILE_BYTES
            if f.size > cap:
                kind = "image" if is_image else "file"
                raise UploadRefused("too_large", f"{kind} {f.name} of {f.size / 2**20:.1f} MiB exceeds the cap of "
                                               f"{cap / 2**20:.1f} MiB per {kind}")

    def _get(self, robot: str, upload_id: str) -> _Open:
        with self._lock:
            up = self._open.get(upload_id)
        if up is None or up.robot != robot:
            raise UploadRefused("unknown_upload", f"no upload {upload_id!r} in progress for robot {robot!r} (expired or never begun)")
        up.touched = time.monotonic()
        return up

    def chunk(self, robot: str, upload_id: str, index: int, data: bytes) -> tuple[int, int]:
        """Write one chunk -> (distinct chunks arrived, chunks expected)."""
        up = self._get(robot, upload_id)
        try:
            want = expected_chunk_length(up.manifest, index)
        except BundleError as e:
            raise UploadRefused("bad_chunk", str(e)) from None
        if len(data) != want:
            raise UploadRefused("bad_chunk", f"chunk {index} has {len(data)} bytes, expected {want}")
        with open(up.folder / "stream", "r+b") as f:
            f.seek(index * up.manifest.chunk_size)
            f.write(data)
        up.received.add(index)
        return len(up.received), up.manifest.n_chunks

    def commit(self, robot: str, upload_id: str) -> Accepted:
        """Check the whole upload and store it; on any error nothing is kept."""
        up = self._get(robot, upload_id)
        try:
            missing = sorted(set(range(up.manifest.n_chunks)) - up.received)
            if missing:
                raise UploadRefused("incomplete", f"{len(missing)} chunk(s) missing, first {missing[:5]}")
            files = up.folder / "files"
            try:
                unpack_stream(up.manifest, up.folder / "stream", files)
            except BundleError as e:
                raise UploadRefused("checksum", str(e)) from None
            # Always store COCO, whatever was uploaded, so workers read one format; one sample
            # in memory at a time.
            out = up.folder / "coco"
            writer = CocoWriter(out)
            n_samples = n_boxes = 0
            try:
                for s in iter_samples(files, up.manifest.format, validate=True, limits=self.image_limits):
                    s.image_id = f"{n_samples:06d}"
                    writer.add(s)
                    n_samples += 1
                    n_boxes += len(s.boxes)
            except SampleError as e:
                raise UploadRefused("bad_samples", _scrub(str(e), files, up.folder, self.root)) from None
            if n_samples < self.min_samples:
                raise UploadRefused("too_few_samples", f"{n_samples} sample(s) uploaded; at least {self.min_samples} are needed")
            if n_boxes == 0:
                raise UploadRefused("no_doors", "no sample has a door box: nothing to adapt to")
            writer.close()
            final = self.root / robot / upload_id
            final.parent.mkdir(parents=True, exist_ok=True)
            out.replace(final)
            return Accepted(upload_id, robot, final, n_samples, dict(up.manifest.meta))
        finally:
            self._discard(upload_id)

    def abort(self, robot: str, upload_id: str) -> None:
        self._get(robot, upload_id)
        self._discard(upload_id)

    def remove_accepted(self, acc: Accepted) -> None:
        """Undo a commit whose registration failed (so nothing is left of a refused upload)."""
        shutil.rmtree(acc.folder, ignore_errors=True)

    # -- housekeeping
    def _discard(self, upload_id: str) -> None:
        with self._lock:
            up = self._open.pop(upload_id, None)
        if up is not None:
            shutil.rmtree(up.folder, ignore_errors=True)

    @property
    def open_count(self) -> int:
        """Uploads begun and not yet committed, aborted or expired."""
        return len(self._open)

    def expire_idle(self) -> None:
        now = time.monotonic()
        with self._lock:
            stale = [u for u, up in self._open.items() if now - up.touched > self.idle_timeout_s]
        for u in stale:
            self._discard(u)

    def close(self) -> None:
        with self._lock:
            ids = list(self._open)
        for u in ids:
            self._discard(u)


def _scrub(message: str, *folders: Path) -> str:
    """``message`` without any server folder in it (readers already name files relative to
    the upload; this is the belt to those braces)."""
    for folder in folders:
        for text in (str(folder.resolve()), str(folder)):
            message = message.replace(text + "/", "").replace(text, "<upload>")
    return message
