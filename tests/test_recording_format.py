"""The recording layout shared by the agent (writer) and the cloud (reader)."""
import numpy as np
import pytest

from perception_common.recording import RecordingError, encode_frame, png_params, read_recording, write_frame


def _frame(seed: int):
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    proposals = rng.random((5, 7), dtype=np.float32)
    detections = np.array([[1, 2, 10, 12, 0.9, 1]], np.float32)
    return image, proposals, detections


def test_frames_round_trip_in_order(tmp_path):
    for seq in (3, 1, 2):
        image, props, dets = _frame(seq)
        png, npz = encode_frame(image, props, dets, source_id=f"sim:e1:{seq}", stamp_ns=1765778400123456789 + seq,
                                mode="adapted", adapter_version=4, frame=seq * 10)
        assert write_frame(tmp_path, seq, png, npz) == len(png) + len(npz)
    frames = read_recording(tmp_path)
    assert [f.seq for f in frames] == [1, 2, 3]
    image, props, dets = _frame(2)
    f = frames[1]
    assert np.array_equal(f.load_image(), image)
    assert np.array_equal(f.proposals, props) and np.array_equal(f.detections, dets)
    assert (f.source_id, f.stamp_ns, f.mode, f.adapter_version, f.frame) == (
        "sim:e1:2", 1765778400123456791, "adapted", 4, 20)


def test_half_written_frames_are_ignored_and_bad_ones_named(tmp_path):
    image, props, dets = _frame(0)
    png, npz = encode_frame(image, props, dets)
    write_frame(tmp_path, 0, png, npz)
    (tmp_path / "frames" / "0000000001.png").write_bytes(png)  # a crash before the .npz
    assert [f.seq for f in read_recording(tmp_path)] == [0]
    (tmp_path / "frames" / "0000000002.png").write_bytes(png)
    (tmp_path / "frames" / "0000000002.npz").write_bytes(b"garbage")
    with pytest.raises(RecordingError, match="0000000002.npz"):
        read_recording(tmp_path)


def test_empty_or_missing_recording_is_refused(tmp_path):
    with pytest.raises(RecordingError, match="not a recording"):
        read_recording(tmp_path)
    (tmp_path / "frames").mkdir()
    with pytest.raises(RecordingError, match="no complete frame"):
        read_recording(tmp_path)


def _smooth_image() -> np.ndarray:
    """A gradient with a little noise: compressible, as a camera frame is (to ~55 %)."""
    rng = np.random.default_rng(7)
    ramp = np.linspace(0, 200, 64, dtype=np.float32)[None, :, None] + rng.integers(0, 4, (48, 64, 3))
    return ramp.astype(np.uint8)


def test_stored_and_compressed_pngs_read_back_the_same_pixels(tmp_path):
    image, props, dets = _smooth_image(), *_frame(0)[1:]
    stored = encode_frame(image, props, dets, frame=0)  # the default: the recorder's cheap encoding
    packed = encode_frame(image, props, dets, frame=1, compress=True)
    write_frame(tmp_path, 0, *stored)
    write_frame(tmp_path, 1, *packed)
    assert len(packed[0]) < 0.8 * len(stored[0])
    assert len(stored[0]) >= image.size  # stored deflate blocks: every pixel byte is there
    for f in read_recording(tmp_path):
        assert np.array_equal(f.load_image(), image)


def test_compressed_is_opencvs_default_png_and_stored_is_unfiltered():
    import zlib

    import cv2

    image = _smooth_image()
    assert png_params(True) and cv2.imencode(".png", image, png_params(True))[1].tobytes() == \
        cv2.imencode(".png", image)[1].tobytes()  # what the recording wrote before it had a choice
    png = cv2.imencode(".png", image, png_params(False))[1].tobytes()
    data, at = b"", 8  # the chunks after the signature: length, type, data, CRC
    while at < len(png):
        size, kind = int.from_bytes(png[at:at + 4], "big"), png[at + 4:at + 8]
        data += png[at + 8:at + 8 + size] if kind == b"IDAT" else b""
        at += 12 + size
    rows = zlib.decompress(data)
    stride = image.shape[1] * 3 + 1
    assert {rows[i] for i in range(0, len(rows), stride)} == {0}  # each row's filter byte: none
