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

Limits (perception_common/upload_caps.py, the same numbers as the TaskNet responder's): the
whole upload (``max_upload_bytes``), each image file (``image_limits.max_bytes``, refused at
``begin`` from the manifest, before a byte is sent), each image's pixel count
(``image_limits.max_pixels``, read from its header at commit, before it is decoded), and the
upload's decoded pixels and samples in all, each reference to a file counted
(``max_pixels``, ``max_samples``). Who may begin, for how long and with how much disk:
fleet/services/upload_slots.py. The commit reads and checks one sample at a time, so its memory
does not grow with the number of images, and stores each image file as uploaded (once, however
many samples name it): never a re-encoded copy, which may be ten times larger and over the
responder's cap. Everything here is 0700 / 0600 (perception_common/private_files.py). Error
messages name files relative to the upload, never a server path.
"""
from __future__ import annotations

import os
import shutil
import threading
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from fleet.services.upload_slots import SlotPolicy, UploadSlots
from perception_common.images import ImageLimits, sniff_format
from perception_common.private_files import FILE_MODE, open_private, private_dir
from perception_common.safe_text import TextError, check_meta, check_text
from perception_common.sample_formats import FORMATS, IMAGE_EXTENSIONS, iter_samples
from perception_common.samples import FILE_META, CocoWriter, Sample, SampleError, read_coco
from perception_common.transport import keys, wire
from perception_common.transport.bundle import (
    BundleError,
    Manifest,
    check_manifest,
    expected_chunk_length,
    unpack_stream,
)
from perception_common.upload_caps import DEFAULT_MAX_UPLOAD_PIXELS, DEFAULT_MAX_UPLOAD_SAMPLES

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


@dataclass
class Accepted:
    upload_id: str
    robot: str
    folder: Path  # root/<robot>/<upload_id>
    n_samples: int
    meta: dict


MAX_FILE_NAME_CHARS = 255
# Annotation files (COCO JSON, VOC XML, YOLO txt, data.yaml) above this are refused at begin.
MAX_ANNOTATION_FILE_BYTES = 16 * 2**20
# An accepted upload holds its image files as uploaded, each checked against the caps the
# orchestrator had then; a worker reads them back with these (an orchestrator configured with
# larger per-image caps than the defaults still has its uploads read).
STORED_IMAGE_LIMITS = ImageLimits(max_bytes=2**31, max_pixels=2**31)
# The file name of a stored image, from its format (sniffed, never the uploaded name).
_EXTENSIONS = {"PNG": ".png", "JPEG": ".jpg", "WEBP": ".webp", "BMP": ".bmp", "TIFF": ".tiff"}


def read_accepted(folder: str | Path) -> list[Sample]:
    """The samples of an accepted upload (``Accepted.folder``, a job's ``upload``)."""
    return read_coco(folder, limits=STORED_IMAGE_LIMITS)


class UploadStore:
    def __init__(self, root: str | Path, max_upload_bytes: int, min_samples: int,
                 max_open: int = 16, idle_timeout_s: float = 300.0, image_limits: ImageLimits = ImageLimits(), *,
                 max_pixels: int = DEFAULT_MAX_UPLOAD_PIXELS, max_samples: int = DEFAULT_MAX_UPLOAD_SAMPLES,
                 slots: UploadSlots | None = None):
        self.root = Path(root)
        self.image_limits = image_limits
        self.max_upload_bytes = max_upload_bytes
        self.max_pixels, self.max_samples = int(max_pixels), int(max_samples)
        self.min_samples = min_samples
        self.slots = slots or UploadSlots(SlotPolicy(max_open=max_open, per_robot=min(2, max_open),
                                                     idle_timeout_s=idle_timeout_s))
        self._open: dict[str, _Open] = {}
        self._lock = threading.Lock()
        private_dir(self.root / ".staging")

    # -- protocol steps
    def begin(self, robot: str, manifest: Manifest, stored: int = 0) -> str:
        """Open an upload -> its id. ``stored``: the bytes the robot already stores (its quota,
        fleet/services/upload_slots.py)."""
        try:
            keys.check_id(robot, "robot id")
        except ValueError as e:
            raise UploadRefused("bad_robot", str(e)) from None
        if manifest.format not in FORMATS:
            raise UploadRefused("bad_format", f"unknown sample format {manifest.format!r}; known: {', '.join(FORMATS)}")
        try:  # robot-chosen strings: they reach logs and, through the registry, operators' terminals
            check_meta(manifest.meta, "manifest meta")
            for f in manifest.files:
                check_text(f.name, "manifest file name", MAX_FILE_NAME_CHARS)
        except TextError as e:
            raise UploadRefused(e.code, str(e)) from None
        try:
            check_manifest(manifest, self.max_upload_bytes)
        except BundleError as e:
            code = "too_large" if "exceeds the limit" in str(e) else "bad_manifest"
            raise UploadRefused(code, str(e)) from None
        self._check_file_sizes(manifest)
        self.expire_idle()
        upload_id = uuid.uuid4().hex[:16]
        refused = self.slots.admit(robot, upload_id, manifest.total_size, stored)
        if refused is not None:
            raise UploadRefused(refused.code, refused.message)
        try:
            folder = private_dir(self.root / ".staging" / upload_id)
            with open_private(folder / "stream", "wb") as f:
                f.truncate(manifest.total_size)
        except BaseException:
            self.slots.release(upload_id)
            raise
        with self._lock:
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
        if not self.slots.touch(upload_id):
            self._discard(upload_id)
            raise UploadRefused("expired", f"upload {upload_id!r} ran past its idle timeout or its maximum duration of "
                                           f"{self.slots.policy.max_duration_s:.0f} s; it was dropped (begin again)")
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
        with open_private(up.folder / "stream", "r+b") as f:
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
            # in memory at a time, each image file stored as uploaded.
            out, n_samples = self._store_samples(files, up)
            final = self.root / robot / upload_id
            private_dir(final.parent)
            out.replace(final)
            return Accepted(upload_id, robot, final, n_samples, dict(up.manifest.meta))
        finally:
            self._discard(upload_id)

    def _store_samples(self, files: Path, up: _Open) -> tuple[Path, int]:
        """Check every sample of the unpacked upload (caps included) and write the accepted COCO
        folder -> (its path, samples); UploadRefused otherwise."""
        out = private_dir(up.folder / "coco")
        private_dir(out / "images")
        writer = CocoWriter(out)
        stored: dict[str, str] = {}  # uploaded file -> its stored name: one copy however many samples name it
        n_samples = n_boxes = pixels = 0
        try:
            for s in iter_samples(files, up.manifest.format, validate=True, limits=self.image_limits):
                n_samples += 1
                pixels += s.width * s.height
                if n_samples > self.max_samples:
                    raise UploadRefused("too_large", f"more than {self.max_samples} samples (image references) in one upload")
                if pixels > self.max_pixels:
                    raise UploadRefused("too_large", f"the upload's images decode to more than {self.max_pixels} pixels "
                                                     f"in all (each reference to a file counted); upload fewer or smaller images")
                source = s.meta[FILE_META]
                if source not in stored:
                    stored[source] = self._store_file(files / source, out, len(stored))
                s.image_id = f"{n_samples - 1:06d}"
                writer.add_file(s, stored[source])
                n_boxes += len(s.boxes)
        except SampleError as e:
            raise UploadRefused("bad_samples", _scrub(str(e), files, up.folder, self.root)) from None
        if n_samples < self.min_samples:
            raise UploadRefused("too_few_samples", f"{n_samples} sample(s) uploaded; at least {self.min_samples} are needed")
        if n_boxes == 0:
            raise UploadRefused("no_doors", "no sample has a door box: nothing to adapt to")
        os.chmod(writer.close(), FILE_MODE)
        return out, n_samples

    @staticmethod
    def _store_file(source: Path, out: Path, index: int) -> str:
        """Copy one uploaded image file into ``out/images`` (0600) -> its name there."""
        with open(source, "rb") as src:
            fmt = sniff_format(src.read(16))
            src.seek(0)
            name = f"images/{index:06d}{_EXTENSIONS.get(fmt or '', '.img')}"
            with open_private(out / name, "wb") as dst:
                shutil.copyfileobj(src, dst)
        return name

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
        self.slots.release(upload_id)
        if up is not None:
            shutil.rmtree(up.folder, ignore_errors=True)

    @property
    def open_count(self) -> int:
        """Uploads begun and not yet committed, aborted or expired."""
        return len(self._open)

    def expire_idle(self) -> None:
        """Drop the uploads past their idle timeout or maximum duration (fleet/services/upload_slots.py)."""
        for u in self.slots.expired():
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
