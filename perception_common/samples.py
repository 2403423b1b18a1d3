"""Labelled samples and their file formats.

A ``Sample`` is one image with its ground-truth door boxes. It is what the simulator renders,
what the TaskNet and R2SNet train on, and what a robot uploads when it onboards (as COCO JSON +
image files, the common exchange format; Pascal VOC and YOLO folders convert to it).

Reading a dataset folder is reading untrusted input (an upload): every image name found in an
annotation file must resolve inside the dataset folder (``member_path``), every image goes
through the one safe decoder (``perception_common.images``: byte and pixel caps checked before
decoding), and error messages name files relative to the dataset folder, never a server path.

Conventions: images are OpenCV BGR ``uint8 [H, W, 3]``; boxes pixel ``xyxy`` float32 [n, 4];
labels int64 [n] with 0 = closed, 1 = open (`perception_common.CLASS_NAMES`); COCO category
ids are label + 1.
"""
from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from perception_common import CLASS_NAMES
from perception_common.images import ImageError, ImageLimits
from perception_common.images import decode_image as safe_decode

__all__ = ["FILE_META", "SampleError", "Sample", "validate_sample", "CLASS_ALIASES", "class_label", "member_path",
           "relative_name", "decode_image", "read_image_file", "read_text_file", "COCO_FILE_NAMES",
           "COCO_SPLITS", "coco_document", "CocoWriter", "write_coco", "parse_coco", "coco_files",
           "iter_coco", "read_coco"]


# Sample.meta key of a sample read from a dataset folder: its image file, relative to the folder
# (the orchestrator stores the file as uploaded, fleet/services/uploads.py).
FILE_META = "file"


class SampleError(ValueError):
    """A sample or a sample file that cannot be used; the message says what and where."""


@dataclass
class Sample:
    image: np.ndarray  # uint8 [H, W, 3] BGR
    boxes: np.ndarray  # float32 [n, 4] pixel xyxy
    labels: np.ndarray  # int64 [n], 0 closed / 1 open
    image_id: str = ""
    # bool [n]; VOC-style "difficult" (ignored in mAP). None: none is (an array after __post_init__)
    difficult: np.ndarray = None  # type: ignore[assignment]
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


# ------------------------------------------------------------------------ class names
CLASS_ALIASES = {
    "door_closed": "closed", "closed_door": "closed", "closed-door": "closed", "door-closed": "closed",
    "door_open": "open", "open_door": "open", "open-door": "open", "door-open": "open",
}


def class_label(name: Any, where: str) -> int:
    """A class name -> label id (0 closed, 1 open), case-insensitive, after CLASS_ALIASES;
    SampleError for anything else."""
    n = str(name).strip().lower()
    n = CLASS_ALIASES.get(n, n)
    if n not in CLASS_NAMES:
        raise SampleError(f"{where}: unknown class {_short(name)}; known: {', '.join(CLASS_NAMES)} "
                          f"(or an alias such as {', '.join(sorted(CLASS_ALIASES)[:2])})")
    return CLASS_NAMES.index(n)


def _short(value: Any, n: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


# ------------------------------------------------------------------ files of a dataset
def member_path(root: Path, name: Any, where: str, base: Path | None = None) -> Path:
    """The file an annotation names (``name``, relative to ``base``, a folder inside ``root``;
    default ``root``) -> its path under ``root``.

    SampleError unless ``name`` is a plain relative path that stays inside ``root``: absolute
    paths, drive letters and ``..`` are refused before the filesystem is touched, and a link
    that leads outside is refused after resolving it. The message is the same whether or not
    something exists at the named place outside, so it tells nothing about the server."""
    if not isinstance(name, str) or not name.strip() or "\x00" in name:
        raise SampleError(f"{where}: must be a non-empty file name, got {_short(name)}")
    rel = PurePosixPath(name.replace("\\", "/"))
    if rel.is_absolute() or re.match(r"^[A-Za-z]:", rel.as_posix()) or ".." in rel.parts:
        # The name is not echoed: it may spell a server path, and the answer must not vary with it.
        raise SampleError(f"{where}: not a file name inside the dataset folder (absolute paths, drive "
                          "letters and '..' are refused)")
    path = (base or root) / rel
    try:
        inside = path.resolve().is_relative_to(root.resolve())
    except (OSError, RuntimeError):  # a link loop
        inside = False
    if not inside:
        raise SampleError(f"{where}: {_short(name)} leads outside the dataset folder (a link?)")
    return path


def relative_name(root: Path, path: Path) -> str:
    """``path`` as shown in messages: relative to the dataset folder ``root``."""
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.name


def decode_image(data: bytes, where: str = "image", limits: ImageLimits | None = None) -> np.ndarray:
    """Encoded image bytes -> BGR uint8 [H, W, 3] through the safe decoder; SampleError if it is
    refused (too many bytes or pixels, a format whose size cannot be probed, corrupt)."""
    try:
        return safe_decode(data, limits or ImageLimits())
    except ImageError as e:
        raise SampleError(f"{where}: not a decodable image: {e}") from None


def read_image_file(path: Path, where: str, limits: ImageLimits | None = None) -> np.ndarray:
    """An image file -> BGR uint8 [H, W, 3]; its size is checked before it is read."""
    limits = limits or ImageLimits()
    try:
        size = path.stat().st_size
        if size > limits.max_bytes:
            raise SampleError(f"{where}: image of {size} bytes exceeds the cap of {limits.max_bytes} bytes")
        data = path.read_bytes()
    except OSError as e:  # e.strerror only: str(e) would show the full path
        raise SampleError(f"{where}: cannot read the image ({e.strerror or type(e).__name__})") from None
    return decode_image(data, where, limits)


def read_text_file(path: Path, where: str, max_bytes: int = 16 * 2**20) -> str:
    """A UTF-8 annotation file -> text; SampleError (naming ``where``) if unreadable, too large
    or not UTF-8."""
    try:
        if path.stat().st_size > max_bytes:
            raise SampleError(f"{where}: annotation file larger than {max_bytes} bytes")
        data = path.read_bytes()
    except OSError as e:
        raise SampleError(f"{where}: cannot read ({e.strerror or type(e).__name__})") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise SampleError(f"{where}: not UTF-8 text (invalid byte at offset {e.start})") from None


# ----------------------------------------------------------------------------------- COCO
# Names of the annotation file in a COCO folder: ours, and Roboflow's (one per split folder).
COCO_FILE_NAMES = ("annotations.json", "_annotations.coco.json")
COCO_SPLITS = ("train", "valid", "val", "test")


def _coco_entries(img_id: int, name: str, s: Sample, ann_id: int) -> tuple[dict, list[dict]]:
    image = {"id": img_id, "file_name": name, "width": s.width, "height": s.height}
    annotations: list[dict] = []
    for box, label, diff in zip(s.boxes, s.labels, s.difficult):
        x0, y0, x1, y1 = (float(v) for v in box)
        annotations.append({
            "id": ann_id + len(annotations), "image_id": img_id, "category_id": int(label) + 1,
            "bbox": [x0, y0, x1 - x0, y1 - y0], "area": (x1 - x0) * (y1 - y0),
            "iscrowd": 0, "ignore": int(bool(diff)),
        })
    return image, annotations


def _coco_categories() -> list[dict]:
    return [{"id": i + 1, "name": n, "supercategory": "door"} for i, n in enumerate(CLASS_NAMES)]


def coco_document(samples: Iterable[Sample], file_names: list[str]) -> dict:
    """COCO detection JSON for ``samples`` whose images are stored as ``file_names``."""
    images: list[dict] = []
    annotations: list[dict] = []
    for img_id, (s, name) in enumerate(zip(samples, file_names), start=1):
        image, anns = _coco_entries(img_id, name, s, len(annotations) + 1)
        images.append(image)
        annotations += anns
    return {"images": images, "annotations": annotations, "categories": _coco_categories()}


class CocoWriter:
    """Write samples one at a time as ``folder/images/<id><ext>`` + ``folder/annotations.json``,
    so only the sample being written is in memory. The JSON is written last (``close``) and
    atomically, so a folder with an annotations file is always complete."""

    def __init__(self, folder: str | Path, ext: str = ".png", jpeg_quality: int = 95) -> None:
        self.folder = Path(folder)
        (self.folder / "images").mkdir(parents=True, exist_ok=True)
        self.ext, self.jpeg_quality = ext, jpeg_quality
        self.images: list[dict] = []
        self.annotations: list[dict] = []

    def add(self, s: Sample) -> str:
        import cv2

        name = f"images/{(s.image_id or f'{len(self.images):06d}')}{self.ext}"
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality] if self.ext in (".jpg", ".jpeg") else []
        if not cv2.imwrite(str(self.folder / name), s.image, params):
            raise SampleError(f"could not write {name}")
        image, anns = _coco_entries(len(self.images) + 1, name, s, len(self.annotations) + 1)
        self.images.append(image)
        self.annotations += anns
        return name

    def add_file(self, s: Sample, name: str) -> str:
        """Record ``s`` whose image is stored already, as ``folder/<name>`` (e.g. as uploaded,
        not re-encoded; several samples may name one file) -> ``name``."""
        image, anns = _coco_entries(len(self.images) + 1, name, s, len(self.annotations) + 1)
        self.images.append(image)
        self.annotations += anns
        return name

    def close(self) -> Path:
        doc = {"images": self.images, "annotations": self.annotations, "categories": _coco_categories()}
        path = self.folder / "annotations.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc))
        os.replace(tmp, path)
        return path


def write_coco(samples: list[Sample], folder: str | Path, ext: str = ".png", jpeg_quality: int = 95) -> Path:
    """Write ``samples`` as ``folder/images/*.png`` + ``folder/annotations.json``; the path of
    the annotations file."""
    writer = CocoWriter(folder, ext, jpeg_quality)
    for s in samples:
        writer.add(s)
    return writer.close()


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _number(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SampleError(f"{where} must be a number, got {_short(v)}")
    try:
        x = float(v)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise SampleError(f"{where} must be finite, got {_short(v)}")
    return x


def _list_field(doc: dict, key: str, where: str, required: bool) -> list:
    value = doc.get(key)
    if value is None and not required:
        return []
    if not isinstance(value, list):
        raise SampleError(f"{where}: '{key}' must be a list, got {type(value).__name__}")
    return value


def parse_coco(doc: Any, where: str = "annotations") -> list[tuple[dict, np.ndarray, np.ndarray, np.ndarray]]:
    """Validate a COCO document's structure -> [(image entry, boxes xyxy, labels, difficult)].

    Category names (not ids) are mapped to classes, with the aliases of ``class_label``, so
    files from other tools work. A category no annotation uses may be anything (Roboflow puts a
    root category such as "doors" first); an annotation of a non-door category is an error.
    Every error names the file and the field, e.g. ``annotations[3].bbox``."""
    if not isinstance(doc, dict) or not isinstance(doc.get("images"), list):
        raise SampleError(f"{where}: not a COCO detection document (no 'images' list)")
    annotations = _list_field(doc, "annotations", where, required=False)
    cats = doc.get("categories")
    cats = [{"id": i + 1, "name": n} for i, n in enumerate(CLASS_NAMES)] if cats is None else _list_field(doc, "categories", where, True)
    used = {a.get("category_id") for a in annotations if isinstance(a, dict) and _is_int(a.get("category_id"))}
    cat_to_label: dict[int, int] = {}
    for i, c in enumerate(cats):
        tag = f"{where}: categories[{i}]"
        if not isinstance(c, dict) or not _is_int(c.get("id")) or not isinstance(c.get("name"), str):
            raise SampleError(f"{tag} must be an object with an integer 'id' and a string 'name', got {_short(c)}")
        try:
            cat_to_label[c["id"]] = class_label(c["name"], f"{tag}.name")
        except SampleError as e:
            if c["id"] in used:
                raise SampleError(f"{e} (annotations use category id {c['id']})") from None
    per_image: dict = {}
    for i, im in enumerate(doc["images"]):
        tag = f"{where}: images[{i}]"
        if not isinstance(im, dict) or "id" not in im or "file_name" not in im:
            raise SampleError(f"{tag}: image entry without id/file_name: {_short(im)}")
        if not (_is_int(im["id"]) or isinstance(im["id"], str)):
            raise SampleError(f"{tag}.id must be an integer or a string, got {_short(im['id'])}")
        if not isinstance(im["file_name"], str) or not im["file_name"]:
            raise SampleError(f"{tag}.file_name must be a non-empty string, got {_short(im['file_name'])}")
        if im["id"] in per_image:
            raise SampleError(f"{tag}.id {_short(im['id'])} is used by another image too")
        per_image[im["id"]] = (im, [], [], [])
    for j, a in enumerate(annotations):
        tag = f"{where}: annotations[{j}]"
        if not isinstance(a, dict):
            raise SampleError(f"{tag} must be an object, got {_short(a)}")
        image_id = a.get("image_id")
        if not (_is_int(image_id) or isinstance(image_id, str)) or image_id not in per_image:
            raise SampleError(f"{tag}.image_id {_short(image_id)} names no image of 'images'")
        cid = a.get("category_id")
        if not _is_int(cid) or cid not in cat_to_label:
            raise SampleError(f"{tag}.category_id {_short(cid)} names no category of 'categories'")
        bbox = a.get("bbox")
        if not isinstance(bbox, list) or len(bbox) != 4:
            raise SampleError(f"{tag}.bbox must be a list [x, y, width, height], got {_short(bbox)}")
        x, y, w, h = (_number(v, f"{tag}.bbox[{k}]") for k, v in enumerate(bbox))
        entry = per_image[image_id]
        entry[1].append([x, y, x + w, y + h])
        entry[2].append(cat_to_label[cid])
        entry[3].append(bool(a.get("ignore", 0) or a.get("iscrowd", 0)))
    return [(im, np.asarray(b, np.float32).reshape(-1, 4), np.asarray(lab, np.int64), np.asarray(d, bool))
            for im, b, lab, d in per_image.values()]


def coco_files(folder_or_json: str | Path) -> tuple[Path, list[Path]]:
    """(dataset root, its COCO annotation files). Accepted: a JSON path; a folder with
    ``annotations.json`` or Roboflow's ``_annotations.coco.json``; a Roboflow export whose split
    folders (train/ valid/ test/) each hold one. SampleError when there is none."""
    p = Path(folder_or_json)
    if p.is_file():
        return p.parent, [p]
    for name in COCO_FILE_NAMES:
        if (p / name).is_file():
            return p, [p / name]
    splits = [p / d / n for d in COCO_SPLITS for n in COCO_FILE_NAMES if (p / d / n).is_file()]
    if splits:
        return p, splits
    raise SampleError(f"no COCO annotations ({' or '.join(COCO_FILE_NAMES)}, "
                      f"here or in {'/'.join(COCO_SPLITS)} split folders)")


def iter_coco(folder_or_json: str | Path, validate: bool = True, limits: ImageLimits | None = None) -> Iterator[Sample]:
    """The samples of a COCO dataset (see ``coco_files``), one at a time. Image file names are
    relative to their annotation file and must stay inside the dataset folder."""
    root, paths = coco_files(folder_or_json)
    for path in paths:
        where = relative_name(root, path)
        try:
            doc = json.loads(read_text_file(path, where))
        except (json.JSONDecodeError, RecursionError) as e:
            raise SampleError(f"{where}: cannot read COCO JSON ({e})") from None
        prefix = "" if path.parent == root else f"{relative_name(root, path.parent)}_"
        for i, (im, boxes, labels, diff) in enumerate(parse_coco(doc, where)):
            img_path = member_path(root, im["file_name"], f"{where}: images[{i}].file_name", base=path.parent)
            img_where = relative_name(root, img_path)
            s = Sample(read_image_file(img_path, img_where, limits), boxes, labels,
                       prefix + Path(im["file_name"]).stem, diff, {FILE_META: img_where})
            if validate:
                validate_sample(s, img_where)
            yield s


def read_coco(folder_or_json: str | Path, validate: bool = True, limits: ImageLimits | None = None) -> list[Sample]:
    """Read a COCO dataset (a folder, a Roboflow export or a JSON path) -> samples."""
    return list(iter_coco(folder_or_json, validate, limits))
