"""The labelling round trip (fleet/labelling/): an export imported unchanged gives back the same
boxes, in every format; hand-corrected exports written to each tool's documented layout
(tests/fixtures/labelling/) are read; anything malformed is a coded error naming the file and
the field. And the simulated labeller labels recorded sim frames with their truth."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from fleet.cli.main import main
from fleet.labelling.errors import LabellingError
from fleet.labelling.export import export_task
from fleet.labelling.importing import read_labelled
from fleet.labelling.sim_labeller import SimLabeller, parse_sim_source
from fleet.sim.environment import load_environment
from fleet.sim.render import render_frame
from perception_common.recording import encode_frame, read_recording, write_frame
from perception_common.samples import read_coco

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "labelling"
TRUTH = {  # what every fixture file encodes (fixtures/labelling/README.md)
    "0000000003": ([[4, 6, 14, 21]], [1]),
    "0000000007": ([[20, 3, 30, 27], [0, 0, 8, 12]], [0, 1]),
    "0000000009": ([], []),
}
FIXTURE_FILES = {"coco": "coco_instances_default.json", "label-studio": "label_studio_export.json", "cvat": "cvat_annotations.xml"}


def _recording(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    dets = [np.array([[10.5, 20.25, 50.0, 70.0, 0.91, 0], [60.0, 5.0, 99.5, 70.125, 0.55, 1]], np.float32),
            np.zeros((0, 6), np.float32),
            np.array([[1.0, 2.0, 30.0, 40.0, 0.7, 1]], np.float32)]
    for seq, d in zip((3, 7, 9), dets):
        image = rng.integers(0, 255, (80, 120, 3), dtype=np.uint8)
        write_frame(tmp_path / "rec", seq, *encode_frame(image, np.zeros((0, 7)), d, source_id=f"sim:e1:{seq}",
                                                         mode="adapted", adapter_version=2))
    return tmp_path / "rec"


def _as_submitted(tasks: list[dict]) -> list[dict]:
    """What Label Studio exports when a person submits every pre-label unchanged: each task's
    prediction copied into an annotation (and the prediction kept)."""
    out = []
    for i, t in enumerate(tasks):
        result = [{**r, "origin": "prediction"} for r in t["predictions"][0]["result"]]
        for r in result:
            r.pop("score", None)
        out.append({"id": i + 1, **t, "annotations": [{"id": 100 + i, "completed_by": 1, "result": result,
                                                        "was_cancelled": False, "task": i + 1}]})
    return out


@pytest.mark.parametrize("fmt", ["coco", "label-studio", "label-studio-submitted", "cvat"])
def test_an_export_imported_unchanged_gives_back_the_same_boxes(tmp_path, fmt):
    frames = read_recording(_recording(tmp_path))
    path = export_task(frames, fmt.replace("-submitted", ""), tmp_path / "task")
    prelabels = fmt == "label-studio"
    if fmt == "label-studio-submitted":
        path.write_text(json.dumps(_as_submitted(json.loads(path.read_text()))))
    samples, _ = read_labelled(path, fmt.replace("-submitted", ""), tmp_path / "task" / "images", prelabels=prelabels)
    assert [s.image_id for s in samples] == ["0000000003", "0000000007", "0000000009"]
    for s, f in zip(samples, frames):
        np.testing.assert_allclose(s.boxes, f.detections[:, :4], atol=1e-3)
        np.testing.assert_array_equal(s.labels, f.detections[:, 5].astype(np.int64))
        np.testing.assert_array_equal(s.image, f.load_image())


def test_label_studio_export_has_predictions_in_percent_and_its_config(tmp_path):
    frames = read_recording(_recording(tmp_path))
    path = export_task(frames, "label-studio", tmp_path / "task")
    task = json.loads(path.read_text())[0]
    assert task["data"]["image"] == "/data/local-files/?d=images/0000000003.png"
    r = task["predictions"][0]["result"][0]
    assert r["type"] == "rectanglelabels" and r["from_name"] == "label" and r["to_name"] == "image"
    assert r["value"]["x"] == pytest.approx(100 * 10.5 / 120) and r["value"]["height"] == pytest.approx(100 * 49.75 / 80)
    assert r["value"]["rectanglelabels"] == ["closed"] and r["original_width"] == 120 and r["score"] == pytest.approx(0.91)
    config = (tmp_path / "task" / "label_config.xml").read_text()
    assert '<RectangleLabels name="label" toName="image">' in config and '<Label value="open"/>' in config
    # the label-studio tasks without --prelabels: nobody labelled them, nothing to import
    with pytest.raises(LabellingError) as e:
        read_labelled(path, "label-studio", tmp_path / "task" / "images")
    assert e.value.code == "nothing_labelled"


@pytest.mark.parametrize("fmt", sorted(FIXTURE_FILES))
def test_hand_corrected_exports_in_each_tools_layout(fmt):
    samples, counts = read_labelled(FIXTURES / FIXTURE_FILES[fmt], fmt, FIXTURES / "images")
    expected = dict(TRUTH)
    if fmt == "label-studio":  # the third task was never labelled: left out
        expected.pop("0000000009")
        assert counts["unlabelled"] == 1
    assert {s.image_id for s in samples} == set(expected)
    for s in samples:
        boxes, labels = expected[s.image_id]
        np.testing.assert_allclose(s.boxes, np.asarray(boxes, np.float32).reshape(-1, 4), atol=1e-3)
        assert s.labels.tolist() == labels


def test_label_studio_prelabels_fill_tasks_nobody_labelled():
    samples, counts = read_labelled(FIXTURES / FIXTURE_FILES["label-studio"], "label-studio", FIXTURES / "images", prelabels=True)
    third = next(s for s in samples if s.image_id == "0000000009")
    np.testing.assert_allclose(third.boxes, [[10, 10, 20, 25]], atol=1e-3)
    assert counts["from_predictions"] == 1


def _edit_json(text: str, edit) -> str:
    doc = json.loads(text)
    edit(doc)
    return json.dumps(doc)


MALFORMED = [
    ("label-studio", lambda t: _edit_json(t, lambda d: d[0]["annotations"][0]["result"][0]["value"].update(x="ten")),
     "bad_label_studio", r"label_studio_export.json: \[0\].result\[0\].value.x: must be a finite number"),
    ("label-studio", lambda t: _edit_json(t, lambda d: d[0]["annotations"][0]["result"][0]["value"].update(rectanglelabels=["window"])),
     "bad_label_studio", r"\[0\].result\[0\].value.rectanglelabels\[0\]: unknown class 'window'"),
    ("label-studio", lambda t: _edit_json(t, lambda d: d[1]["annotations"][1]["result"][0]["value"].update(rotation=30)),
     "bad_label_studio", r"\[1\].result\[0\].value.rotation: rotated rectangles"),
    ("label-studio", lambda t: _edit_json(t, lambda d: d[0]["annotations"][0]["result"][0].update(original_width=400)),
     "bad_label_studio", r"\[0\].result\[0\]: original size 400x30 differs from the image's 40x30"),
    ("label-studio", lambda t: _edit_json(t, lambda d: d[0].pop("data")), "bad_label_studio", r"\[0\]: a task must be an object"),
    ("label-studio", lambda t: _edit_json(t, lambda d: d[0]["data"].update(image="/data/upload/3/other.png")),
     "missing_image", r"\[0\].data.image: image 'other.png' is not in the images folder"),
    ("label-studio", lambda t: t[:-20], "bad_label_studio", "label_studio_export.json: not valid JSON"),
    ("cvat", lambda t: t.replace('xtl="4.00"', 'xtl="four"'), "bad_cvat", r"<image> 0 .*<box> 0: xtl='four' is not a number"),
    ("cvat", lambda t: t.replace('label="open" source="manual" occluded="0"', 'label="window" source="manual" occluded="0"'),
     "bad_cvat", r"<box> 0 label: unknown class 'window'"),
    ("cvat", lambda t: t.replace("</image>\n  <image id=\"2\"", '<polygon label="open" points="1,1;5,5;1,5"/></image>\n  <image id="2"'),
     "bad_cvat", r"<image> 1 .*has a <polygon>"),
    ("cvat", lambda t: t.replace('name="0000000007.png" width="40"', 'name="0000000007.png" width="64"'),
     "missing_image", r"says 64x30 but 0000000007.png is 40x30"),
    ("cvat", lambda t: t.replace("</annotations>", ""), "bad_cvat", r"cvat_annotations.xml: not valid XML"),
    ("cvat", lambda t: t.replace('xbr="14.00"', 'xbr="2.00"'), "bad_cvat", r"0000000003: boxes must have x1 > x0"),
    ("coco", lambda t: _edit_json(t, lambda d: d["annotations"][0].update(bbox=[1, 2, 3])),
     "bad_coco", r"coco_instances_default.json: annotations\[0\].bbox must be a list"),
    ("coco", lambda t: _edit_json(t, lambda d: d["images"][0].update(file_name="../secret.png")),
     "missing_image", r"images\[0\].file_name: image 'secret.png' is not in the images folder"),
]


@pytest.mark.parametrize("fmt,edit,code,message", MALFORMED, ids=[f"{m[0]}-{i}" for i, m in enumerate(MALFORMED)])
def test_malformed_exports_are_coded_errors_naming_the_field(tmp_path, fmt, edit, code, message):
    shutil.copytree(FIXTURES / "images", tmp_path / "images")
    path = tmp_path / FIXTURE_FILES[fmt]
    path.write_text(edit((FIXTURES / FIXTURE_FILES[fmt]).read_text()))
    with pytest.raises(LabellingError, match=message) as e:
        read_labelled(path, fmt, tmp_path / "images")
    assert e.value.code == code and str(tmp_path) not in str(e.value)


def test_cvat_zip_as_downloaded(tmp_path):
    import zipfile

    with zipfile.ZipFile(tmp_path / "task.zip", "w") as z:
        z.write(FIXTURES / "cvat_annotations.xml", "annotations.xml")
    samples, _ = read_labelled(tmp_path / "task.zip", "cvat", FIXTURES / "images")
    assert len(samples) == 3


def test_fleet_samples_export_and_import_commands(tmp_path, capsys):
    rec = _recording(tmp_path)
    assert main(["samples", "select", str(rec), "--n", "3", "--strategy", "random"]) == 0
    assert main(["samples", "export", str(rec), "--format", "cvat", "--out", str(tmp_path / "task")]) == 0
    assert main(["samples", "import", str(tmp_path / "task" / "annotations.xml"), "--format", "cvat",
                 "--out", str(tmp_path / "labelled")]) == 0
    uploaded = read_coco(tmp_path / "labelled")  # what `fleet agent --onboard` reads
    assert sorted(len(s.boxes) for s in uploaded) == [0, 1, 2]
    assert main(["samples", "import", str(FIXTURES / "cvat_annotations.xml"), "--format", "label-studio",
                 "--images", str(FIXTURES / "images"), "--out", str(tmp_path / "x")]) == 2
    assert "bad_label_studio" in capsys.readouterr().err


def test_sim_labeller_labels_recorded_sim_frames_with_their_truth(tmp_path):
    env = load_environment("e1_dark_corridor")
    truth = render_frame(env, 1234)
    write_frame(tmp_path / "rec", 0, *encode_frame(truth.image, np.zeros((0, 7)), np.zeros((0, 6)),
                                                  source_id="sim:e1_dark_corridor:1234"))
    write_frame(tmp_path / "rec", 1, *encode_frame(truth.image, np.zeros((0, 7)), np.zeros((0, 6)),
                                                  source_id="sim:e1_dark_corridor:1235"))
    write_frame(tmp_path / "rec", 2, *encode_frame(truth.image, np.zeros((0, 7)), np.zeros((0, 6)), source_id="cam0.png"))
    frames = read_recording(tmp_path / "rec")
    s = SimLabeller().label(frames[0])
    np.testing.assert_array_equal(s.boxes, truth.boxes)
    np.testing.assert_array_equal(s.labels, truth.labels)
    assert s.image_id == "0000000000"
    with pytest.raises(LabellingError, match="is not the recorded image"):
        SimLabeller().label(frames[1])
    with pytest.raises(LabellingError, match="not a simulated frame") as e:
        SimLabeller().label(frames[2])
    assert e.value.code == "bad_source"
    assert parse_sim_source("sim:envs/my:building.json:42") == ("envs/my:building.json", 42)
