"""Accepted uploads in the artifact store, so a worker on another host reads them from the
store every machine reaches (the registry database: adapter_registry/db_artifacts.py), not
from the orchestrator's folder.

An accepted upload (``fleet.services.uploads``: ``annotations.json`` + ``images/*``, always
COCO) is stored file by file, each file a content-addressed blob, plus one manifest blob::

    {"format": "accepted-upload-v1", "files": [{"name": "images/000000.png", "sha256": ..., "size": ...}, ...]}

The job's payload carries ``upload_sha256`` (the manifest) and ``blobs`` (the manifest and
every file: the registry's gc keeps what a job lists). A worker fetches the manifest and the
files, each re-hashed by the store, into a private temporary folder, reads the samples and
removes the folder. The manifest is checked before anything is written: names are relative
paths inside the upload (no ``..``, no absolute path), sizes and digests well formed.

A job's worker reads it as a ``WorkingUpload``: the files stay in the private temporary folder
for the job's length, the samples are decoded one at a time and each is kept as a working copy
whose longer side is at most ``WORKING_MAX_SIDE`` (boxes scaled with it; R2SNet resizes every
image to a smaller size anyway), and the TaskNet is sent each image's stored file as uploaded
(``encoded``): within the responder's caps, since they are the upload's
(perception_common/upload_caps.py). So the worker's memory is bounded by the number of samples,
not by their size or by how many of them name one large file.
"""
from __future__ import annotations

import json
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from fleet.services.uploads import STORED_IMAGE_LIMITS
from perception_common.private_files import write_private
from perception_common.samples import FILE_META, Sample, iter_coco
from perception_common.upload_caps import WORKING_MAX_SIDE

__all__ = ["FORMAT", "MAX_FILES", "UploadBlobError", "StoredUpload", "store_upload", "upload_bytes", "fetch_upload",
           "working_copy", "WorkingUpload", "read_upload"]

FORMAT = "accepted-upload-v1"
MAX_FILES = 100_000
_NAME = re.compile(r"^[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*$")
_DIGEST = re.compile(r"^[0-9a-f]{64}$")


class UploadBlobError(ValueError):
    """A manifest that is not one this module wrote (bad JSON, a name outside the upload...)."""


@dataclass(frozen=True)
class StoredUpload:
    manifest_sha256: str
    blobs: list[str]  # the manifest first, then every file's digest
    n_files: int
    bytes: int

    def payload(self) -> dict:
        """The job payload's share: what the worker reads and the registry's gc keeps, and the
        files' bytes (what the upload counts against its robot's quota, fleet/services/robot_storage.py)."""
        return {"upload_sha256": self.manifest_sha256, "blobs": list(self.blobs), "bytes": self.bytes}


def store_upload(artifacts: Any, folder: str | Path) -> StoredUpload:
    """Put every file under ``folder`` (one in memory at a time), then the manifest."""
    folder = Path(folder)
    files, total = [], 0
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        name = path.relative_to(folder).as_posix()
        info = artifacts.put(path.read_bytes())
        files.append({"name": name, "sha256": info.sha256, "size": info.size})
        total += info.size
    manifest = artifacts.put(json.dumps({"format": FORMAT, "files": files}, sort_keys=True).encode())
    return StoredUpload(manifest.sha256, [manifest.sha256] + sorted({f["sha256"] for f in files}), len(files), total)


def _manifest(artifacts: Any, sha256: str) -> list[dict]:
    try:
        doc = json.loads(artifacts.get(sha256))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise UploadBlobError(f"upload manifest {sha256[:12]} is not JSON") from None
    files = doc.get("files") if isinstance(doc, dict) and doc.get("format") == FORMAT else None
    if not isinstance(files, list) or len(files) > MAX_FILES:
        raise UploadBlobError(f"upload manifest {sha256[:12]} is not an {FORMAT} manifest")
    for f in files:
        name = f.get("name") if isinstance(f, dict) else None
        if not (isinstance(name, str) and _NAME.match(name) and ".." not in PurePosixPath(name).parts):
            raise UploadBlobError(f"upload manifest {sha256[:12]} names a file outside the upload: {str(name)[:80]!r}")
        if not (isinstance(f.get("sha256"), str) and _DIGEST.match(f["sha256"]) and isinstance(f.get("size"), int)):
            raise UploadBlobError(f"upload manifest {sha256[:12]}: bad digest or size for {name!r}")
    return files


def upload_bytes(artifacts: Any, manifest_sha256: str) -> int:
    """The bytes of a stored upload's files, from its manifest (``StoredUpload.bytes``)."""
    return sum(int(f["size"]) for f in _manifest(artifacts, manifest_sha256))


def fetch_upload(artifacts: Any, manifest_sha256: str, dest: str | Path) -> Path:
    """Write the stored upload's files under ``dest`` (a folder of this host) -> ``dest``."""
    dest = Path(dest)
    for f in _manifest(artifacts, manifest_sha256):
        data = artifacts.get(f["sha256"])  # re-hashed by the store
        if len(data) != f["size"]:
            raise UploadBlobError(f"upload file {f['name']!r} has {len(data)} bytes, the manifest says {f['size']}")
        write_private(dest / f["name"], data, fsync=False)
    return dest


def working_copy(s: Sample, max_side: int = WORKING_MAX_SIDE) -> Sample:
    """``s`` with its image shrunk (area interpolation) so that its longer side is at most
    ``max_side``, and its boxes scaled to match; ``s`` itself when it is that small already."""
    import cv2

    h, w = s.image.shape[:2]
    if max(h, w) <= max_side:
        return s
    scale = max_side / max(h, w)
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    image = cv2.resize(s.image, (nw, nh), interpolation=cv2.INTER_AREA)
    boxes = s.boxes * np.array([nw / w, nh / h, nw / w, nh / h], np.float32)
    return Sample(image, boxes, s.labels, s.image_id, s.difficult, dict(s.meta))


class WorkingUpload:
    """The upload a job's ``payload`` names, on this host for the job's length (see the module
    docstring); ``close()`` removes its files."""

    def __init__(self, artifacts: Any, payload: dict):
        sha = payload.get("upload_sha256")
        if not isinstance(sha, str) or not _DIGEST.match(sha):
            raise UploadBlobError("job payload names no stored upload ('upload_sha256')")
        self._tmp = tempfile.TemporaryDirectory(prefix="fleet-upload-")
        # id of a working copy's image -> its stored file: adapt() hands the TaskNet query the
        # very image objects of these samples, and the TaskNet is sent the file, not a re-encode
        self._files: dict[int, Path] = {}
        self.samples: list[Sample] = []
        try:
            folder = fetch_upload(artifacts, sha, self._tmp.name)
            for s in iter_coco(folder, limits=STORED_IMAGE_LIMITS):  # one full-size image at a time
                w = working_copy(s)
                self._files[id(w.image)] = folder / s.meta[FILE_META]
                self.samples.append(w)
        except BaseException:
            self.close()
            raise

    def encoded(self, image: Any) -> Any:
        """The stored file (bytes, as uploaded) of one of ``samples``' images; ``image`` itself
        for any other image."""
        path = self._files.get(id(image))
        return image if path is None else path.read_bytes()

    def close(self) -> None:
        """Remove the files (idempotent); ``encoded`` passes every image through afterwards."""
        self._files.clear()
        self._tmp.cleanup()

    def __enter__(self) -> WorkingUpload:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def read_upload(artifacts: Any, payload: dict) -> list[Sample]:
    """The samples of the upload a job's ``payload`` names (``upload_sha256``), as working copies."""
    with WorkingUpload(artifacts, payload) as upload:
        return upload.samples
