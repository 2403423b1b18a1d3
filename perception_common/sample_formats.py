"""Labelled sample folders in formats other than COCO: Pascal VOC XML and YOLO txt, including
the layouts Ultralytics and Roboflow export.

Both convert to ``Sample`` lists (and so to COCO with ``samples.write_coco``), on the robot's
side before an upload or on the orchestrator's side after one.

Layouts accepted (``folder`` is what the user points at):

- COCO: ``folder/annotations.json``, Roboflow's ``folder/_annotations.coco.json``, or a
  Roboflow export with one per split folder (``train/``, ``valid/``, ``test/``); images are
  relative to their JSON. See ``samples.iter_coco``.
- Pascal VOC: ``folder/Annotations/*.xml`` with images in ``folder/JPEGImages/`` (the VOC
  layout), or ``*.xml`` files next to their images, also in split folders (Roboflow's VOC
  export). Each XML names its image (``<filename>``), its ``<size>`` and ``<object>`` entries
  (``<name>``, ``<difficult>``, ``<bndbox>`` xmin ymin xmax ymax in pixels, taken as given).
- YOLO: ``folder/images/**`` with ``folder/labels/**/<stem>.txt`` (so the Ultralytics split
  layout ``images/train`` + ``labels/train`` works), or ``.txt`` files next to their images;
  or an Ultralytics ``data.yaml`` whose ``train`` / ``val`` / ``test`` entries name image
  folders (a string or a list), resolved against the folder holding data.yaml, with the
  Ultralytics fallback of dropping a leading ``../`` (Roboflow writes ``../train/images``). Its
  ``path`` entry is ignored: the dataset is always the folder data.yaml is in. A label file is
  found as Ultralytics does (the last ``images`` folder of the image's path replaced by
  ``labels``), else next to the image. Each line is ``class cx cy w h`` normalised to [0, 1].
  Class ids follow data.yaml ``names`` (a list or an id -> name map), else
  ``folder/classes.txt`` (one name per line), else 0 = closed, 1 = open.

Class names are matched case-insensitively against ``CLASS_NAMES``, after the aliases of
``samples.class_label`` (so ``door_open`` or ``open_door`` work). Every name found in a file
must resolve inside ``folder`` (``samples.member_path``). Anything else is a ``SampleError``
naming the file (relative to ``folder``) and the field.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from perception_common import CLASS_NAMES
from perception_common.images import ImageLimits
from perception_common.samples import (
    FILE_META,
    Sample,
    SampleError,
    class_label,
    coco_files,
    iter_coco,
    member_path,
    read_image_file,
    read_text_file,
    relative_name,
    validate_sample,
)

__all__ = ["IMAGE_EXTENSIONS", "FORMATS", "DATA_YAML_NAMES", "YOLO_SPLIT_KEYS", "detect_format",
           "parse_voc_xml", "iter_voc", "read_voc", "write_voc", "read_data_yaml", "parse_yolo_txt",
           "iter_yolo", "read_yolo", "write_yolo", "iter_samples", "read_samples"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
FORMATS = ("coco", "voc", "yolo")
DATA_YAML_NAMES = ("data.yaml", "data.yml", "dataset.yaml")
YOLO_SPLIT_KEYS = ("train", "val", "test")


def _checked(sample: Sample, where: str, validate: bool) -> Sample:
    if validate:
        validate_sample(sample, where)
    return sample


def _make_dirs(folder: str | Path, *names: str) -> Path:
    folder = Path(folder)
    for name in names:
        (folder / name).mkdir(parents=True, exist_ok=True)
    return folder


def detect_format(folder: str | Path) -> str:
    """'coco', 'voc' or 'yolo' from a folder's layout; SampleError when none fits."""
    p = Path(folder)
    if p.is_file() and p.suffix == ".json":
        return "coco"
    if not p.is_dir():
        raise SampleError(f"{p.name or p}: no such sample folder")
    try:
        coco_files(p)
        return "coco"
    except SampleError:
        pass
    if _data_yaml(p) is not None:
        return "yolo"
    if (p / "Annotations").is_dir() or any(p.glob("*.xml")) or any(p.glob("*/*.xml")):
        return "voc"
    if (p / "labels").is_dir() or any(p.glob("*.txt")):
        return "yolo"
    raise SampleError(f"{p.name or p}: not a COCO (annotations.json), Pascal VOC (Annotations/*.xml) or YOLO "
                      "(labels/*.txt or data.yaml) folder")


# ------------------------------------------------------------------------------ Pascal VOC
def _voc_image_path(folder: Path, xml_path: Path, filename: str, where: str) -> Path:
    dirs = (folder / "JPEGImages", xml_path.parent, folder, folder / "images")
    for d in dirs:
        candidate = member_path(folder, filename, f"{where}: <filename>", base=d)
        if candidate.is_file():
            return candidate
    stem = Path(filename).stem or xml_path.stem
    for d in (folder / "JPEGImages", xml_path.parent, folder / "images"):
        for ext in IMAGE_EXTENSIONS:
            candidate = member_path(folder, f"{stem}{ext}", f"{where}: <filename>", base=d)
            if candidate.is_file():
                return candidate
    raise SampleError(f"{where}: image {filename!r:.80} named by <filename> is not in the dataset "
                      "(looked in JPEGImages/, images/ and beside the XML)")


def parse_voc_xml(text: str | bytes, where: str) -> tuple[str, tuple[int, int] | None, np.ndarray, np.ndarray, np.ndarray]:
    """One VOC XML -> (filename, (width, height) or None, boxes xyxy [n, 4], labels [n], difficult [n])."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise SampleError(f"{where}: not valid XML ({e})") from None
    if root.tag != "annotation":
        raise SampleError(f"{where}: root element is <{root.tag}>, expected <annotation>")
    filename = (root.findtext("filename") or "").strip()
    size = None
    if root.find("size") is not None:
        try:
            size = (int(float(root.findtext("size/width") or "")), int(float(root.findtext("size/height") or "")))
        except (TypeError, ValueError, OverflowError):
            raise SampleError(f"{where}: <size> needs numeric <width> and <height>") from None
    boxes, labels, difficult = [], [], []
    for i, obj in enumerate(root.findall("object")):
        label = class_label(obj.findtext("name") or "", f"{where} object {i} <name>")
        bb = obj.find("bndbox")
        if bb is None:
            raise SampleError(f"{where} object {i}: no <bndbox>")
        try:
            box = [float(bb.findtext(t) or "") for t in ("xmin", "ymin", "xmax", "ymax")]
        except (TypeError, ValueError):
            raise SampleError(f"{where} object {i}: <bndbox> needs numeric xmin ymin xmax ymax") from None
        boxes.append(box)
        labels.append(label)
        difficult.append((obj.findtext("difficult") or "0").strip() in ("1", "true", "True"))
    return (filename, size, np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labels, np.int64),
            np.asarray(difficult, bool))


def iter_voc(folder: str | Path, validate: bool = True, limits: ImageLimits | None = None) -> Iterator[Sample]:
    """A Pascal VOC folder -> samples (sorted by XML path), one at a time."""
    folder = Path(folder)
    if (folder / "Annotations").is_dir():
        xmls = sorted((folder / "Annotations").glob("*.xml"))
    else:
        xmls = sorted([*folder.glob("*.xml"), *folder.glob("*/*.xml")])
    if not xmls:
        raise SampleError("no VOC *.xml annotation files")
    for xml_path in xmls:
        where = relative_name(folder, xml_path)
        member_path(folder, where, where)  # an XML reached through a link to outside is refused
        filename, size, boxes, labels, diff = parse_voc_xml(read_text_file(xml_path, where).encode(), where)
        img_path = _voc_image_path(folder, xml_path, filename or xml_path.stem, where)
        image = read_image_file(img_path, relative_name(folder, img_path), limits)
        if size is not None and size != (image.shape[1], image.shape[0]):
            raise SampleError(f"{where}: <size> says {size[0]}x{size[1]} but {img_path.name} is {image.shape[1]}x{image.shape[0]}")
        stem = img_path.stem if xml_path.parent in (folder, folder / "Annotations") else f"{xml_path.parent.name}_{img_path.stem}"
        yield _checked(Sample(image, boxes, labels, stem, diff, {FILE_META: relative_name(folder, img_path)}), where, validate)


def read_voc(folder: str | Path, validate: bool = True, limits: ImageLimits | None = None) -> list[Sample]:
    return list(iter_voc(folder, validate, limits))


def write_voc(samples: list[Sample], folder: str | Path) -> Path:
    """Write ``folder/JPEGImages/*.png`` + ``folder/Annotations/*.xml`` (for exports and tests)."""
    import cv2

    folder = _make_dirs(folder, "JPEGImages", "Annotations")
    for i, s in enumerate(samples):
        stem = s.image_id or f"{i:06d}"
        if not cv2.imwrite(str(folder / "JPEGImages" / f"{stem}.png"), s.image):
            raise SampleError(f"could not write JPEGImages/{stem}.png")
        root = ET.Element("annotation")
        ET.SubElement(root, "filename").text = f"{stem}.png"
        size = ET.SubElement(root, "size")
        for tag, v in (("width", s.width), ("height", s.height), ("depth", 3)):
            ET.SubElement(size, tag).text = str(v)
        for box, label, diff in zip(s.boxes, s.labels, s.difficult):
            obj = ET.SubElement(root, "object")
            ET.SubElement(obj, "name").text = CLASS_NAMES[int(label)]
            ET.SubElement(obj, "difficult").text = "1" if diff else "0"
            bb = ET.SubElement(obj, "bndbox")
            for tag, v in zip(("xmin", "ymin", "xmax", "ymax"), box):
                ET.SubElement(bb, tag).text = f"{float(v):.2f}"
        ET.ElementTree(root).write(folder / "Annotations" / f"{stem}.xml")
    return folder


# ------------------------------------------------------------------------------------ YOLO
def _data_yaml(folder: Path) -> Path | None:
    for name in DATA_YAML_NAMES:
        if (folder / name).is_file():
            return folder / name
    return None


def read_data_yaml(folder: Path, path: Path) -> tuple[list[Path], list[str] | None]:
    """An Ultralytics data.yaml -> (image folders of its splits, class names or None)."""
    import yaml

    where = relative_name(folder, path)
    try:
        doc = yaml.safe_load(read_text_file(path, where, max_bytes=1 << 20))
    except yaml.YAMLError as e:
        raise SampleError(f"{where}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise SampleError(f"{where}: must be a mapping with train/val/test and names, got {type(doc).__name__}")
    dirs: list[Path] = []
    for key in YOLO_SPLIT_KEYS:
        value = doc.get(key)
        if value is None:
            continue
        for i, entry in enumerate(value if isinstance(value, list) else [value]):
            field = f"{where}: '{key}'" + (f"[{i}]" if isinstance(value, list) else "")
            d = _split_dir(folder, entry, field)
            if d not in dirs:
                dirs.append(d)
    if not dirs:
        raise SampleError(f"{where}: names no image folder ('train', 'val' or 'test')")
    names = doc.get("names")
    if names is None:
        return dirs, None
    if isinstance(names, dict):
        if not all(isinstance(k, int) and not isinstance(k, bool) for k in names) or sorted(names) != list(range(len(names))):
            raise SampleError(f"{where}: 'names' must map the ids 0..n-1 to class names, got keys {sorted(map(str, names))[:8]}")
        names = [names[k] for k in range(len(names))]
    if not isinstance(names, list) or not all(isinstance(n, (str, int, float)) for n in names):
        raise SampleError(f"{where}: 'names' must be a list of class names or an id -> name map")
    nc = doc.get("nc")
    if nc is not None and nc != len(names):
        raise SampleError(f"{where}: 'nc' is {nc!r:.20} but 'names' lists {len(names)} classes")
    return dirs, [str(n) for n in names]


def _split_dir(folder: Path, entry: Any, field: str) -> Path:
    """One data.yaml split entry -> an image folder inside ``folder``."""
    if not isinstance(entry, str) or not entry.strip():
        raise SampleError(f"{field} must be a folder name, got {entry!r:.60}")
    candidates = [entry] + ([entry[3:]] if entry.startswith("../") else [])
    for name in candidates:
        try:
            d = member_path(folder, name, field)
        except SampleError:
            if name is candidates[-1]:
                raise
            continue
        if d.is_dir():
            return d
        if d.is_file():
            raise SampleError(f"{field} names an image list file {name!r:.60}; only image folders are supported")
    raise SampleError(f"{field}: image folder {entry!r:.60} is not in the dataset")


def _yolo_class_names(folder: Path) -> list[str] | None:
    path = folder / "classes.txt"
    if not path.is_file():
        return None
    text = read_text_file(path, "classes.txt")
    return [line.strip() for line in text.splitlines() if line.strip()]


def parse_yolo_txt(text: str, width: int, height: int, where: str,
                   names: list[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """YOLO label lines -> (boxes pixel xyxy [n, 4], labels [n])."""
    boxes, labels = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        tag = f"{where}:{lineno}"
        if len(parts) != 5:
            raise SampleError(f"{tag}: expected 'class cx cy w h', got {line.strip()!r:.60}")
        try:
            cls = int(parts[0])
            cx, cy, w, h = (float(v) for v in parts[1:])
        except ValueError:
            raise SampleError(f"{tag}: non-numeric values in {line.strip()!r:.60}") from None
        if not all(np.isfinite([cx, cy, w, h])):
            raise SampleError(f"{tag}: non-finite box values")
        if names is not None:
            if not 0 <= cls < len(names):
                raise SampleError(f"{tag}: class id {cls} not in the class names ({len(names)} names)")
            label = class_label(names[cls], f"{tag}: class {cls}")
        else:
            if not 0 <= cls < len(CLASS_NAMES):
                raise SampleError(f"{tag}: unknown class id {cls}; known: {dict(enumerate(CLASS_NAMES))}")
            label = cls
        boxes.append([(cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width, (cy + h / 2) * height])
        labels.append(label)
    return np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labels, np.int64)


def _label_path(folder: Path, img_path: Path) -> Path:
    """Ultralytics' rule: the last ``images`` folder of the path -> ``labels``; else beside it."""
    parts = list(img_path.relative_to(folder).parts)
    for i in range(len(parts) - 2, -1, -1):
        if parts[i] == "images":
            parts[i] = "labels"
            candidate = folder.joinpath(*parts).with_suffix(".txt")
            if candidate.is_file():
                return candidate
            break
    return img_path.with_suffix(".txt")


def _yolo_layout(folder: Path) -> tuple[list[Path], list[str] | None]:
    """(image files, class names or None) of a YOLO folder."""
    data_yaml = _data_yaml(folder)
    if data_yaml is not None:
        dirs, names = read_data_yaml(folder, data_yaml)
    else:
        dirs = [folder / "images" if (folder / "images").is_dir() else folder]
        names = None
    if names is None:
        names = _yolo_class_names(folder)
    images: list[Path] = []
    for d in dirs:
        pattern = d.rglob("*") if d != folder else d.glob("*")
        images += sorted(p for p in pattern if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file())
    return images, names


def iter_yolo(folder: str | Path, validate: bool = True, limits: ImageLimits | None = None) -> Iterator[Sample]:
    """A YOLO folder -> samples (sorted by image path), one at a time. An image without a label
    file has no doors; a label file without an image is an error."""
    folder = Path(folder)
    images, names = _yolo_layout(folder)
    if not images:
        raise SampleError("no images for the YOLO labels")
    labels = {p: _label_path(folder, p) for p in images}
    expected = set(labels.values())
    label_dirs = {p.parent for p in expected}
    orphans = sorted(relative_name(folder, p) for d in label_dirs for p in d.glob("*.txt")
                     if p not in expected and p.name not in ("classes.txt",) and not p.name.startswith("README"))
    if orphans:
        raise SampleError(f"label file(s) without an image: {', '.join(orphans[:5])}")
    for img_path in images:
        member_path(folder, relative_name(folder, img_path), relative_name(folder, img_path))  # no link to outside
        image = read_image_file(img_path, relative_name(folder, img_path), limits)
        lbl = labels[img_path]
        where = relative_name(folder, lbl)
        text = read_text_file(lbl, where) if lbl.is_file() else ""
        boxes, lab = parse_yolo_txt(text, image.shape[1], image.shape[0], where, names)
        rel = img_path.relative_to(folder).with_suffix("")
        stem = img_path.stem if len(rel.parts) <= 2 else "_".join(p for p in rel.parts if p not in ("images",))
        yield _checked(Sample(image, boxes, lab, stem, meta={FILE_META: relative_name(folder, img_path)}), where, validate)


def read_yolo(folder: str | Path, validate: bool = True, limits: ImageLimits | None = None) -> list[Sample]:
    return list(iter_yolo(folder, validate, limits))


def write_yolo(samples: list[Sample], folder: str | Path) -> Path:
    """Write ``folder/images/*.png`` + ``folder/labels/*.txt`` + ``folder/classes.txt``."""
    import cv2

    folder = _make_dirs(folder, "images", "labels")
    (folder / "classes.txt").write_text("\n".join(CLASS_NAMES) + "\n")
    for i, s in enumerate(samples):
        stem = s.image_id or f"{i:06d}"
        if not cv2.imwrite(str(folder / "images" / f"{stem}.png"), s.image):
            raise SampleError(f"could not write images/{stem}.png")
        lines = []
        for (x0, y0, x1, y1), label in zip(s.boxes, s.labels):
            lines.append(f"{int(label)} {(x0 + x1) / 2 / s.width:.6f} {(y0 + y1) / 2 / s.height:.6f} "
                         f"{(x1 - x0) / s.width:.6f} {(y1 - y0) / s.height:.6f}")
        (folder / "labels" / f"{stem}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
    return folder


# --------------------------------------------------------------------------------- any
def iter_samples(folder: str | Path, fmt: str = "auto", validate: bool = True,
                 limits: ImageLimits | None = None) -> Iterator[Sample]:
    """The samples of a COCO, VOC or YOLO folder, one at a time (``fmt`` 'auto': from the layout)."""
    if fmt == "auto":
        fmt = detect_format(folder)
    readers = {"coco": iter_coco, "voc": iter_voc, "yolo": iter_yolo}
    if fmt not in readers:
        raise SampleError(f"unknown sample format {fmt!r}; known: auto, {', '.join(FORMATS)}")
    return readers[fmt](folder, validate, limits)


def read_samples(folder: str | Path, fmt: str = "auto", validate: bool = True,
                 limits: ImageLimits | None = None) -> list[Sample]:
    """Read a COCO, VOC or YOLO sample folder (``fmt`` 'auto' detects it from the layout)."""
    return list(iter_samples(folder, fmt, validate, limits))
