"""The robot's upload client: sends its labelled samples to the orchestrator to onboard.

Protocol on ``keys.onboard(robot)`` (queries, each answered by one reply):

    OnboardBegin(manifest)            -> UploadAck(upload_id, received=0, n_chunks) | UploadError
    OnboardChunk(upload_id, i, bytes) -> UploadAck(received)                        | UploadError
    ...                                  (chunks of 1 MiB, far below Zenoh's message cap)
    OnboardCommit(upload_id)          -> OnboardAccepted(job_id, n_samples)         | UploadError

A chunk is retried on a timeout (writing it twice is harmless). A ``busy`` refusal (every
upload slot of the orchestrator taken) carries a retry-after: the client waits that long (plus
jitter, so refused robots do not all come back at once) and asks again, at most
``busy_retries`` times and ``busy_wait_s`` seconds in all. Any other UploadError ends the
upload: ``OnboardingError`` carries its code and message.

What can be uploaded: ``Sample`` objects (sent as COCO JSON + PNG images), or a COCO / Pascal
VOC / YOLO folder, either converted here first (``convert=True``, the default: the orchestrator
then receives COCO) or sent as is for the orchestrator to convert.
"""
from __future__ import annotations

import json
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from perception_common.sample_formats import detect_format, read_samples
from perception_common.samples import Sample, coco_document
from perception_common.transport import keys, wire
from perception_common.transport.bundle import (
    DEFAULT_CHUNK_SIZE,
    Manifest,
    bundle_from_files,
    bundle_from_folder,
    iter_chunks,
)
from perception_common.transport.request import request

__all__ = ["OnboardingError", "OnboardResult", "samples_bundle", "folder_bundle", "OnboardingClient"]


class OnboardingError(wire.CodedError, RuntimeError):
    """An upload the orchestrator refused (its UploadError code, with its retry-after hint) or
    could not be reached."""

    def __init__(self, code: str, message: str, retry_after_s: float | None = None):
        super().__init__(code, message, f"{code}: {message}", retry_after_s)


@dataclass
class OnboardResult:
    robot_id: str
    upload_id: str
    job_id: int
    n_samples: int
    bytes_sent: int
    seconds: float


def samples_bundle(samples: list[Sample], chunk_size: int = DEFAULT_CHUNK_SIZE, meta: dict | None = None,
                   ext: str = ".png") -> tuple[Manifest, bytes]:
    """Samples -> a COCO bundle (``annotations.json`` + ``images/NNNNNN.png``) in memory."""
    import cv2

    files, names = {}, []
    for i, s in enumerate(samples):
        name = f"images/{i:06d}{ext}"
        ok, buf = cv2.imencode(ext, s.image)
        if not ok:
            raise ValueError(f"sample {i}: image could not be encoded")
        files[name] = buf.tobytes()
        names.append(name)
    doc = coco_document(samples, names)
    files = {"annotations.json": json.dumps(doc).encode(), **files}
    return bundle_from_files(files, "coco", chunk_size, meta)


def folder_bundle(folder: str | Path, convert: bool = True, chunk_size: int = DEFAULT_CHUNK_SIZE,
                  meta: dict | None = None) -> tuple[Manifest, bytes]:
    """A COCO / VOC / YOLO folder (any layout of ``perception_common.sample_formats``) -> a
    bundle; converted to plain COCO here when ``convert`` (a plain COCO folder, with its
    ``annotations.json`` at the top, is sent as it is)."""
    fmt = detect_format(folder)
    plain_coco = fmt == "coco" and (Path(folder) / "annotations.json").is_file()
    if convert and not plain_coco:
        return samples_bundle(read_samples(folder, fmt), chunk_size, meta)
    return bundle_from_folder(folder, fmt, chunk_size, meta)


class OnboardingClient:
    def __init__(self, session, robot_id: str, timeout_s: float = 30.0, retries: int = 3,
                 busy_retries: int = 200, busy_wait_s: float = 600.0):
        self.session = session
        self.robot_id = keys.check_id(robot_id, "robot id")
        self.key = keys.onboard(robot_id)
        self.timeout_s = timeout_s
        self.retries = retries
        self.busy_retries = busy_retries  # "busy" refusals honoured before giving up...
        self.busy_wait_s = busy_wait_s  # ...and seconds spent waiting on them in all
        self.busy_refusals = 0  # how many this client was given (reported by the load benchmark)

    def _ask_when_free(self, msg, retry: bool) -> object:
        """``_ask``, waiting out ``busy`` refusals as the orchestrator's retry-after says
        (bounded by ``busy_retries`` and ``busy_wait_s``)."""
        deadline = time.monotonic() + self.busy_wait_s
        for _ in range(self.busy_retries + 1):
            try:
                return self._ask(msg, retry)
            except OnboardingError as e:
                if e.code != "busy" or e.retry_after_s is None:
                    raise
                self.busy_refusals += 1
                wait = e.retry_after_s * random.uniform(1.0, 1.5)
                if time.monotonic() + wait > deadline:
                    raise OnboardingError("busy", f"{e.message} (gave up after {self.busy_refusals} busy refusal(s), "
                                                  f"{self.busy_wait_s:.0f} s)", e.retry_after_s) from None
                time.sleep(wait)
        raise OnboardingError("busy", f"still busy after {self.busy_refusals} refusal(s)")

    def _ask(self, msg, retry: bool) -> object:
        return request(self.session, self.key, msg, (wire.UploadAck, wire.OnboardAccepted), timeout_s=self.timeout_s,
                       attempts=self.retries if retry else 1, backoff_s=0.5, error_type=OnboardingError,
                       unreachable=f"no orchestrator answers on {self.key} (is it running and connected?)")

    def upload_bundle(self, manifest: Manifest, stream: bytes, environment: str | None = None,
                      progress: Callable[[int, int], None] | None = None) -> OnboardResult:
        t0 = time.monotonic()
        ack = self._ask_when_free(wire.OnboardBegin(self.robot_id, json.loads(manifest.to_json()), environment),
                                  retry=False)
        assert isinstance(ack, wire.UploadAck)
        upload_id = ack.upload_id
        try:
            for i, data in iter_chunks(stream, manifest.chunk_size):
                self._ask(wire.OnboardChunk(self.robot_id, upload_id, i, data), retry=True)
                if progress:
                    progress(i + 1, manifest.n_chunks)
            done = self._ask(wire.OnboardCommit(self.robot_id, upload_id), retry=False)
        except OnboardingError as e:
            if e.code in ("unreachable",):
                try:
                    self._ask(wire.OnboardAbort(self.robot_id, upload_id), retry=False)
                except OnboardingError:
                    pass
            raise
        assert isinstance(done, wire.OnboardAccepted)
        return OnboardResult(self.robot_id, upload_id, done.job_id, done.n_samples, len(stream), time.monotonic() - t0)

    def upload_samples(self, samples: list[Sample], environment: str | None = None,
                       chunk_size: int = DEFAULT_CHUNK_SIZE, progress=None) -> OnboardResult:
        m, stream = samples_bundle(samples, chunk_size, {"environment": environment} if environment else None)
        return self.upload_bundle(m, stream, environment, progress)

    def upload_folder(self, folder: str | Path, environment: str | None = None, convert: bool = True,
                      chunk_size: int = DEFAULT_CHUNK_SIZE, progress=None) -> OnboardResult:
        m, stream = folder_bundle(folder, convert, chunk_size, {"environment": environment} if environment else None)
        return self.upload_bundle(m, stream, environment, progress)
