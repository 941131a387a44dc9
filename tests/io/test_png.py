"""PNG decoding: libdeflate + the unfilter kernel against a plain-numpy PNG encoder (every filter
type, every layout read) and against libpng; damaged data refused."""

from __future__ import annotations

import zlib

import cv2
import imagecodecs
import numpy as np
import pytest

from conftest import data_path
from directfusion.io import png


def _chunk(kind: bytes, body: bytes) -> bytes:
    return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")


def ref_filter(img: np.ndarray, depth: int, filters: np.ndarray) -> bytes:
    """PNG scanlines of ``img`` with the given filter type per row (numpy, the spec's formulas)."""
    h = img.shape[0]
    raw = (img.astype(">u2") if depth == 16 else img).reshape(h, -1).view(np.uint8).reshape(h, -1).astype(np.int32)
    ch = 1 if img.ndim == 2 else img.shape[2]
    bpp = ch * depth // 8
    out = []
    for r in range(h):
        x = raw[r]
        up = raw[r - 1] if r else np.zeros_like(x)
        left = np.concatenate([np.zeros(bpp, np.int32), x[:-bpp]])
        ul = np.concatenate([np.zeros(bpp, np.int32), up[:-bpp]])
        f = int(filters[r])
        if f == 0:
            pred = np.zeros_like(x)
        elif f == 1:
            pred = left
        elif f == 2:
            pred = up
        elif f == 3:
            pred = (left + up) // 2
        else:
            p = left + up - ul
            pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - ul)
            pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, ul))
        out.append(bytes([f]) + ((x - pred) & 255).astype(np.uint8).tobytes())
    return b"".join(out)


def ref_png(img: np.ndarray, depth: int, filters: np.ndarray, idat_parts: int = 3) -> bytes:
    ch = 1 if img.ndim == 2 else img.shape[2]
    colour = {1: 0, 2: 4, 3: 2, 4: 6}[ch]
    h, w = img.shape[:2]
    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([depth, colour, 0, 0, 0])
    z = zlib.compress(ref_filter(img, depth, filters), 6)
    cut = np.linspace(0, len(z), idat_parts + 1).astype(int)
    idats = b"".join(_chunk(b"IDAT", z[a:b]) for a, b in zip(cut[:-1], cut[1:]))
    text = _chunk(b"tEXt", b"Comment\x00synthetic")
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + text + idats + _chunk(b"IEND", b"")


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
@pytest.mark.parametrize("depth", [8, 16])
def test_every_filter_and_layout_decodes_to_the_image(channels, depth):
    rng = np.random.default_rng(channels * 100 + depth)
    h, w = 37, 53
    shape = (h, w) if channels == 1 else (h, w, channels)
    # smooth + noise: every filter's predictions wrap around 256 somewhere
    base = np.add.outer(np.arange(h), np.arange(w)) * (7 if depth == 8 else 1500)
    base = base[..., None] if channels > 1 else base
    img = ((base + rng.integers(0, 60 if depth == 8 else 9000, shape)) % (1 << depth)).astype(np.uint8 if depth == 8 else np.uint16)
    filters = np.arange(h) % 5
    data = ref_png(img, depth, filters)
    assert png.decodes(data)
    got = png.decode(data)
    assert got.dtype == img.dtype and got.shape == img.shape
    np.testing.assert_array_equal(got, img)
    np.testing.assert_array_equal(got, imagecodecs.png_decode(data))  # libpng agrees


def test_opencv_written_frames_decode_as_libpng_does():
    rng = np.random.default_rng(0)
    colour = cv2.GaussianBlur(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), (5, 5), 2)
    depth = (cv2.GaussianBlur(rng.integers(0, 60000, (48, 64)).astype(np.float32), (5, 5), 2)).astype(np.uint16)
    for img in (colour, depth, colour[..., 0]):
        for level in (1, 9):
            data = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, level])[1].tobytes()
            np.testing.assert_array_equal(png.decode(data), imagecodecs.png_decode(data))


def test_layouts_left_to_libpng():
    img = np.arange(48, dtype=np.uint8).reshape(6, 8)
    data = ref_png(img, 8, np.zeros(6, int))
    pal = bytearray(data)
    pal[25] = 3  # palette
    assert not png.decodes(bytes(pal))
    il = bytearray(data)
    il[28] = 1  # Adam7
    assert not png.decodes(bytes(il))
    low = bytearray(data)
    low[24] = 4
    assert not png.decodes(bytes(low))


def _damage(data: bytes, at: int) -> bytes:
    b = bytearray(data)
    b[at] ^= 0x5A
    return bytes(b)


def test_damaged_data_is_refused():
    img = (np.arange(40 * 30 * 3) % 251).astype(np.uint8).reshape(30, 40, 3)
    data = ref_png(img, 8, np.arange(30) % 5, idat_parts=1)
    idat = data.index(b"IDAT")
    with pytest.raises(png.PngDataError, match="CRC of a IDAT"):
        png.decode(_damage(data, idat + 20))
    with pytest.raises(png.PngDataError, match="CRC of a IHDR"):
        png.decode(_damage(data, 30))
    # damaged compressed data with a valid CRC: the zlib stream's own checks
    body_len = int.from_bytes(data[idat - 4:idat], "big")
    body = bytearray(data[idat + 4:idat + 4 + body_len])
    body[len(body) // 2] ^= 0xFF
    fixed = data[:idat - 4] + _chunk(b"IDAT", bytes(body)) + data[idat + 8 + body_len:]
    with pytest.raises(png.PngDataError, match="compressed data"):
        png.decode(fixed)
    # fewer rows than the header says
    short = ref_png(img[:20], 8, np.zeros(20, int))
    hdr = bytearray(short[:33])
    hdr[20:24] = (30).to_bytes(4, "big")
    hdr[29:33] = zlib.crc32(bytes(hdr[12:29])).to_bytes(4, "big")
    with pytest.raises(png.PngDataError, match="decode to"):
        png.decode(bytes(hdr) + short[33:])
    # an unknown filter type
    raw = bytearray(ref_filter(img, 8, np.zeros(30, int)))
    raw[5 * (40 * 3 + 1)] = 7
    z = zlib.compress(bytes(raw))
    bad = data[:idat - 4] + _chunk(b"IDAT", z) + _chunk(b"IEND", b"")
    with pytest.raises(png.PngDataError, match="scanline 5"):
        png.decode(bad)
    # a damaged ancillary chunk is not read (libpng discards it too)
    text = data.index(b"tEXt")
    np.testing.assert_array_equal(png.decode(_damage(data, text + 6)), img)


def test_real_frames_equal_libpng():
    seq = data_path("tum_fr1_rpy")
    files = sorted((seq / "rgb").glob("*.png"))[:5] + sorted((seq / "depth").glob("*.png"))[:5]
    for f in files:
        data = f.read_bytes()
        np.testing.assert_array_equal(png.decode(data), imagecodecs.png_decode(data))
