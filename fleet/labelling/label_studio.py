"""Label Studio's JSON export read back as samples (`fleet samples import --format label-studio`).

The export is a list of tasks; each has ``data`` (``data.image``: the image's URL), its
``annotations`` (what people submitted; each with ``result``, ``was_cancelled``) and, when
exported with them, its ``predictions`` (the pre-labels). A result item of type
``rectanglelabels`` is one box: ``value.x / y / width / height`` in percent of the image,
``value.rectanglelabels`` its class, ``original_width`` / ``original_height`` the image size.

Which boxes a task gives: its latest annotation that was not cancelled (the person's word);
a task nobody labelled is left out, unless ``prelabels`` is set, when its first prediction
stands (the export of `fleet samples export` imported unchanged, for checks). Result items of
other types (choices, text) are ignored; a rotated rectangle is refused.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from fleet.labelling.errors import LabellingError
from fleet.labelling.image_lookup import load_image, name_from_url
from perception_common.samples import Sample, SampleError, class_label, read_text_file

__all__ = ["LabelStudioTask", "parse_label_studio", "read_label_studio"]


def _fail(where: str, message: str) -> LabellingError:
    return LabellingError("bad_label_studio", f"{where}: {message}")


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise _fail(where, f"must be a finite number, got {v!r:.40}")
    return float(v)


class LabelStudioTask:
    """One task's image reference and the result items that stand for it."""

    def __init__(self, image: str, results: list, where: str, labelled_by: str):
        self.image, self.results, self.where, self.labelled_by = image, results, where, labelled_by

    def boxes(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """(pixel xyxy [n, 4], labels [n]) of the rectanglelabels items."""
        boxes, labels = [], []
        for j, r in enumerate(self.results):
            tag = f"{self.where}.result[{j}]"
            if not isinstance(r, dict):
                raise _fail(tag, "must be an object")
            if r.get("type") != "rectanglelabels":
                continue
            v = r.get("value")
            if not isinstance(v, dict):
                raise _fail(f"{tag}.value", "must be an object with x, y, width, height, rectanglelabels")
            x, y, w, h = (_num(v.get(k), f"{tag}.value.{k}") for k in ("x", "y", "width", "height"))
            if abs(_num(v.get("rotation", 0), f"{tag}.value.rotation")) > 1e-6:
                raise _fail(f"{tag}.value.rotation", "rotated rectangles are not doors the detector draws; use rotation 0")
            names = v.get("rectanglelabels")
            if not isinstance(names, list) or len(names) != 1:
                raise _fail(f"{tag}.value.rectanglelabels", f"must list exactly one class, got {names!r:.60}")
            try:
                labels.append(class_label(names[0], f"{tag}.value.rectanglelabels[0]"))
            except SampleError as e:
                raise LabellingError("bad_label_studio", str(e)) from None
            ow = _num(r.get("original_width", width), f"{tag}.original_width")
            oh = _num(r.get("original_height", height), f"{tag}.original_height")
            if (round(ow), round(oh)) != (width, height):
                raise _fail(tag, f"original size {ow:.0f}x{oh:.0f} differs from the image's {width}x{height}")
            boxes.append([x * width / 100, y * height / 100, (x + w) * width / 100, (y + h) * height / 100])
        return np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labels, np.int64)


def _standing(task: dict, where: str, prelabels: bool) -> tuple[list, str] | None:
    """(the result items, "annotation" / "prediction") that stand for a task, or None."""
    anns = task.get("annotations", task.get("completions", []))  # "completions": exports before Label Studio 1.0
    if not isinstance(anns, list):
        raise _fail(f"{where}.annotations", "must be a list")
    live = [a for a in anns if isinstance(a, dict) and not a.get("was_cancelled", False)]
    for i, a in enumerate(anns):
        if not isinstance(a, dict) or not isinstance(a.get("result", []), list):
            raise _fail(f"{where}.annotations[{i}]", "must be an object with a 'result' list")
    if live:
        latest = max(range(len(live)), key=lambda i: (str(live[i].get("updated_at") or live[i].get("created_at") or ""), i))
        return live[latest].get("result", []), "annotation"
    preds = task.get("predictions", [])
    if prelabels and isinstance(preds, list) and preds:
        if not isinstance(preds[0], dict) or not isinstance(preds[0].get("result"), list):
            raise _fail(f"{where}.predictions[0]", "must be an object with a 'result' list")
        return preds[0]["result"], "prediction"
    return None


def parse_label_studio(doc: Any, where: str, prelabels: bool = False) -> tuple[list[LabelStudioTask], int]:
    """A Label Studio JSON export -> (the tasks that stand, how many were left out unlabelled)."""
    if isinstance(doc, dict):  # a single task exported on its own
        doc = [doc]
    if not isinstance(doc, list):
        raise _fail(where, "must be a list of tasks (Label Studio's JSON export)")
    out, skipped = [], 0
    for i, task in enumerate(doc):
        tag = f"{where}: [{i}]"
        if not isinstance(task, dict) or not isinstance(task.get("data"), dict):
            raise _fail(tag, "a task must be an object with a 'data' object")
        image = task["data"].get("image")
        if not isinstance(image, str) or not image.strip():
            raise _fail(f"{tag}.data.image", "must be the image's URL or path")
        standing = _standing(task, tag, prelabels)
        if standing is None:
            skipped += 1
            continue
        out.append(LabelStudioTask(image, standing[0], tag, standing[1]))
    return out, skipped


def read_label_studio(path: str | Path, images: str | Path, prelabels: bool = False) -> tuple[list[Sample], dict]:
    """Label Studio's JSON export at ``path``, images found in ``images`` -> (samples, counts)."""
    path, images = Path(path), Path(images)
    try:
        doc = json.loads(read_text_file(path, path.name))
    except SampleError as e:
        raise LabellingError("bad_label_studio", str(e)) from None
    except (json.JSONDecodeError, RecursionError) as e:
        raise _fail(path.name, f"not valid JSON ({type(e).__name__})") from None
    tasks, skipped = parse_label_studio(doc, path.name, prelabels)
    samples = []
    for t in tasks:
        image, stem = load_image(images, name_from_url(t.image), f"{t.where}.data.image")
        boxes, labels = t.boxes(image.shape[1], image.shape[0])
        samples.append(Sample(image, boxes, labels, stem, meta={"labelled_by": t.labelled_by}))
    counts = {"tasks": len(tasks) + skipped, "unlabelled": skipped,
              "from_predictions": sum(t.labelled_by == "prediction" for t in tasks)}
    return samples, counts
