"""Labelled sample folders in formats other than COCO: Pascal VOC XML and YOLO txt.

Both convert to ``Sample`` lists (and so to COCO with ``samples.write_coco``), on the robot's
side before an upload or on the orchestrator's side after one.

Layouts accepted (``folder`` is what the user points at):

- COCO: ``folder/annotations.json`` (+ images relative to it), see ``samples.read_coco``.
- Pascal VOC: ``folder/Annotations/*.xml`` with images in ``folder/JPEGImages/`` (the VOC
  layout), or ``*.xml`` files next to their images. Each XML names its image (``<filename>``),
  its ``<size>`` and ``<object>`` entries (``<name>``, ``<difficult>``, ``<bndbox>`` xmin ymin
  xmax ymax in pixels, taken as given: x0 = xmin, x1 = xmax).
- YOLO: ``folder/images/*`` with ``folder/labels/<stem>.txt``, or ``.txt`` files next to their
  images. Each line is ``class cx cy w h`` normalised to [0, 1]. Class ids follow
  ``folder/classes.txt`` (one name per line) when present, else 0 = closed, 1 = open.

Class names are matched case-insensitively against ``CLASS_NAMES``, after the aliases below
(so ``door_open`` or ``open_door`` work). Anything else is a ``SampleError`` naming the file.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from perception_common import CLASS_NAMES
from perception_common.samples import Sample, SampleError, decode_image, read_coco, validate_sample

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")
FORMATS = ("coco", "voc", "yolo")
_ALIASES = {
    "door_closed": "closed", "closed_door": "closed", "closed-door": "closed", "door-closed": "closed",
    "door_open": "open", "open_door": "open", "open-door": "open", "door-open": "open",
}



def _checked(sample: Sample, where: str, validate: bool) -> Sample:
    if validate:
        validate_sample(sample, where)
    return sample


def _make_dirs(folder: str | Path, *names: str) -> Path:
    folder = Path(folder)
    for name in names:
        (folder / name).mkdir(parents=True, exist_ok=True)
    return folder

def class_label(name: str, where: str) -> int:
    """A class name -> label id (0 closed, 1 open); SampleError for anything else."""
    n = str(name).strip().lower()
    n = _ALIASES.get(n, n)
    if n not in CLASS_NAMES:
        raise SampleError(f"{where}: unknown class {name!r}; known: {', '.join(CLASS_NAMES)}")
    return CLASS_NAMES.index(n)


def _read_image(path: Path) -> np.ndarray:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SampleError(f"{path}: {e}") from None
    return decode_image(data, str(path))


def detect_format(folder: str | Path) -> str:
    """'coco', 'voc' or 'yolo' from a folder's layout; SampleError when none fits."""
    p = Path(folder)
    if p.is_file() and p.suffix == ".json":
        return "coco"
    if not p.is_dir():
        raise SampleError(f"{p}: no such sample folder")
    if (p / "annotations.json").is_file():
        return "coco"
    if (p / "Annotations").is_dir() or any(p.glob("*.xml")):
        return "voc"
    if (p / "labels").is_dir() or any(p.glob("*.txt")):
        return "yolo"
    raise SampleError(f"{p}: not a COCO (annotations.json), Pascal VOC (Annotations/*.xml) or YOLO (labels/*.txt) folder")


# ------------------------------------------------------------------------------ Pascal VOC
def _voc_image_path(folder: Path, xml_path: Path, filename: str) -> Path:
    for candidate in (folder / "JPEGImages" / filename, xml_path.parent / filename, folder / filename,
                      folder / "images" / filename):
        if candidate.is_file():
            return candidate
    stem = Path(filename).stem or xml_path.stem
    for d in (folder / "JPEGImages", xml_path.parent, folder / "images"):
        for ext in IMAGE_EXTENSIONS:
            if (d / f"{stem}{ext}").is_file():
                return d / f"{stem}{ext}"
    raise SampleError(f"{xml_path}: image {filename!r} not found (looked in JPEGImages/ and beside the XML)")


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
            size = (int(float(root.findtext("size/width"))), int(float(root.findtext("size/height"))))
        except (TypeError, ValueError):
            raise SampleError(f"{where}: <size> needs numeric <width> and <height>") from None
    boxes, labels, difficult = [], [], []
    for i, obj in enumerate(root.findall("object")):
        label = class_label(obj.findtext("name") or "", f"{where} object {i}")
        bb = obj.find("bndbox")
        if bb is None:
            raise SampleError(f"{where} object {i}: no <bndbox>")
        try:
            box = [float(bb.findtext(t)) for t in ("xmin", "ymin", "xmax", "ymax")]
        except (TypeError, ValueError):
            raise SampleError(f"{where} object {i}: <bndbox> needs numeric xmin ymin xmax ymax") from None
        boxes.append(box)
        labels.append(label)
        difficult.append((obj.findtext("difficult") or "0").strip() in ("1", "true", "True"))
    return (filename, size, np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labels, np.int64),
            np.asarray(difficult, bool))


def read_voc(folder: str | Path, validate: bool = True) -> list[Sample]:
    """A Pascal VOC folder -> samples (sorted by XML file name)."""
    folder = Path(folder)
    xml_dir = folder / "Annotations" if (folder / "Annotations").is_dir() else folder
    xmls = sorted(xml_dir.glob("*.xml"))
    if not xmls:
        raise SampleError(f"{folder}: no VOC *.xml annotation files")
    samples = []
    for xml_path in xmls:
        filename, size, boxes, labels, diff = parse_voc_xml(xml_path.read_bytes(), str(xml_path))
        img_path = _voc_image_path(folder, xml_path, filename or xml_path.stem)
        image = _read_image(img_path)
        if size is not None and size != (image.shape[1], image.shape[0]):
            raise SampleError(f"{xml_path}: <size> says {size[0]}x{size[1]} but {img_path.name} is {image.shape[1]}x{image.shape[0]}")
        samples.append(_checked(Sample(image, boxes, labels, img_path.stem, diff), str(xml_path), validate))
    return samples


def write_voc(samples: list[Sample], folder: str | Path) -> Path:
    """Write ``folder/JPEGImages/*.png`` + ``folder/Annotations/*.xml`` (for exports and tests)."""
    import cv2

    folder = _make_dirs(folder, "JPEGImages", "Annotations")
    for i, s in enumerate(samples):
        stem = s.image_id or f"{i:06d}"
        if not cv2.imwrite(str(folder / "JPEGImages" / f"{stem}.png"), s.image):
            raise SampleError(f"could not write {folder / 'JPEGImages' / stem}.png")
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
def _yolo_class_names(folder: Path) -> list[str] | None:
    path = folder / "classes.txt"
    if not path.is_file():
        return None
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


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
                raise SampleError(f"{tag}: class id {cls} not in classes.txt ({len(names)} names)")
            label = class_label(names[cls], tag)
        else:
            if not 0 <= cls < len(CLASS_NAMES):
                raise SampleError(f"{tag}: unknown class id {cls}; known: {dict(enumerate(CLASS_NAMES))}")
            label = cls
        boxes.append([(cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width, (cy + h / 2) * height])
        labels.append(label)
    return np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labels, np.int64)


def read_yolo(folder: str | Path, validate: bool = True) -> list[Sample]:
    """A YOLO folder -> samples (sorted by image file name). An image without a label file
    has no doors; a label file without an image is an error."""
    folder = Path(folder)
    img_dir = folder / "images" if (folder / "images").is_dir() else folder
    lbl_dir = folder / "labels" if (folder / "labels").is_dir() else img_dir
    names = _yolo_class_names(folder)
    images = sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
    if not images:
        raise SampleError(f"{folder}: no images for the YOLO labels")
    stems = {p.stem for p in images}
    orphans = sorted(p.name for p in lbl_dir.glob("*.txt") if p.stem not in stems and p.name != "classes.txt")
    if orphans:
        raise SampleError(f"{folder}: label file(s) without an image: {', '.join(orphans[:5])}")
    samples = []
    for img_path in images:
        image = _read_image(img_path)
        lbl = lbl_dir / f"{img_path.stem}.txt"
        text = lbl.read_text() if lbl.is_file() else ""
        boxes, labels = parse_yolo_txt(text, image.shape[1], image.shape[0], str(lbl), names)
        samples.append(_checked(Sample(image, boxes, labels, img_path.stem), str(lbl), validate))
    return samples


def write_yolo(samples: list[Sample], folder: str | Path) -> Path:
    """Write ``folder/images/*.png`` + ``folder/labels/*.txt`` + ``folder/classes.txt``."""
    import cv2

    folder = _make_dirs(folder, "images", "labels")
    (folder / "classes.txt").write_text("\n".join(CLASS_NAMES) + "\n")
    for i, s in enumerate(samples):
        stem = s.image_id or f"{i:06d}"
        if not cv2.imwrite(str(folder / "images" / f"{stem}.png"), s.image):
            raise SampleError(f"could not write {folder / 'images' / stem}.png")
        lines = []
        for (x0, y0, x1, y1), label in zip(s.boxes, s.labels):
            lines.append(f"{int(label)} {(x0 + x1) / 2 / s.width:.6f} {(y0 + y1) / 2 / s.height:.6f} "
                         f"{(x1 - x0) / s.width:.6f} {(y1 - y0) / s.height:.6f}")
        (folder / "labels" / f"{stem}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
    return folder


# --------------------------------------------------------------------------------- any
def read_samples(folder: str | Path, fmt: str = "auto", validate: bool = True) -> list[Sample]:
    """Read a COCO, VOC or YOLO sample folder (``fmt`` 'auto' detects it from the layout)."""
    if fmt == "auto":
        fmt = detect_format(folder)
    if fmt == "coco":
        return read_coco(folder, validate=validate)
    if fmt == "voc":
        return read_voc(folder, validate=validate)
    if fmt == "yolo":
        return read_yolo(folder, validate=validate)
    raise SampleError(f"unknown sample format {fmt!r}; known: auto, {', '.join(FORMATS)}")
