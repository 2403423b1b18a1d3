"""A robot's recording on disk: the frames it saw, with the TaskNet's proposals and what it published.

The robot agent writes it (``fleet agent --record DIR``); the cloud side reads it to choose the
frames worth a person's time and to export them for labelling. Both sides share this module,
so the layout is written once::

    DIR/
      frames/<seq>.png     the image as the robot saw it (BGR, lossless; compressed or not), seq = 10 digits
      frames/<seq>.npz     proposals   float32 [N, 7]  the TaskNet's raw rows (docs/architecture.md)
                           detections  float32 [M, 6]  published: pixel x1, y1, x2, y2, score, label
                           meta        a JSON string: source_id, stamp_ns, mode, adapter_version,
                                       frame (the agent's frame index)

A frame is complete when its ``.npz`` exists: the image is written first and the ``.npz`` is
renamed into place last (each file written beside and renamed, 0600 in 0700 folders), so a reader never sees half a frame (a crash leaves at most an orphan
``.png``, which ``read_recording`` ignores). ``.npz`` files are read with ``allow_pickle=False``.
"""
from __future__ import annotations

import io
import json
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perception_common.private_files import write_private

__all__ = ["RecordingError", "RecordedFrame", "FRAMES_DIR", "frame_stem", "png_params", "encode_frame", "write_frame",
           "read_recording"]

FRAMES_DIR = "frames"
_STEM = re.compile(r"^\d{10}$")


class RecordingError(ValueError):
    """A recording, or one frame of it, that cannot be read; the message names the frame."""


@dataclass(frozen=True)
class RecordedFrame:
    seq: int
    image_path: Path
    proposals: np.ndarray  # float32 [N, 7]
    detections: np.ndarray  # float32 [M, 6] pixel xyxy, score, label
    source_id: str = ""
    stamp_ns: int = 0
    mode: str = ""  # the frame's detection mode: "adapted", "tasknet" or "none"
    adapter_version: int | None = None
    frame: int = 0  # the agent's frame index

    def load_image(self) -> np.ndarray:
        """uint8 [H, W, 3] BGR."""
        image = cv2.imread(str(self.image_path), cv2.IMREAD_COLOR)
        if image is None:
            raise RecordingError(f"{self.image_path.name}: unreadable image")
        return image


def frame_stem(seq: int) -> str:
    if seq < 0 or seq >= 10**10:
        raise RecordingError(f"frame number {seq} out of range")
    return f"{seq:010d}"


def png_params(compress: bool) -> list[int]:
    """cv2.imencode's parameters for a recorded frame's PNG. Uncompressed (stored deflate
    blocks, rows unfiltered): about 0.4 ms of CPU for a 320x240 frame, against about 5 ms for
    OpenCV's default compression (run-length deflate of sub-filtered rows, which a noisy camera
    frame shrinks to only about 55 %); the recorder's thread competes with the frame loop for
    the robot's CPU (benchmarks/bench_recording.py). Both read back the same pixels."""
    if compress:
        return [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]  # OpenCV's default: stated, not implied
    return [cv2.IMWRITE_PNG_COMPRESSION, 0, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]


def encode_frame(image: np.ndarray, proposals: np.ndarray, detections: np.ndarray, *, source_id: str = "",
                 stamp_ns: int = 0, mode: str = "", adapter_version: int | None = None,
                 frame: int = 0, compress: bool = False) -> tuple[bytes, bytes]:
    """(PNG bytes, NPZ bytes) of one frame: the encoding work, done off the frame loop's thread;
    the PNG compressed or not as ``png_params`` says."""
    ok, png = cv2.imencode(".png", image, png_params(compress))
    if not ok:
        raise RecordingError("the image could not be encoded")
    meta = {"source_id": str(source_id), "stamp_ns": int(stamp_ns), "mode": str(mode),
            "adapter_version": None if adapter_version is None else int(adapter_version), "frame": int(frame)}
    buf = io.BytesIO()
    np.savez(buf, proposals=np.asarray(proposals, np.float32).reshape(-1, 7),
             detections=np.asarray(detections, np.float32).reshape(-1, 6), meta=np.array(json.dumps(meta)))
    return png.tobytes(), buf.getvalue()


def write_frame(folder: str | Path, seq: int, png: bytes, npz: bytes) -> int:
    """Write one encoded frame into ``folder``'s frames/ (created); returns the bytes written."""
    frames = Path(folder) / FRAMES_DIR
    stem = frame_stem(seq)
    # the robot's camera frames are private (0600 in a 0700 folder, whatever the umask); no
    # fsync: a frame lost in a power cut is one frame of a recording, not a stored fact
    write_private(frames / f"{stem}.png", png, fsync=False)
    write_private(frames / f"{stem}.npz", npz, fsync=False)  # last: the frame is complete from here on
    return len(png) + len(npz)


def _read_frame(npz_path: Path) -> RecordedFrame:
    name = npz_path.name
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            proposals = np.asarray(z["proposals"], np.float32)
            detections = np.asarray(z["detections"], np.float32)
            meta = json.loads(str(z["meta"]))
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as e:
        raise RecordingError(f"{name}: not a recorded frame ({type(e).__name__})") from None
    if proposals.ndim != 2 or proposals.shape[1] != 7 or detections.ndim != 2 or detections.shape[1] != 6:
        raise RecordingError(f"{name}: proposals must be [N, 7] and detections [M, 6]")
    if not isinstance(meta, dict):
        raise RecordingError(f"{name}: meta must be a JSON object")
    version = meta.get("adapter_version")
    return RecordedFrame(int(npz_path.stem), npz_path.with_suffix(".png"), proposals, detections,
                         str(meta.get("source_id", "")), int(meta.get("stamp_ns", 0)), str(meta.get("mode", "")),
                         None if version is None else int(version), int(meta.get("frame", 0)))


def read_recording(folder: str | Path) -> list[RecordedFrame]:
    """The complete frames of a recording, oldest first; RecordingError if it has none."""
    frames = Path(folder) / FRAMES_DIR
    if not frames.is_dir():
        raise RecordingError(f"{Path(folder).name}: not a recording (no {FRAMES_DIR}/ folder)")
    out = [_read_frame(p) for p in sorted(frames.glob("*.npz")) if _STEM.match(p.stem)
           and p.with_suffix(".png").exists()]
    if not out:
        raise RecordingError(f"{Path(folder).name}: the recording has no complete frame")
    return out
