"""Pascal VOC and YOLO folders <-> Sample lists, and their errors."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception_common.sample_formats import detect_format, read_samples, read_voc, read_yolo, write_voc, write_yolo
from perception_common.samples import Sample, SampleError, write_coco


def _samples(n=3):
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        img = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
        boxes = np.array([[5, 6, 30, 50], [40, 10, 70, 55]], np.float32)[: 1 + i % 2]
        out.append(Sample(img, boxes, np.array([0, 1])[: len(boxes)], f"im{i}"))
    return out


@pytest.mark.parametrize("fmt", ["coco", "voc", "yolo"])
def test_round_trip(tmp_path, fmt):
    samples = _samples()
    {"coco": write_coco, "voc": write_voc, "yolo": write_yolo}[fmt](samples, tmp_path)
    assert detect_format(tmp_path) == fmt
    back = read_samples(tmp_path)
    assert len(back) == len(samples)
    for a, b in zip(samples, back):
        assert np.array_equal(a.image, b.image)
        np.testing.assert_allclose(a.boxes, b.boxes, atol=0.02)
        assert a.labels.tolist() == b.labels.tolist()


def test_voc_aliases_difficult_and_flat_layout(tmp_path):
    img = np.zeros((40, 50, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    (tmp_path / "a.xml").write_text(
        "<annotation><filename>a.png</filename><size><width>50</width><height>40</height></size>"
        "<object><name>Door_Open</name><difficult>1</difficult><bndbox><xmin>1</xmin><ymin>2</ymin>"
        "<xmax>20</xmax><ymax>30</ymax></bndbox></object></annotation>")
    [s] = read_voc(tmp_path)
    assert s.labels.tolist() == [1] and s.difficult.tolist() == [True]
    np.testing.assert_allclose(s.boxes, [[1, 2, 20, 30]])


def test_voc_errors_name_the_file(tmp_path):
    write_voc(_samples(1), tmp_path)
    xml = next((tmp_path / "Annotations").glob("*.xml"))
    xml.write_text(xml.read_text().replace("<name>closed</name>", "<name>window</name>"))
    with pytest.raises(SampleError, match=r"im0\.xml.*unknown class 'window'"):
        read_voc(tmp_path)
    xml.write_text("<annotation><object>")
    with pytest.raises(SampleError, match="not valid XML"):
        read_voc(tmp_path)


def test_voc_box_outside_and_size_mismatch(tmp_path):
    write_voc(_samples(1), tmp_path)
    xml = next((tmp_path / "Annotations").glob("*.xml"))
    text = xml.read_text()
    xml.write_text(text.replace("<xmax>30.00</xmax>", "<xmax>300.00</xmax>"))
    with pytest.raises(SampleError, match="outside"):
        read_voc(tmp_path)
    xml.write_text(text.replace("<width>80</width>", "<width>81</width>"))
    with pytest.raises(SampleError, match="<size> says 81x60"):
        read_voc(tmp_path)


def test_yolo_errors(tmp_path):
    write_yolo(_samples(2), tmp_path)
    lbl = tmp_path / "labels" / "im0.txt"
    lbl.write_text("7 0.5 0.5 0.1 0.1\n")
    with pytest.raises(SampleError, match="class id 7"):
        read_yolo(tmp_path)
    lbl.write_text("0 0.5 nan 0.1 0.1\n")
    with pytest.raises(SampleError, match="non-finite"):
        read_yolo(tmp_path)
    lbl.write_text("0 0.5 0.5\n")
    with pytest.raises(SampleError, match="expected 'class cx cy w h'"):
        read_yolo(tmp_path)
    lbl.write_text("")
    (tmp_path / "labels" / "ghost.txt").write_text("0 0.5 0.5 0.1 0.1\n")
    with pytest.raises(SampleError, match="without an image: labels/ghost.txt"):
        read_yolo(tmp_path)


def test_yolo_without_classes_file_uses_default_ids(tmp_path):
    write_yolo(_samples(2), tmp_path)
    (tmp_path / "classes.txt").unlink()
    assert [s.labels.tolist() for s in read_yolo(tmp_path)] == [[0], [0, 1]]


def test_corrupt_image_and_unknown_layout(tmp_path):
    write_yolo(_samples(1), tmp_path / "y")
    (tmp_path / "y" / "images" / "im0.png").write_bytes(b"not a png")
    with pytest.raises(SampleError, match="not a decodable"):
        read_samples(tmp_path / "y")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SampleError, match="not a COCO"):
        detect_format(tmp_path / "empty")
