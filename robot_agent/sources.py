"""Frame sources for the robot agent: anything that yields ``Frame`` objects.

- ``SampleStream``: frames made by a callable ``render(index) -> Sample`` (ground truth known).
  The simulated environment stream is built this way in ``fleet/cli/agent.py`` from
  ``fleet.sim`` and passed in: robot_agent never imports fleet.
- ``FolderSource``: the images of a folder, sorted by name (optionally looping).
- ``VideoSource``: a video file or a camera index through OpenCV.

Images are BGR uint8 [H, W, 3]. A source is an iterator; ``close()`` releases it.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from perception_common.samples import Sample, SampleError, decode_image

log = logging.getLogger("robot_agent.sources")

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")


@dataclass
class Frame:
    index: int
    image: np.ndarray  # uint8 [H, W, 3] BGR
    source_id: str = ""  # file name, "video:12", "sim:<seed>"
    truth: Sample | None = None  # ground truth when the source knows it (simulation)
    stamp: float = 0.0  # time.time() when the frame was produced


class FrameSource:
    def __iter__(self) -> Iterator[Frame]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class SampleStream(FrameSource):
    """Frames from ``render(i) -> Sample`` for i = start, start+1, ... (``limit`` frames, or
    without end when None). ``fps`` paces them like a camera (None: as fast as consumed)."""

    def __init__(self, render: Callable[[int], Sample], limit: int | None = None, start: int = 0,
                 fps: float | None = None, name: str = "sim"):
        self.render, self.limit, self.start, self.fps, self.name = render, limit, start, fps, name

    def __iter__(self) -> Iterator[Frame]:
        i = 0
        next_t = time.monotonic()
        while self.limit is None or i < self.limit:
            if self.fps:
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                next_t += 1.0 / self.fps
            s = self.render(self.start + i)
            yield Frame(i, s.image, f"{self.name}:{self.start + i}", s, time.time())
            i += 1


class FolderSource(FrameSource):
    """The images of ``folder`` sorted by name; unreadable files are skipped with a warning
    (a robot keeps running) unless ``strict``."""

    def __init__(self, folder: str | Path, loop: bool = False, fps: float | None = None, strict: bool = False):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise SampleError(f"{self.folder}: not a folder of images")
        self.paths = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        if not self.paths:
            raise SampleError(f"{self.folder}: no images ({', '.join(IMAGE_EXTENSIONS)})")
        self.loop, self.fps, self.strict = loop, fps, strict

    def __iter__(self) -> Iterator[Frame]:
        i = 0
        next_t = time.monotonic()
        while True:
            for p in self.paths:
                if self.fps:
                    delay = next_t - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    next_t += 1.0 / self.fps
                try:
                    image = decode_image(p.read_bytes(), str(p))
                except (OSError, SampleError) as e:
                    if self.strict:
                        raise
                    log.warning("skipping %s: %s", p, e, extra={"event": "frame_skipped"})
                    continue
                yield Frame(i, image, p.name, None, time.time())
                i += 1
            if not self.loop:
                return


class VideoSource(FrameSource):
    """A video file (path) or a camera (integer index, or a string of digits) via OpenCV."""

    def __init__(self, spec: str | int, limit: int | None = None):
        import cv2

        self.spec = int(spec) if isinstance(spec, str) and spec.isdigit() else spec
        if isinstance(self.spec, str) and not Path(self.spec).is_file():
            raise SampleError(f"{self.spec}: no such video file")
        self.cap = cv2.VideoCapture(self.spec)
        if not self.cap.isOpened():
            raise SampleError(f"cannot open video source {spec!r}")
        self.limit = limit

    def __iter__(self) -> Iterator[Frame]:
        i = 0
        while self.limit is None or i < self.limit:
            ok, image = self.cap.read()
            if not ok or image is None:
                return
            if image.ndim == 2:  # some cameras give grey frames
                image = np.repeat(image[:, :, None], 3, axis=2)
            yield Frame(i, np.ascontiguousarray(image[:, :, :3]), f"video:{i}", None, time.time())
            i += 1

    def close(self) -> None:
        self.cap.release()
