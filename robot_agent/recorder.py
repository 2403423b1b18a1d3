"""The robot's recording (``fleet agent --record DIR``): a bounded store of the frames it saw,
each with the TaskNet's proposals and the detections it published, in the layout of
perception_common/recording.py (which the cloud reads to choose and export frames).

- ``RecordingStore``: DIR/frames/ on disk within a count and a byte cap, oldest frame out
  first (a whole frame: its ``.npz`` first, so a reader never sees a frame without its image,
  then its ``.png``). Built on an existing DIR it counts what is there and numbers on after the
  newest frame, so a restarted agent keeps one recording.
- ``FrameRecorder``: what the frame loop hands each frame to, after publishing it. Encoding and
  writing run on one background thread behind a bounded queue; when the queue is full the frame
  is dropped from the recording (counted), never waited for, so the recording never slows the
  frame loop (benchmarks/bench_recording.py measures it). That thread still takes CPU from the
  frame loop on a busy robot, so it encodes the PNG uncompressed by default (about a tenth of
  the CPU of OpenCV's compression) and, on Linux, lowers its own priority (``nice``): a writer
  that falls behind drops frames from the recording, not frames from the loop.

Threads: ``offer`` runs on the frame loop's thread; the writer thread alone touches the store.
The counters are plain ints each written by one thread (offer: ``offered``, ``dropped``; the
writer: the rest), read by the report for health, metrics and the summary.
"""
from __future__ import annotations

import logging
import os
import queue
import re
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from perception_common.recording import FRAMES_DIR, RecordingError, encode_frame, frame_stem, write_frame
from perception_common.runtime import metrics

__all__ = ["RecordingStore", "FrameRecorder", "stamp_ns"]

log = logging.getLogger("robot_agent.recorder")

_FILE = re.compile(r"^(\d{10})\.(png|npz)$")
_PARTIAL = re.compile(r"^\.\d{10}\.(png|npz)\..*\.tmp$")  # write_private's temporary file, left by a crash
_STOP = object()


def stamp_ns(stamp: float) -> int:
    """A capture stamp in float seconds since the epoch -> int nanoseconds (now, when unknown);
    for a frame without its exact ``Frame.stamp_ns``."""
    return int(round(stamp * 1e9)) if stamp > 0 else time.time_ns()


class RecordingStore:
    """DIR/frames/ within ``max_frames`` frames and ``max_bytes`` bytes (the sizes of their files)."""

    def __init__(self, folder: str | Path, max_frames: int, max_bytes: int):
        if max_frames < 1 or max_bytes < 1:
            raise ValueError("a recording needs room for at least one frame (max_frames, max_bytes >= 1)")
        self.folder = Path(folder)
        self.max_frames, self.max_bytes = int(max_frames), int(max_bytes)
        self.bytes = 0
        self.evicted = 0
        self._frames: deque[tuple[int, int]] = deque()  # (seq, bytes of its files), oldest first
        self.next_seq = self._scan()
        self._make_room(0)  # caps smaller than the last run's: honoured from the start

    def _scan(self) -> int:
        """Count the complete frames already in DIR, remove what a crash left (an image without
        its .npz, a half-written .npz); the next frame's number, after the newest one seen."""
        frames = self.folder / FRAMES_DIR
        frames.mkdir(parents=True, exist_ok=True)
        files: dict[int, dict[str, Path]] = {}
        for p in frames.iterdir():
            m = _FILE.match(p.name)
            if m:
                files.setdefault(int(m.group(1)), {})[m.group(2)] = p
            elif _PARTIAL.match(p.name):
                p.unlink(missing_ok=True)
        for seq in sorted(files):
            parts = files[seq]
            if "npz" not in parts:  # never a frame for a reader (perception_common/recording.py)
                parts["png"].unlink(missing_ok=True)
                continue
            size = sum(p.stat().st_size for p in parts.values())
            self._frames.append((seq, size))
            self.bytes += size
        return max(files) + 1 if files else 0

    @property
    def frames(self) -> int:
        return len(self._frames)

    def _make_room(self, size: int) -> None:
        while self._frames and (len(self._frames) + (1 if size else 0) > self.max_frames
                                or self.bytes + size > self.max_bytes):
            seq, n = self._frames.popleft()
            stem = self.folder / FRAMES_DIR / frame_stem(seq)
            stem.with_suffix(".npz").unlink(missing_ok=True)  # first: from here on the frame is gone for a reader
            stem.with_suffix(".png").unlink(missing_ok=True)
            self.bytes -= n
            self.evicted += 1
            metrics.RECORDING_FRAMES.labels("evicted").inc()

    def add(self, png: bytes, npz: bytes) -> int | None:
        """Write one encoded frame, evicting the oldest ones as needed; its number, or None when
        the frame alone exceeds ``max_bytes``."""
        size = len(png) + len(npz)
        if size > self.max_bytes:
            return None
        self._make_room(size)
        seq = self.next_seq
        self.bytes += write_frame(self.folder, seq, png, npz)
        self._frames.append((seq, size))
        self.next_seq += 1
        return seq


class FrameRecorder:
    """Records every ``every``-th frame offered while armed (``armed=False``: only once ``arm()``
    is called, e.g. on drift) into ``store``, on a writer thread behind a queue of ``queue_size``
    that encodes PNGs compressed or not (``compress``, perception_common/recording.py's
    ``png_params``) and runs ``nice`` steps below the agent's priority (0: at it)."""

    def __init__(self, store: RecordingStore, every: int = 1, queue_size: int = 16, armed: bool = True,
                 compress: bool = False, nice: int = 0):
        if every < 1 or queue_size < 1 or not 0 <= nice <= 19:
            raise ValueError("every and queue_size must be >= 1, nice in 0..19")
        self.store, self.every = store, int(every)
        self.compress, self.nice = bool(compress), int(nice)
        self.armed = armed
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._thread: threading.Thread | None = None
        self.offered = 0  # frames offered while armed
        self.dropped = 0  # the queue was full: left out of the recording
        self.recorded = 0
        self.too_large = 0  # a frame larger than the whole byte cap
        self.errors = 0  # encoding or writing failed (logged once per kind)
        self._logged: set[str] = set()

    def start(self) -> FrameRecorder:
        self._thread = threading.Thread(target=self._write_loop, name="frame-recorder", daemon=True)
        self._thread.start()
        log.info("recording into %s (frames %d..., at most %d frames, %d bytes)", self.store.folder, self.store.next_seq,
                 self.store.max_frames, self.store.max_bytes, extra={"event": "recording"})
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, then end the writer thread."""
        if self._thread is None:
            return
        try:
            self._queue.put(_STOP, timeout=timeout_s)
        except queue.Full:
            log.warning("recorder: the writer did not drain its queue within %.0f s", timeout_s)
        self._thread.join(timeout_s)
        self._thread = None

    def arm(self) -> None:
        if not self.armed:
            self.armed = True
            log.info("recording starts (%s)", self.store.folder, extra={"event": "recording"})

    def offer(self, frame: Any, proposals: np.ndarray | None, msg: Any) -> bool:
        """Hand one published frame over (never blocks); False when it is not recorded: not
        armed, not an ``every``-th frame, or the queue is full (counted as dropped)."""
        if not self.armed:
            return False
        self.offered += 1
        if (self.offered - 1) % self.every:
            return False
        item = (frame.image, np.zeros((0, 7), np.float32) if proposals is None else proposals, msg.boxes,
                {"source_id": msg.source_id, "stamp_ns": frame.stamp_ns or stamp_ns(msg.stamp), "mode": msg.mode,
                 "adapter_version": msg.adapter_version, "frame": msg.frame_index})
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1
            metrics.RECORDING_FRAMES.labels("dropped").inc()
            return False
        return True

    def queued(self) -> int:
        return self._queue.qsize()

    def _lower_priority(self) -> None:
        """This thread's nice value ``nice`` above the agent's, on Linux, where a nice value
        belongs to one thread (setpriority(2), "Notes"); elsewhere it would be the process's."""
        if not self.nice or not sys.platform.startswith("linux"):
            return
        tid = threading.get_native_id()
        try:
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + self.nice))
        except OSError as e:  # a sandbox without setpriority: the writer runs at the agent's priority
            self._log_once("nice", "recorder: the writer's priority stays the agent's (%s)", e)

    def _write_loop(self) -> None:
        self._lower_priority()
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            image, proposals, boxes, meta = item
            try:
                png, npz = encode_frame(image, proposals, boxes, compress=self.compress, **meta)
                seq = self.store.add(png, npz)
            except (OSError, RecordingError, ValueError) as e:
                self.errors += 1
                self._log_once(type(e).__name__, "recorder: frame %s not recorded: %s", meta["frame"], e)
                continue
            if seq is None:
                self.too_large += 1
                self._log_once("too_large", "recorder: frame %s larger than the byte cap %d; not recorded",
                               meta["frame"], self.store.max_bytes)
                continue
            self.recorded += 1
            metrics.RECORDING_FRAMES.labels("recorded").inc()

    def _log_once(self, kind: str, fmt: str, *args: Any) -> None:
        if kind not in self._logged:
            self._logged.add(kind)
            log.warning(fmt, *args)

    def counters(self) -> dict:
        s = self.store
        return {"dir": str(s.folder), "armed": self.armed, "recorded": self.recorded, "dropped": self.dropped,
                "evicted": s.evicted, "too_large": self.too_large, "errors": self.errors, "frames": s.frames,
                "bytes": s.bytes, "next_seq": s.next_seq, "max_frames": s.max_frames, "max_bytes": s.max_bytes}
