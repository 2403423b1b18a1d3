"""CVAT's "CVAT for images 1.1" XML read back as samples (`fleet samples import --format cvat`).

The export (``annotations.xml``, alone or in the zip CVAT downloads) has an ``<annotations>``
root, ``<version>`` and ``<meta>`` (the task and its labels), then one ``<image id name width
height>`` per frame of the task with its shapes; a ``<box label xtl ytl xbr ybr>`` is one door
(pixels, top-left and bottom-right). An image without a box has no door. Other shapes (polygon,
points, polyline, mask) are refused: a door is a box here. A box marked ``rotation`` is refused;
``occluded`` boxes are kept (an occluded door is still a door).
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np

from fleet.labelling.errors import LabellingError
from fleet.labelling.image_lookup import load_image
from perception_common.samples import Sample, SampleError, class_label

__all__ = ["MAX_XML_BYTES", "parse_cvat_xml", "read_cvat"]

MAX_XML_BYTES = 64 * 2**20
_OTHER_SHAPES = ("polygon", "polyline", "points", "cuboid", "mask", "skeleton", "ellipse")


def _fail(where: str, message: str) -> LabellingError:
    return LabellingError("bad_cvat", f"{where}: {message}")


def _float(el: ET.Element, name: str, where: str) -> float:
    try:
        v = float(el.attrib[name])
    except KeyError:
        raise _fail(where, f"no {name} attribute") from None
    except ValueError:
        raise _fail(where, f"{name}={el.attrib[name]!r:.30} is not a number") from None
    if not np.isfinite(v):
        raise _fail(where, f"{name} must be finite")
    return v


def _image_boxes(image: ET.Element, where: str) -> tuple[np.ndarray, np.ndarray]:
    boxes, labels = [], []
    for shape in _OTHER_SHAPES:
        if image.find(shape) is not None:
            raise _fail(where, f"has a <{shape}>; only <box> shapes are doors")
    for j, box in enumerate(image.findall("box")):
        tag = f"{where} <box> {j}"
        if "rotation" in box.attrib and abs(_float(box, "rotation", tag)) > 1e-6:
            raise _fail(tag, "rotated boxes are not supported; use rotation 0")
        try:
            labels.append(class_label(box.attrib.get("label", ""), f"{tag} label"))
        except SampleError as e:
            raise LabellingError("bad_cvat", str(e)) from None
        boxes.append([_float(box, k, tag) for k in ("xtl", "ytl", "xbr", "ybr")])
    return np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labels, np.int64)


def parse_cvat_xml(data: bytes, where: str) -> list[tuple[str, tuple[int, int] | None, np.ndarray, np.ndarray]]:
    """CVAT for images 1.1 XML -> [(image name, (width, height) or None, boxes xyxy, labels)]."""
    try:
        root = ET.fromstring(data)
    except ET.ParseError as e:
        raise _fail(where, f"not valid XML ({e})") from None
    if root.tag != "annotations":
        raise _fail(where, f"root element is <{root.tag}>, expected <annotations> (CVAT for images 1.1)")
    if root.find("track") is not None:
        raise _fail(where, "has <track> elements: that is 'CVAT for video'; export the task as 'CVAT for images 1.1'")
    out = []
    for i, image in enumerate(root.findall("image")):
        tag = f"{where} <image> {i}"
        name = image.attrib.get("name", "").strip()
        if not name:
            raise _fail(tag, "no name attribute")
        size = None
        if "width" in image.attrib or "height" in image.attrib:
            size = (int(_float(image, "width", tag)), int(_float(image, "height", tag)))
        out.append((name, size, *_image_boxes(image, f"{tag} ({name!r:.60})")))
    if not out:
        raise LabellingError("nothing_labelled", f"{where}: no <image> element")
    return out


def _xml_bytes(path: Path) -> tuple[bytes, str]:
    """The XML of an annotations.xml or of a CVAT zip (its annotations.xml)."""
    try:
        if path.stat().st_size > MAX_XML_BYTES:
            raise _fail(path.name, f"larger than {MAX_XML_BYTES} bytes")
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as z:
                info = next((i for i in z.infolist() if Path(i.filename).name == "annotations.xml"), None)
                if info is None:
                    raise _fail(path.name, "the zip has no annotations.xml")
                if info.file_size > MAX_XML_BYTES:
                    raise _fail(f"{path.name}:{info.filename}", f"larger than {MAX_XML_BYTES} bytes")
                with z.open(info) as f:
                    return f.read(MAX_XML_BYTES + 1), f"{path.name}:{info.filename}"
        return path.read_bytes(), path.name
    except (OSError, zipfile.BadZipFile) as e:
        raise _fail(path.name, f"cannot read ({getattr(e, 'strerror', None) or type(e).__name__})") from None


def read_cvat(path: str | Path, images: str | Path) -> tuple[list[Sample], dict]:
    """A CVAT for images 1.1 export (XML or zip), images found in ``images`` -> (samples, counts)."""
    path, images = Path(path), Path(images)
    data, where = _xml_bytes(path)
    samples = []
    for name, size, boxes, labels in parse_cvat_xml(data, where):
        image, stem = load_image(images, name, f"{where} <image name={name!r:.60}>", size)
        samples.append(Sample(image, boxes, labels, stem))
    return samples, {"images": len(samples)}
