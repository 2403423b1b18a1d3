"""A labelling task with pre-labels (`fleet samples export`): the selected frames and the boxes
the robot published, in a format a labelling tool imports, so a person corrects boxes instead of
drawing every one.

Formats (each tool's documented import layout; docs/labelling.md gives the steps):

- ``coco``: ``OUT/images/<seq>.png`` + ``OUT/annotations.json``, COCO detection JSON with the
  published detections as annotations (each with its ``score``): the project's own exchange
  format (perception_common/samples.py), which CVAT imports as "COCO 1.0";
- ``label-studio``: ``OUT/images/`` + ``OUT/tasks.json``, Label Studio's JSON tasks with the
  detections as ``predictions`` (``rectanglelabels``, x / y / width / height in percent of the
  image, with ``original_width`` / ``original_height``), and ``OUT/label_config.xml``, the
  project's labelling interface (``from_name`` "label", ``to_name`` "image");
- ``cvat``: ``OUT/images/`` + ``OUT/annotations.xml``, "CVAT for images 1.1" XML: the task's
  labels in ``<meta>``, one ``<image>`` per frame with its ``<box>`` elements (pixel xtl, ytl,
  xbr, ybr; ``source="auto"``), which CVAT's "Upload annotations" reads.

Image names are the frame numbers (``0000000042.png``), the same in every format, so the files
a tool exports name the images the reader finds in ``OUT/images``.
"""
from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleet.labelling.errors import LabellingError
from perception_common import CLASS_NAMES
from perception_common.config import check_types, require, setting
from perception_common.recording import RecordedFrame, RecordingError
from perception_common.samples import Sample, coco_document

__all__ = ["EXPORT_FORMATS", "ExportConfig", "LS_FROM_NAME", "LS_TO_NAME", "LS_IMAGE_PREFIX", "PreLabelled", "prelabelled",
           "label_config", "label_studio_tasks", "cvat_xml", "export_task"]

EXPORT_FORMATS = ("coco", "label-studio", "cvat")
LS_FROM_NAME, LS_TO_NAME = "label", "image"
# Label Studio's URL of a file under its local-files document root (docs/labelling.md)
LS_IMAGE_PREFIX = "/data/local-files/?d=images/"


@dataclass
class ExportConfig:
    selection: str = setting("", 'the selection file ("": selection.json in the recording folder)')
    format: str = setting("cvat", "coco | label-studio | cvat", choices=EXPORT_FORMATS)
    out: str = setting("labelling-task", "folder of the task: images/ and the file to import into the tool")
    image_prefix: str = setting(LS_IMAGE_PREFIX, "label-studio: the URL before each image's name (local-files storage)")

    def __post_init__(self) -> None:
        check_types(self)
        require(self, "out", bool(self.out), "must name a folder")


@dataclass(frozen=True)
class PreLabelled:
    """One frame to label: its image file name, size, and the pre-labels (pixel xyxy, score, label)."""
    name: str
    width: int
    height: int
    detections: np.ndarray  # float32 [M, 6]
    source_id: str = ""
    model: str = ""  # which detector made the pre-labels, e.g. "adapted v1"


def prelabelled(frame: RecordedFrame, image: np.ndarray) -> PreLabelled:
    d = np.asarray(frame.detections, np.float32).reshape(-1, 6).copy()
    # a detector's box may reach past the border; a labelling tool (and validate_sample) wants it inside
    d[:, [0, 2]] = d[:, [0, 2]].clip(0, image.shape[1])
    d[:, [1, 3]] = d[:, [1, 3]].clip(0, image.shape[0])
    model = frame.mode + (f" v{frame.adapter_version}" if frame.adapter_version is not None else "")
    return PreLabelled(frame.image_path.name, int(image.shape[1]), int(image.shape[0]), d, frame.source_id, model)


def _coco(items: list[PreLabelled]) -> dict:
    samples = [Sample(np.zeros((it.height, it.width, 3), np.uint8), it.detections[:, :4], it.detections[:, 5].astype(np.int64))
               for it in items]
    doc = coco_document(samples, [f"images/{it.name}" for it in items])
    scores = [float(s) for it in items for s in it.detections[:, 4]]
    for ann, score in zip(doc["annotations"], scores):
        ann["score"] = round(score, 6)
    return doc


def label_config() -> str:
    """The Label Studio labelling interface of the export: one image, rectangles closed / open."""
    labels = "".join(f'\n    <Label value="{name}"/>' for name in CLASS_NAMES)
    return (f'<View>\n  <Image name="{LS_TO_NAME}" value="$image"/>\n'
            f'  <RectangleLabels name="{LS_FROM_NAME}" toName="{LS_TO_NAME}">{labels}\n  </RectangleLabels>\n</View>\n')


def _ls_result(it: PreLabelled, i: int, det: np.ndarray) -> dict:
    x0, y0, x1, y1, score, label = (float(v) for v in det)
    return {"id": f"d{i}", "type": "rectanglelabels", "from_name": LS_FROM_NAME, "to_name": LS_TO_NAME,
            "original_width": it.width, "original_height": it.height, "image_rotation": 0,
            "value": {"x": 100.0 * x0 / it.width, "y": 100.0 * y0 / it.height, "width": 100.0 * (x1 - x0) / it.width,
                      "height": 100.0 * (y1 - y0) / it.height, "rotation": 0, "rectanglelabels": [CLASS_NAMES[int(label)]]},
            "score": round(score, 6)}


def label_studio_tasks(items: list[PreLabelled], image_prefix: str = LS_IMAGE_PREFIX) -> list[dict]:
    """Label Studio JSON tasks, the detections as predictions."""
    tasks = []
    for it in items:
        result = [_ls_result(it, i, d) for i, d in enumerate(it.detections)]
        score = float(it.detections[:, 4].mean()) if len(it.detections) else 0.0
        tasks.append({"data": {LS_TO_NAME: f"{image_prefix}{it.name}", "source_id": it.source_id},
                      "predictions": [{"model_version": it.model or "fleet", "score": round(score, 6), "result": result}]})
    return tasks


def cvat_xml(items: list[PreLabelled], task_name: str = "doors") -> bytes:
    """CVAT for images 1.1 XML of ``items`` (pre-labels as boxes with source "auto")."""
    root = ET.Element("annotations")
    ET.SubElement(root, "version").text = "1.1"
    task = ET.SubElement(ET.SubElement(root, "meta"), "task")
    ET.SubElement(task, "name").text = task_name
    ET.SubElement(task, "size").text = str(len(items))
    ET.SubElement(task, "mode").text = "annotation"
    labels = ET.SubElement(task, "labels")
    for name in CLASS_NAMES:
        lab = ET.SubElement(labels, "label")
        ET.SubElement(lab, "name").text = name
        ET.SubElement(lab, "type").text = "rectangle"
        ET.SubElement(lab, "attributes")
    for i, it in enumerate(items):
        image = ET.SubElement(root, "image", id=str(i), name=it.name, width=str(it.width), height=str(it.height))
        for x0, y0, x1, y1, _score, label in it.detections.tolist():
            ET.SubElement(image, "box", label=CLASS_NAMES[int(label)], source="auto", occluded="0",
                          xtl=f"{x0:.3f}", ytl=f"{y0:.3f}", xbr=f"{x1:.3f}", ybr=f"{y1:.3f}", z_order="0")
    ET.indent(root)
    return b'<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="utf-8")


def export_task(frames: list[RecordedFrame], fmt: str, out: str | Path, image_prefix: str = LS_IMAGE_PREFIX) -> Path:
    """Write the labelling task of ``frames`` in ``fmt`` under ``out`` -> the file to import
    into the tool (annotations.json, tasks.json or annotations.xml)."""
    if fmt not in EXPORT_FORMATS:
        raise LabellingError("bad_format", f"unknown export format {fmt!r}; known: {', '.join(EXPORT_FORMATS)}")
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    items = []
    for f in frames:
        try:
            image = f.load_image()
        except RecordingError as e:
            raise LabellingError("bad_recording", str(e)) from None
        shutil.copyfile(f.image_path, out / "images" / f.image_path.name)  # the recorded PNG, lossless
        items.append(prelabelled(f, image))
    if fmt == "coco":
        path = out / "annotations.json"
        path.write_text(json.dumps(_coco(items), indent=1))
    elif fmt == "label-studio":
        path = out / "tasks.json"
        path.write_text(json.dumps(label_studio_tasks(items, image_prefix), indent=1))
        (out / "label_config.xml").write_text(label_config())
    else:
        path = out / "annotations.xml"
        path.write_bytes(cvat_xml(items, out.name or "doors"))
    return path
