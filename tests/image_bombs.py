"""Decompression bombs for the tests and benchmarks/bench_image_bombs.py: small files whose
headers announce a huge image, in every format the safe decoder probes.

``header_bomb(fmt, width, height)``: a real small image whose header is patched to announce
``width x height`` (the pixel data is that of the small image, so a decoder that trusts the
header allocates the full size first and then fails or pads). ``png_bomb(width, height)``: a
complete, valid PNG of that size (all black), a few hundred KB for 16383 x 16383.
"""
from __future__ import annotations

import io
import struct
import zlib

import numpy as np
from PIL import Image

FORMATS = ("PNG", "JPEG", "WEBP", "BMP", "TIFF")


def _small(fmt: str) -> bytes:
    img = Image.fromarray(np.full((16, 16, 3), 90, np.uint8))
    buf = io.BytesIO()
    img.save(buf, format=fmt, **({"lossless": True} if fmt == "WEBP" else {}))
    return buf.getvalue()


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def header_bomb(fmt: str, width: int, height: int) -> bytes:
    data = bytearray(_small(fmt))
    if fmt == "PNG":
        ihdr = struct.pack(">II", width, height) + bytes(data[24:29])
        return bytes(data[:8]) + _png_chunk(b"IHDR", ihdr) + bytes(data[33:])
    if fmt == "JPEG":
        i = 2
        while i < len(data):
            marker, seg_len = data[i + 1], struct.unpack(">H", data[i + 2:i + 4])[0]
            if 0xC0 <= marker <= 0xC2:
                data[i + 5:i + 9] = struct.pack(">HH", height, width)
                return bytes(data)
            i += 2 + seg_len
        raise AssertionError("no SOF marker")
    if fmt == "WEBP":
        assert data[12:16] == b"VP8L", "expected a simple lossless WebP"
        bits = struct.unpack("<I", data[21:25])[0]
        bits = (bits & ~0x0FFFFFFF) | (width - 1) | ((height - 1) << 14)
        data[21:25] = struct.pack("<I", bits)
        return bytes(data)
    if fmt == "BMP":
        data[18:26] = struct.pack("<ii", width, height)
        return bytes(data)
    if fmt == "TIFF":
        assert data[:4] == b"II*\x00"
        (ifd,) = struct.unpack("<I", data[4:8])
        (n,) = struct.unpack("<H", data[ifd:ifd + 2])
        for e in range(n):
            at = ifd + 2 + 12 * e
            tag, typ = struct.unpack("<HH", data[at:at + 4])
            if tag in (256, 257):
                value = width if tag == 256 else height
                data[at + 8:at + 12] = struct.pack("<H2x", value) if typ == 3 else struct.pack("<I", value)
        return bytes(data)
    raise ValueError(fmt)


def png_bomb(width: int, height: int) -> bytes:
    """A valid all-black RGB PNG of width x height, compressed row by row (never all in memory)."""
    comp = zlib.compressobj(9)
    row = bytes(1 + 3 * width)  # filter byte 0 + black pixels
    parts = [comp.compress(row) for _ in range(height)]
    parts.append(comp.flush())
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", b"".join(parts)) + _png_chunk(b"IEND", b"")
