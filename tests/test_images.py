"""The one safe image decoder: byte cap, probed formats only, pixel cap before decoding."""
from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from image_bombs import FORMATS, header_bomb, png_bomb
from PIL import Image

from perception_common.images import ImageError, ImageLimits, decode_image, probe_image


def _encoded(fmt: str, w: int = 40, h: int = 30) -> bytes:
    img = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format=fmt)
    return buf.getvalue()


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_probed_format_decodes(fmt):
    data = _encoded(fmt)
    assert probe_image(data) == (fmt, 40, 30)
    assert decode_image(data).shape == (30, 40, 3)


@pytest.mark.parametrize("fmt", FORMATS)
def test_bombs_are_refused_from_the_header(fmt, monkeypatch):
    calls = []
    monkeypatch.setattr(cv2, "imdecode", lambda *a: calls.append(a))
    bomb = header_bomb(fmt, 5000, 4000)
    assert len(bomb) < 2000
    with pytest.raises(ImageError, match="5000x4000 pixels exceeds the cap of 16777216") as e:
        decode_image(bomb)
    assert e.value.code == "bad_image" and calls == []


def test_a_valid_png_bomb_is_refused_without_decoding(monkeypatch):
    calls = []
    monkeypatch.setattr(cv2, "imdecode", lambda *a: calls.append(a))
    bomb = png_bomb(3000, 3000)  # complete and decodable: 27 MB of pixels in ~30 KB
    with pytest.raises(ImageError, match="3000x3000 pixels exceeds the cap of 4000000"):
        decode_image(bomb, ImageLimits(max_pixels=4_000_000))
    assert calls == []


def test_byte_cap_and_unprobed_formats():
    data = _encoded("PNG")
    with pytest.raises(ImageError, match=f"{len(data)} bytes exceeds the cap of 100 bytes") as e:
        decode_image(data, ImageLimits(max_bytes=100))
    assert e.value.code == "too_large"
    ppm = b"P6\n4 4\n255\n" + bytes(48)  # cv2 decodes it, but its size is not probed: refused
    assert cv2.imdecode(np.frombuffer(ppm, np.uint8), cv2.IMREAD_COLOR) is not None
    for bad in (ppm, _encoded("GIF"), b"", b"\x89PNG\r\n\x1a\n", _encoded("PNG")[:40]):
        with pytest.raises(ImageError) as e:
            decode_image(bad)
        assert e.value.code == "bad_image"
