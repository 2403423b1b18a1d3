"""What a robot stores: the bytes of its committed uploads, counted against its disk quota
(fleet/services/upload_slots.py) beside its uploads in progress.

A committed upload stays in the artifact store for as long as a job's payload or a dataset
lists it (adapter_registry/retention.py: gc keeps what they name), and no row of either is
ever removed, so what a robot has stored is every distinct upload (by its manifest's digest)
named by its jobs, whatever their state, and by its datasets. An upload's bytes come from its
job's payload (``bytes``, fleet/services/upload_blobs.py), else from its manifest, read once
(content-addressed, so the figure never changes). Files shared by two uploads are counted in
each: the quota errs towards refusing.
"""
from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from typing import Any

from adapter_registry.errors import NotFound
from adapter_registry.store import MAX_PAGE_SIZE
from fleet.services.upload_blobs import upload_bytes

__all__ = ["StoredUploads"]

log = logging.getLogger("fleet.services.robot_storage")
_CACHED = 10_000  # manifests' byte counts kept (one int each)


class StoredUploads:
    """The bytes each robot stores, read from the registry at each call (``bytes_of``)."""

    def __init__(self, store: Any):
        self.store = store
        self._sizes: OrderedDict[str, int] = OrderedDict()
        self._lock = threading.Lock()

    def bytes_of(self, robot: str) -> int:
        """The bytes of ``robot``'s committed uploads (0 for a robot the registry does not know)."""
        try:
            uploads = self._uploads(robot)
        except NotFound:
            return 0
        return sum(self._size(sha, known) for sha, known in uploads.items())

    def _uploads(self, robot: str) -> dict[str, int | None]:
        """{manifest digest: its bytes when a job's payload says} of the robot's uploads."""
        out: dict[str, int | None] = {}
        page_no = 1
        while True:
            page = self.store.jobs.list(robot_id=robot, page=page_no, page_size=MAX_PAGE_SIZE)
            for job in page.items:
                payload = job.payload if isinstance(job.payload, dict) else {}
                sha, size = payload.get("upload_sha256"), payload.get("bytes")
                if isinstance(sha, str):
                    out[sha] = size if isinstance(size, int) and not isinstance(size, bool) and size >= 0 else out.get(sha)
            if page_no >= page.pages:
                break
            page_no += 1
        for d in self.store.datasets.of_robot(robot):
            out.setdefault(d.fingerprint, None)
        return out

    def _size(self, sha: str, known: int | None) -> int:
        if known is not None:
            return known
        with self._lock:
            if sha in self._sizes:
                self._sizes.move_to_end(sha)
                return self._sizes[sha]
        try:
            size = upload_bytes(self.store.artifacts, sha)
        except Exception as e:  # a manifest gone or damaged: nothing of it to count, said in the log
            log.warning("stored upload %s unreadable (%s): not counted", sha[:12], e)
            return 0
        with self._lock:
            self._sizes[sha] = size
            while len(self._sizes) > _CACHED:
                self._sizes.popitem(last=False)
        return size
