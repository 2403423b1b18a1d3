"""The one safe image decoder: encoded bytes -> BGR uint8 [H, W, 3], with the decompression-bomb
guards checked before a single pixel is decoded.

Every place that decodes bytes it did not make itself (the responder's request images, the
orchestrator's uploads, the sample readers, the agent's image folders) goes through
``decode_image`` here, so one set of limits guards them all:

1. ``len(data) <= limits.max_bytes`` (the per-image byte cap);
2. the format is sniffed from its magic bytes and must be one whose header we can read
   without decoding (``PROBED_FORMATS``); anything else cv2 might accept (PPM, JPEG 2000,
   OpenEXR, HDR...) is refused, because its size could not be checked first;
3. width x height, read from the header only (Pillow's lazy ``Image.open``, which parses the
   header and stops), must be <= ``limits.max_pixels``;
4. only then cv2 decodes, and the result must have the size the header announced (so a file
   that tells Pillow one size and cv2 another is refused too).

Errors are ``ImageError`` with ``code`` "too_large" (over the byte cap) or "bad_image"
(unsupported, undecodable, or over the pixel cap); messages name the size, never a path.
"""
from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

__all__ = ["DEFAULT_MAX_IMAGE_BYTES", "DEFAULT_MAX_IMAGE_PIXELS", "PROBED_FORMATS", "ImageLimits",
           "ImageError", "sniff_format", "probe_image", "check_image", "decode_image"]

DEFAULT_MAX_IMAGE_BYTES = 8 * 2**20  # 8 MiB: a 4096x4096 JPEG at high quality fits
DEFAULT_MAX_IMAGE_PIXELS = 4096 * 4096
# Pillow format name for each magic-byte signature cv2 would also recognise.
PROBED_FORMATS = ("PNG", "JPEG", "WEBP", "BMP", "TIFF")


@dataclass(frozen=True)
class ImageLimits:
    max_bytes: int = DEFAULT_MAX_IMAGE_BYTES  # encoded bytes of one image
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS  # width x height of one image

    def __post_init__(self) -> None:
        if int(self.max_bytes) < 1 or int(self.max_pixels) < 1:
            raise ValueError(f"image limits must be >= 1, got {self.max_bytes} bytes / {self.max_pixels} pixels")


class ImageError(ValueError):
    """An image refused; ``code`` is "too_large" or "bad_image"."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def sniff_format(data: bytes) -> str | None:
    """The format named by the first bytes (one of PROBED_FORMATS), or None."""
    head = bytes(data[:12])
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "PNG"
    if head.startswith(b"\xff\xd8\xff"):
        return "JPEG"
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "WEBP"
    if head.startswith(b"BM"):
        return "BMP"
    if head.startswith((b"II*\x00", b"MM\x00*")):
        return "TIFF"
    return None


def probe_image(data: bytes) -> tuple[str, int, int]:
    """(format, width, height) from the header alone; ImageError("bad_image") if the format is
    not one of PROBED_FORMATS or its header does not parse."""
    fmt = sniff_format(data)
    if fmt is None:
        raise ImageError("bad_image", f"not a PNG, JPEG, WebP, BMP or TIFF image ({len(data)} bytes; "
                                      "other formats are refused because their size cannot be checked before decoding)")
    from PIL import Image

    try:
        # Lazy: reads the header, allocates no pixels. Pillow's own bomb check may fire first
        # for a huge image (DecompressionBombError); it is a refusal all the same.
        with Image.open(io.BytesIO(data), formats=[fmt]) as im:
            width, height = im.size
    except Image.DecompressionBombError:
        raise ImageError("bad_image", f"{fmt} image header announces far too many pixels (decompression bomb)") from None
    except Exception as e:
        raise ImageError("bad_image", f"{fmt} image header does not parse ({type(e).__name__})") from None
    return fmt, int(width), int(height)


def check_image(data: bytes, limits: ImageLimits = ImageLimits()) -> tuple[str, int, int]:
    """Guards 1-3 (bytes, format, pixels) without decoding -> (format, width, height)."""
    if len(data) > limits.max_bytes:
        raise ImageError("too_large", f"image of {len(data)} bytes exceeds the cap of {limits.max_bytes} bytes")
    fmt, width, height = probe_image(data)
    if width < 1 or height < 1:
        raise ImageError("bad_image", f"{fmt} image of {width}x{height} pixels is empty")
    if width * height > limits.max_pixels:
        raise ImageError("bad_image", f"{fmt} image of {width}x{height} pixels exceeds the cap of {limits.max_pixels} pixels")
    return fmt, width, height


def decode_image(data: bytes | bytearray | memoryview, limits: ImageLimits = ImageLimits()) -> np.ndarray:
    """Encoded image bytes -> BGR uint8 [H, W, 3], after ``check_image``; ImageError otherwise."""
    import cv2

    data = bytes(data)
    fmt, width, height = check_image(data, limits)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ImageError("bad_image", f"{fmt} image of {width}x{height} pixels does not decode ({len(data)} bytes)")
    # cv2 applies a JPEG's EXIF orientation, which may swap the sides.
    if (img.shape[1], img.shape[0]) not in ((width, height), (height, width)) or img.ndim != 3 or img.shape[2] != 3:
        raise ImageError("bad_image", f"{fmt} image decodes to {img.shape[1]}x{img.shape[0]}, its header says {width}x{height}")
    return img
