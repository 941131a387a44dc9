"""Image reading with validation: every broken or mismatched file is a one-line error naming it."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from directfusion.errors import ImageError
from directfusion.io.images import encode_png, read_color, read_depth, read_gray, read_image_bytes, write_color, write_depth

RNG = np.random.default_rng(0)


def rgb_image(h=24, w=32):
    return RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_colour_is_rgb_and_depth_is_uint16(tmp_path):
    rgb = rgb_image()
    cv2.imwrite(str(tmp_path / "c.png"), rgb[..., ::-1])  # OpenCV writes BGR
    assert np.array_equal(read_color(tmp_path / "c.png", (24, 32)), rgb)
    write_color(tmp_path / "w.png", rgb)
    assert np.array_equal(read_color(tmp_path / "w.png"), rgb)
    assert np.array_equal(cv2.imread(str(tmp_path / "w.png"))[..., ::-1], rgb)  # files hold ordinary RGB PNGs
    d = RNG.integers(0, 65536, (24, 32), dtype=np.uint16)
    write_depth(tmp_path / "d.png", d)
    got = read_depth(tmp_path / "d.png", (24, 32))
    assert got.dtype == np.uint16 and np.array_equal(got, d)
    # grey and RGBA colour images are accepted
    cv2.imwrite(str(tmp_path / "g.png"), rgb[..., 0])
    assert np.array_equal(read_color(tmp_path / "g.png"), np.repeat(rgb[..., :1], 3, axis=2))
    cv2.imwrite(str(tmp_path / "a.png"), np.dstack([rgb[..., ::-1], np.full((24, 32), 7, np.uint8)]))
    assert np.array_equal(read_color(tmp_path / "a.png"), rgb)
    v, u = np.mgrid[0:24, 0:32]
    smooth = np.dstack([u * 8, v * 10, 255 - u * 4]).astype(np.uint8)  # JPEG keeps smooth colour
    cv2.imwrite(str(tmp_path / "j.jpg"), smooth[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
    assert np.abs(read_color(tmp_path / "j.jpg").astype(int) - smooth).mean() < 3
    assert read_gray(tmp_path / "c.png").shape == (24, 32)
    cv2.imwrite(str(tmp_path / "g16.png"), (d // 256 * 256).astype(np.uint16))
    assert np.array_equal(read_gray(tmp_path / "g16.png"), (d // 256).astype(np.uint8))


def test_writes_are_deterministic_and_atomic(tmp_path):
    rgb = rgb_image()
    assert encode_png(rgb) == encode_png(rgb.copy())
    write_color(tmp_path / "x.png", rgb)
    first = (tmp_path / "x.png").read_bytes()
    write_color(tmp_path / "x.png", rgb)
    assert (tmp_path / "x.png").read_bytes() == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.png"]
    with pytest.raises(ImageError, match=r"colour must be \(H, W, 3\) uint8"):
        write_color(tmp_path / "bad.png", rgb.astype(np.float32))
    with pytest.raises(ImageError, match=r"depth must be \(H, W\) uint16"):
        write_depth(tmp_path / "bad.png", np.zeros((4, 4), np.float32))
    assert not (tmp_path / "bad.png").exists()


def _png(tmp_path, name, img):
    p = tmp_path / name
    cv2.imwrite(str(p), img)
    return p


@pytest.mark.parametrize("reader", [read_color, read_depth])
def test_broken_files(tmp_path, reader):
    good = _png(tmp_path, "good.png", rgb_image() if reader is read_color else np.zeros((24, 32), np.uint16))
    data = good.read_bytes()
    cases = {
        "truncated.png": (data[: len(data) // 2], r"truncated PNG \(\d+ bytes, no IEND chunk\)"),
        "zero.png": (b"", r"empty file \(0 bytes\)"),
        "garbage.png": (b"this is not an image at all", r"not a readable image"),
        "corrupt.png": (data[:40] + bytes(len(data) - 52) + data[-12:], r"not a readable image"),
    }
    for name, (content, msg) in cases.items():
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(ImageError, match=msg) as e:
            reader(p)
        assert str(e.value).startswith(str(p) + ": ") and "\n" not in str(e.value)
    with pytest.raises(ImageError, match="image file not found"):
        reader(tmp_path / "nope.png")
    with pytest.raises(ImageError, match="is a folder"):
        reader(tmp_path)
    jpg = tmp_path / "t.jpg"
    cv2.imwrite(str(jpg), rgb_image())
    jpg.write_bytes(jpg.read_bytes()[:-200])
    with pytest.raises(ImageError, match="truncated JPEG"):
        reader(jpg)


def test_unreadable_file(tmp_path, monkeypatch):
    p = _png(tmp_path, "locked.png", rgb_image())

    def denied(self):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "read_bytes", denied)  # tests run as root: chmod would not stop them
    with pytest.raises(ImageError, match=r"locked\.png: cannot read: Permission denied"):
        read_color(p)


def test_wrong_kinds_and_sizes(tmp_path):
    c8 = _png(tmp_path, "c8.png", rgb_image())
    d16 = _png(tmp_path, "d16.png", np.ones((24, 32), np.uint16))
    c16 = _png(tmp_path, "c16.png", np.ones((24, 32, 3), np.uint16))
    d8 = _png(tmp_path, "d8.png", np.ones((24, 32), np.uint8))
    with pytest.raises(ImageError, match=r"d8\.png: is an 8-bit image, expected 16-bit depth \(colour and depth swapped\?\)"):
        read_depth(d8)
    with pytest.raises(ImageError, match=r"c8\.png: is an 8-bit image, expected 16-bit depth"):
        read_depth(c8)
    with pytest.raises(ImageError, match=r"c16\.png: is a 16-bit image, expected 8-bit colour"):
        read_color(c16)
    with pytest.raises(ImageError, match=r"d16\.png: is a 16-bit image, expected 8-bit colour"):
        read_color(d16)
    with pytest.raises(ImageError, match=r"has 3 channels, expected single-channel 16-bit depth"):
        read_depth(c16)
    with pytest.raises(ImageError, match=r"colour image is 32x24, expected 64x48 \(camera size in the rig\)"):
        read_color(c8, (48, 64))
    with pytest.raises(ImageError, match=r"depth image is 32x24, expected 16x12"):
        read_depth(d16, (12, 16))
    assert read_image_bytes(d16).startswith(b"\x89PNG")
