"""The corrected labelling task read back (`fleet samples import`) and written as a COCO folder
that a robot uploads (``fleet agent --onboard SAMPLES_DIR``).

Formats: ``coco`` (a COCO detection JSON: ours, or CVAT's "COCO 1.0" export's
``instances_default.json``), ``label-studio`` (Label Studio's JSON export; label_studio.py),
``cvat`` (CVAT for images 1.1 XML or its zip; cvat.py). Every sample is checked
(perception_common.samples.validate_sample) and every failure is a LabellingError whose code
names the format and whose message names the file and the field.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from fleet.labelling.cvat import read_cvat
from fleet.labelling.errors import LabellingError
from fleet.labelling.image_lookup import load_image
from fleet.labelling.label_studio import read_label_studio
from perception_common.config import check_types, require, setting
from perception_common.samples import Sample, SampleError, parse_coco, read_text_file, validate_sample, write_coco

__all__ = ["IMPORT_FORMATS", "ImportConfig", "read_coco_export", "read_labelled", "import_task"]

IMPORT_FORMATS = ("coco", "label-studio", "cvat")
_CODES = {"coco": "bad_coco", "label-studio": "bad_label_studio", "cvat": "bad_cvat"}


@dataclass
class ImportConfig:
    format: str = setting("cvat", "coco | label-studio | cvat: the tool's export format", choices=IMPORT_FORMATS)
    images: str = setting("", "the folder of the task's images (the export's images/)")
    out: str = setting("labelled", "the COCO folder to write (upload it: fleet agent --onboard OUT)")
    prelabels: bool = setting(False, "label-studio: a task nobody labelled keeps its pre-labels (else it is left out)")

    def __post_init__(self) -> None:
        check_types(self)
        require(self, "out", bool(self.out), "must name a folder")


def read_coco_export(path: str | Path, images: str | Path) -> tuple[list[Sample], dict]:
    """A COCO detection JSON at ``path``, images found in ``images`` -> (samples, counts)."""
    path, images = Path(path), Path(images)
    try:
        doc = json.loads(read_text_file(path, path.name))
        entries = parse_coco(doc, path.name)
    except SampleError as e:
        raise LabellingError("bad_coco", str(e)) from None
    except (json.JSONDecodeError, RecursionError) as e:
        raise LabellingError("bad_coco", f"{path.name}: not valid JSON ({type(e).__name__})") from None
    samples = []
    for i, (im, boxes, labels, difficult) in enumerate(entries):
        size = (im["width"], im["height"]) if isinstance(im.get("width"), int) and isinstance(im.get("height"), int) else None
        image, stem = load_image(images, im["file_name"], f"{path.name}: images[{i}].file_name", size)
        samples.append(Sample(image, boxes, labels, stem, difficult))
    return samples, {"images": len(samples)}


def read_labelled(path: str | Path, fmt: str, images: str | Path, prelabels: bool = False) -> tuple[list[Sample], dict]:
    """The labelled samples of a tool's export -> (samples, counts), each sample checked."""
    if fmt not in IMPORT_FORMATS:
        raise LabellingError("bad_format", f"unknown import format {fmt!r}; known: {', '.join(IMPORT_FORMATS)}")
    path = Path(path)
    if not path.is_file():
        raise LabellingError(_CODES[fmt], f"{path.name}: no such file")
    if not Path(images).is_dir():
        raise LabellingError("missing_image", f"{Path(images).name}: no such images folder")
    if fmt == "coco":
        samples, counts = read_coco_export(path, images)
    elif fmt == "label-studio":
        samples, counts = read_label_studio(path, images, prelabels)
    else:
        samples, counts = read_cvat(path, images)
    for s in samples:
        try:
            validate_sample(s, f"{path.name}: {s.image_id}")
        except SampleError as e:
            raise LabellingError(_CODES[fmt], str(e)) from None
    if not samples:
        raise LabellingError("nothing_labelled", f"{path.name}: no labelled image (label the tasks, then export again)")
    ids = [s.image_id for s in samples]
    if len(set(ids)) != len(ids):
        raise LabellingError(_CODES[fmt], f"{path.name}: an image is labelled twice ({sorted(i for i in ids if ids.count(i) > 1)[0]})")
    return samples, {**counts, "samples": len(samples), "boxes": int(sum(len(s.boxes) for s in samples))}


def import_task(path: str | Path, fmt: str, images: str | Path, out: str | Path, prelabels: bool = False) -> dict:
    """Read a tool's export and write it as a COCO folder ``out`` -> counts and the folder."""
    samples, counts = read_labelled(path, fmt, images, prelabels)
    write_coco(samples, out)
    return {**counts, "out": str(out)}
