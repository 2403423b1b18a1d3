"""Labelled samples and their file formats.

A ``Sample`` is one image with its ground-truth door boxes. It is what the simulator renders,
what the TaskNet and R2SNet train on, and what a robot uploads when it onboards (as COCO JSON +
image files, the common exchange format; Pascal VOC and YOLO folders convert to it).

Conventions: images are OpenCV BGR ``uint8 [H, W, 3]``; boxes pixel ``xyxy`` float32 [n, 4];
labels int64 [n] with 0 = closed, 1 = open (`perception_common.CLASS_NAMES`); COCO category
ids are label + 1.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from perception_common import CLASS_NAMES


class SampleError(ValueError):
    """A sample or a sample file that cannot be used; the message says what and where."""


@dataclass
class Sample:
    image: np.ndarray  # uint8 [H, W, 3] BGR
    boxes: np.ndarray  # float32 [n, 4] pixel xyxy
    labels: np.ndarray  # int64 [n], 0 closed / 1 open
    image_id: str = ""
    difficult: np.ndarray | None = None  # bool [n]; VOC-style "difficult" (ignored in mAP)
    meta: dict = field(default_factory=dict)

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    def __post_init__(self) -> None:
        self.boxes = np.asarray(self.boxes, dtype=np.float32).reshape(-1, 4)
        self.labels = np.asarray(self.labels, dtype=np.int64).reshape(-1)
        if self.difficult is None:
            self.difficult = np.zeros(len(self.labels), dtype=bool)
        else:
            self.difficult = np.asarray(self.difficult, dtype=bool).reshape(-1)


def validate_sample(s: Sample, where: str = "") -> None:
    """Raise SampleError unless the image is HxWx3 uint8 and every box is finite, inside the
    image, non-empty and of a known class."""
    tag = f"{where}: " if where else ""
    img = s.image
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise SampleError(f"{tag}image must be uint8 [H, W, 3], got {getattr(img, 'dtype', type(img))} {getattr(img, 'shape', '')}")
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise SampleError(f"{tag}image of {img.shape[1]}x{img.shape[0]} is too small")
    if len(s.boxes) != len(s.labels) or len(s.difficult) != len(s.labels):
        raise SampleError(f"{tag}{len(s.boxes)} boxes but {len(s.labels)} labels")
    if len(s.boxes):
        if not np.isfinite(s.boxes).all():
            raise SampleError(f"{tag}box coordinates must be finite (NaN or inf found)")
        x0, y0, x1, y1 = s.boxes.T
        if (x1 <= x0).any() or (y1 <= y0).any():
            raise SampleError(f"{tag}boxes must have x1 > x0 and y1 > y0")
        tol = 1.0
        if (x0 < -tol).any() or (y0 < -tol).any() or (x1 > s.width + tol).any() or (y1 > s.height + tol).any():
            raise SampleError(f"{tag}box outside the {s.width}x{s.height} image")
        bad = set(s.labels.tolist()) - set(range(len(CLASS_NAMES)))
        if bad:
            raise SampleError(f"{tag}unknown class id(s) {sorted(bad)}; known: {dict(enumerate(CLASS_NAMES))}")


# ----------------------------------------------------------------------------------- COCO
def coco_document(samples: Iterable[Sample], file_names: list[str]) -> dict:
    """COCO detection JSON for ``samples`` whose images are stored as ``file_names``."""
    images, annotations = [], []
    ann_id = 1
    for img_id, (s, name) in enumerate(zip(samples, file_names), start=1):
        images.append({"id": img_id, "file_name": name, "width": s.width, "height": s.height})
        for box, label, diff in zip(s.boxes, s.labels, s.difficult):
            x0, y0, x1, y1 = (float(v) for v in box)
            annotations.append({
                "id": ann_id, "image_id": img_id, "category_id": int(label) + 1,
                "bbox": [x0, y0, x1 - x0, y1 - y0], "area": (x1 - x0) * (y1 - y0),
                "iscrowd": 0, "ignore": int(bool(diff)),
            })
            ann_id += 1
    categories = [{"id": i + 1, "name": n, "supercategory": "door"} for i, n in enumerate(CLASS_NAMES)]
    return {"images": images, "annotations": annotations, "categories": categories}


def write_coco(samples: list[Sample], folder: str | Path, ext: str = ".png", jpeg_quality: int = 95) -> Path:
    """Write ``samples`` as ``folder/images/*.png`` + ``folder/annotations.json``.
    Returns the annotations path. The JSON is written last and atomically, so a folder with an
    annotations file is always complete."""
    import cv2

    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    names = []
    for i, s in enumerate(samples):
        name = f"images/{(s.image_id or f'{i:06d}')}{ext}"
        params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if ext in (".jpg", ".jpeg") else []
        if not cv2.imwrite(str(folder / name), s.image, params):
            raise SampleError(f"could not write {folder / name}")
        names.append(name)
    doc = coco_document(samples, names)
    path = folder / "annotations.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc))
    os.replace(tmp, path)
    return path


def parse_coco(doc: dict, where: str = "annotations") -> list[tuple[dict, np.ndarray, np.ndarray, np.ndarray]]:
    """Validate a COCO document's structure -> [(image entry, boxes xyxy, labels, difficult)].
    Category names (not ids) are mapped to classes, so files from other tools work."""
    if not isinstance(doc, dict) or not isinstance(doc.get("images"), list):
        raise SampleError(f"{where}: not a COCO detection document (no 'images' list)")
    cats = doc.get("categories") or [{"id": i + 1, "name": n} for i, n in enumerate(CLASS_NAMES)]
    cat_to_label = {}
    for c in cats:
        name = str(c.get("name", "")).lower()
        if name not in CLASS_NAMES:
            raise SampleError(f"{where}: unknown category {c.get('name')!r}; known: {', '.join(CLASS_NAMES)}")
        cat_to_label[c["id"]] = CLASS_NAMES.index(name)
    per_image: dict = {}
    for im in doc["images"]:
        if not isinstance(im, dict) or "id" not in im or "file_name" not in im:
            raise SampleError(f"{where}: image entry without id/file_name: {im!r:.80}")
        per_image[im["id"]] = (im, [], [], [])
    for a in doc.get("annotations", []):
        try:
            entry = per_image[a["image_id"]]
            x, y, w, h = (float(v) for v in a["bbox"])
            label = cat_to_label[a["category_id"]]
        except (KeyError, TypeError, ValueError) as e:
            raise SampleError(f"{where}: bad annotation {a!r:.120} ({e})") from None
        if not all(math.isfinite(v) for v in (x, y, w, h)):
            raise SampleError(f"{where}: annotation {a.get('id')} has a non-finite bbox")
        entry[1].append([x, y, x + w, y + h])
        entry[2].append(label)
        entry[3].append(bool(a.get("ignore", 0) or a.get("iscrowd", 0)))
    return [(im, np.asarray(b, np.float32).reshape(-1, 4), np.asarray(l, np.int64), np.asarray(d, bool))
            for im, b, l, d in per_image.values()]


def decode_image(data: bytes, where: str = "image") -> np.ndarray:
    """Encoded JPEG/PNG bytes -> BGR uint8 [H, W, 3]; SampleError if it does not decode."""
    import cv2

    arr = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(arr, cv2.IMREAD_COLOR) if arr.size else None
    if img is None:
        raise SampleError(f"{where}: not a decodable JPEG/PNG image ({len(data)} bytes)")
    return img


def read_coco(folder_or_json: str | Path, validate: bool = True) -> list[Sample]:
    """Read a COCO folder (``annotations.json`` + images relative to it) or a JSON path."""
    p = Path(folder_or_json)
    path = p / "annotations.json" if p.is_dir() else p
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SampleError(f"{path}: cannot read COCO JSON ({e})") from None
    samples = []
    for im, boxes, labels, diff in parse_coco(doc, str(path)):
        img_path = path.parent / im["file_name"]
        try:
            data = img_path.read_bytes()
        except OSError as e:
            raise SampleError(f"{img_path}: {e}") from None
        s = Sample(decode_image(data, str(img_path)), boxes, labels, Path(im["file_name"]).stem, diff)
        if validate:
            validate_sample(s, str(img_path))
        samples.append(s)
    return samples
