"""The dataset layouts people export (Ultralytics data.yaml and split folders, Roboflow COCO /
YOLO / VOC exports, COCO label aliases), each built here in tmp_path, read by the sample
readers, by onboarding (robot side and orchestrator side) and by `fleet r2snet adapt`; and
their malformed cases, each named by file and field."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from fleet.cli.main import main as fleet_main
from fleet.services.uploads import UploadStore
from perception_common.sample_formats import detect_format, read_samples
from perception_common.samples import SampleError
from perception_common.transport.bundle import Manifest, iter_chunks
from robot_agent.onboarding import folder_bundle

W, H = 64, 48
BOX = (8, 6, 40, 42)  # pixel xyxy of the one door in every image


def _image(path: Path, seed: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(seed).integers(0, 255, (H, W, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 100])


def _yolo_line(cls: int) -> str:
    x0, y0, x1, y1 = BOX
    return f"{cls} {(x0 + x1) / 2 / W} {(y0 + y1) / 2 / H} {(x1 - x0) / W} {(y1 - y0) / H}\n"


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def ultralytics_split(root: Path) -> dict:
    """images/{train,val}/*.jpg + labels/{train,val}/*.txt + data.yaml with an id -> name map."""
    for i, split in enumerate(["train", "train", "val"]):
        _image(root / "images" / split / f"im{i}.jpg", i)
        _write(root / "labels" / split / f"im{i}.txt", _yolo_line(i % 2))
    _write(root / "data.yaml", "path: /datasets/doors  # where it lived on the exporter's machine\n"
                               "train: images/train\nval: images/val\nnames:\n  0: door_closed\n  1: door_open\n")
    return {"n": 3, "labels": [0, 1, 0], "format": "yolo"}


def ultralytics_split_without_yaml(root: Path) -> dict:
    for i, split in enumerate(["train", "val"]):
        _image(root / "images" / split / f"im{i}.png", i)
        _write(root / "labels" / split / f"im{i}.txt", _yolo_line(1))
    return {"n": 2, "labels": [1, 1], "format": "yolo"}


def roboflow_yolo(root: Path) -> dict:
    """Roboflow's YOLO export: data.yaml naming ../train/images, split/images + split/labels."""
    for i, split in enumerate(["train", "valid", "test"]):
        _image(root / split / "images" / f"door_{i}_jpg.rf.abc.jpg", i)
        _write(root / split / "labels" / f"door_{i}_jpg.rf.abc.txt", _yolo_line(1 - i % 2))
    _write(root / "data.yaml", "train: ../train/images\nval: ../valid/images\ntest: ../test/images\n\n"
                               "nc: 2\nnames: ['closed', 'open']\n\nroboflow:\n  workspace: w\n  version: 1\n")
    _write(root / "README.roboflow.txt", "Exported via roboflow.com\n")
    return {"n": 3, "labels": [1, 0, 1], "format": "yolo"}


def roboflow_coco(root: Path) -> dict:
    """Roboflow's COCO export: split/_annotations.coco.json with a root category no box uses."""
    cats = [{"id": 0, "name": "doors", "supercategory": "none"}, {"id": 1, "name": "Closed", "supercategory": "doors"},
            {"id": 2, "name": "door-open", "supercategory": "doors"}]
    x0, y0, x1, y1 = BOX
    for i, split in enumerate(["train", "valid", "test"]):
        name = f"door_{i}_jpg.rf.abc.jpg"
        _image(root / split / name, i)
        doc = {"info": {"year": "2026"}, "licenses": [], "categories": cats,
               "images": [{"id": 0, "license": 1, "file_name": name, "height": H, "width": W}],
               "annotations": [{"id": 0, "image_id": 0, "category_id": 1 + i % 2, "bbox": [x0, y0, x1 - x0, y1 - y0],
                                "area": 1, "segmentation": [], "iscrowd": 0}]}
        _write(root / split / "_annotations.coco.json", json.dumps(doc))
    _write(root / "README.dataset.txt", "doors\n")
    return {"n": 3, "labels": [0, 1, 0], "format": "coco"}


def coco_with_aliases(root: Path) -> dict:
    x0, y0, x1, y1 = BOX
    names = ["a.png", "b.png"]
    for i, n in enumerate(names):
        _image(root / n, i)
    doc = {"images": [{"id": i + 1, "file_name": n} for i, n in enumerate(names)],
           "annotations": [{"id": i + 1, "image_id": i + 1, "category_id": 7 + i, "bbox": [x0, y0, x1 - x0, y1 - y0]}
                           for i in range(2)],
           "categories": [{"id": 7, "name": "Door_Closed"}, {"id": 8, "name": "open_door"}]}
    _write(root / "annotations.json", json.dumps(doc))
    return {"n": 2, "labels": [0, 1], "format": "coco"}


def roboflow_voc(root: Path) -> dict:
    x0, y0, x1, y1 = BOX
    for i, split in enumerate(["train", "valid"]):
        _image(root / split / f"d{i}.jpg", i)
        _write(root / split / f"d{i}.xml", f"<annotation><filename>d{i}.jpg</filename><size><width>{W}</width>"
                                           f"<height>{H}</height></size><object><name>{'door-open' if i else 'closed'}</name>"
                                           f"<bndbox><xmin>{x0}</xmin><ymin>{y0}</ymin><xmax>{x1}</xmax><ymax>{y1}</ymax>"
                                           "</bndbox></object></annotation>")
    return {"n": 2, "labels": [0, 1], "format": "voc"}


LAYOUTS = [ultralytics_split, ultralytics_split_without_yaml, roboflow_yolo, roboflow_coco, coco_with_aliases, roboflow_voc]


@pytest.mark.parametrize("layout", LAYOUTS, ids=lambda f: f.__name__)
def test_layout_is_read_with_its_labels(tmp_path, layout):
    want = layout(tmp_path / "ds")
    assert detect_format(tmp_path / "ds") == want["format"]
    samples = read_samples(tmp_path / "ds")
    assert len(samples) == want["n"] and [s.labels.tolist() for s in samples] == [[c] for c in want["labels"]]
    for s in samples:
        np.testing.assert_allclose(s.boxes, [BOX], atol=0.01)
    assert len({s.image_id for s in samples}) == len(samples)


@pytest.mark.parametrize("layout", LAYOUTS, ids=lambda f: f.__name__)
def test_layout_onboards_converted_or_raw(tmp_path, layout):
    want = layout(tmp_path / "ds")
    for convert in (True, False):  # converted on the robot, or by the orchestrator
        m, stream = folder_bundle(tmp_path / "ds", convert=convert)
        assert m.format == ("coco" if convert else want["format"])
        store = UploadStore(tmp_path / f"up{convert}", 64 << 20, 1)
        uid = store.begin("r1", Manifest.from_json(m.to_json()))
        for i, data in iter_chunks(stream, m.chunk_size):
            store.chunk("r1", uid, i, data)
        assert store.commit("r1", uid).n_samples == want["n"]


@pytest.mark.parametrize("layout", LAYOUTS, ids=lambda f: f.__name__)
def test_layout_is_accepted_by_fleet_r2snet_adapt(tmp_path, layout, capsys):
    """The dataset is read first; the missing TaskNet weights then stop the command (no training here)."""
    layout(tmp_path / "ds")
    rc = fleet_main(["r2snet", "adapt", str(tmp_path / "ds"), "--tasknet", str(tmp_path / "none.safetensors"),
                     "--out", str(tmp_path / "a.safetensors")])
    assert rc == 2 and "TaskNet weights not found" in capsys.readouterr().err


# Ultralytics data.yaml files that read_samples refuses -> what the error says.
BAD_DATA_YAML = [
    ("train: ../../elsewhere\nnames: [closed, open]\n", "data.yaml: 'train': not a file name inside the dataset folder"),
    ("train: /etc\nnames: [closed, open]\n", "data.yaml: 'train': not a file name inside the dataset folder"),
    ("train: images/nope\nnames: [closed, open]\n", "data.yaml: 'train': image folder 'images/nope' is not in the dataset"),
    ("train: [images/train, 7]\nnames: [closed, open]\n", "data.yaml: 'train'[1] must be a folder name"),
    ("train: images/train\nnc: 3\nnames: [closed, open]\n", "data.yaml: 'nc' is 3 but 'names' lists 2 classes"),
    ("train: images/train\nnames: {0: closed, 2: open}\n", "data.yaml: 'names' must map the ids 0..n-1"),
    ("train: [images/train\n", "data.yaml: not valid YAML"),
    ("- train\n", "data.yaml: must be a mapping"),
    ("train: images/train\nnames: [closed, window]\n", "labels/train/im1.txt:1: class 1: unknown class 'window'"),
]

# (layout, a file written over it, its content, what the error says)
MALFORMED = [(ultralytics_split, "data.yaml", content, text) for content, text in BAD_DATA_YAML] + [
    (ultralytics_split, "labels/val/im2.txt", "0 0.5 0.5 0.1\n", "labels/val/im2.txt:1: expected 'class cx cy w h'"),
    (ultralytics_split, "labels/train/im0.txt", b"\xff\xfe0 1 1 1 1", "labels/train/im0.txt: not UTF-8 text"),
    (roboflow_yolo, "train/labels/ghost.txt", _yolo_line(0), "label file(s) without an image: train/labels/ghost.txt"),
    (roboflow_coco, "valid/_annotations.coco.json", json.dumps(
        {"images": [{"id": 0, "file_name": "x.jpg"}], "annotations": [{"image_id": 0, "category_id": 0, "bbox": [1, 1, 2, 2]}],
         "categories": [{"id": 0, "name": "doors"}]}),
     "valid/_annotations.coco.json: categories[0].name: unknown class 'doors'"),
    (roboflow_coco, "test/_annotations.coco.json", "{", "test/_annotations.coco.json: cannot read COCO JSON"),
    (coco_with_aliases, "annotations.json", json.dumps(
        {"images": [{"id": 1, "file_name": "a.png"}], "annotations": [{"image_id": 1, "category_id": 7, "bbox": [1, 1, 2, None]}],
         "categories": [{"id": 7, "name": "closed"}]}), "annotations.json: annotations[0].bbox[3] must be a number"),
    (roboflow_voc, "valid/d1.xml", "<annotation><filename>../d0.jpg</filename></annotation>",
     "valid/d1.xml: <filename>: not a file name inside the dataset folder"),
]


@pytest.mark.parametrize("layout, path, content, text", MALFORMED)
def test_malformed_layouts_name_the_file_and_field(tmp_path, layout, path, content, text):
    root = tmp_path / "ds"
    layout(root)
    target = root / path
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(SampleError) as e:
        read_samples(root)
    assert str(tmp_path) not in str(e.value)  # files are named relative to the dataset folder
    assert text in str(e.value)


def test_adapt_reports_which_folder(tmp_path, capsys):
    ultralytics_split(tmp_path / "ds")
    _write(tmp_path / "ds" / "data.yaml", "train: /etc\n")
    rc = fleet_main(["r2snet", "adapt", str(tmp_path / "ds"), "--out", str(tmp_path / "a.safetensors")])
    err = capsys.readouterr().err
    assert rc == 2 and f"{tmp_path / 'ds'}: data.yaml: 'train'" in err
