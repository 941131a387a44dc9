"""Image reading and writing with validation (colour: 8-bit RGB; depth: 16-bit single channel).

Errors name the file and say what is wrong with it (missing, empty, truncated, not an image, wrong
bit depth, channel count or size). Writes are atomic and byte-deterministic (same array, same
bytes), which resumable commands rely on.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import cv2
import numpy as np

from directfusion.errors import ImageError
from directfusion.io.atomic import atomic_write_bytes

__all__ = ["read_image_bytes", "read_color", "read_gray", "read_depth", "encode_png", "write_png", "write_color", "write_depth"]

_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"


def read_image_bytes(path: str | Path) -> bytes:
    """The bytes of an image file, checked for presence, emptiness and (PNG/JPEG) truncation."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise ImageError("image file not found", p) from None
    except IsADirectoryError:
        raise ImageError("is a folder, expected an image file", p) from None
    except OSError as e:
        raise ImageError(f"cannot read: {e.strerror or e}", p) from None
    if not data:
        raise ImageError("empty file (0 bytes)", p)
    if data.startswith(_PNG_SIG):
        if not data.rstrip(b"\x00").endswith(_PNG_IEND):
            raise ImageError(f"truncated PNG ({len(data)} bytes, no IEND chunk)", p)
        _check_png_chunks(data, p)
    elif data[:2] == b"\xff\xd8":
        if b"\xff\xd9" not in data[-64:]:
            raise ImageError(f"truncated JPEG ({len(data)} bytes, no end marker)", p)
    return data


def _check_png_chunks(data: bytes, p: Path) -> None:
    """Walk the PNG chunks and check their CRCs (~3 % of a decode).

    Damaged data is reported here, naming the chunk, instead of reaching libpng, which prints its
    own "libpng error: ..." lines on stderr before OpenCV gives up.
    """
    view, n, i = memoryview(data), len(data), len(_PNG_SIG)
    while i + 12 <= n:
        length = int.from_bytes(view[i:i + 4], "big")
        end = i + 12 + length
        if end > n:
            raise ImageError(f"not a readable image: corrupt PNG (the chunk at byte {i} claims {length} bytes, "
                             "past the end of the file)", p)
        kind = bytes(view[i + 4:i + 8])
        if zlib.crc32(view[i + 4:i + 8 + length]) != int.from_bytes(view[i + 8 + length:end], "big"):
            raise ImageError(f"not a readable image: corrupt PNG (CRC error in the {kind.decode('latin-1')!r} chunk "
                             f"at byte {i}; the file is damaged)", p)
        if kind == b"IEND":
            return
        i = end
    raise ImageError(f"truncated PNG ({n} bytes, no IEND chunk)", p)


def _decode(path: Path, flags: int) -> np.ndarray:
    data = read_image_bytes(path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise ImageError("not a readable image (corrupt or unsupported format)", path)
    return img


def _check_shape(path: Path, img: np.ndarray, shape: tuple[int, int] | None, what: str) -> None:
    if shape is not None and img.shape[:2] != tuple(shape):
        raise ImageError(
            f"{what} image is {img.shape[1]}x{img.shape[0]}, expected {shape[1]}x{shape[0]} (camera size in the rig)",
            path,
        )


def read_color(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """An 8-bit colour image as ``(H, W, 3)`` uint8 **RGB**; grey images are replicated to 3 channels.

    ``shape`` ``(H, W)``, when given, is checked.
    """
    p = Path(path)
    img = _decode(p, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint8:
        raise ImageError(
            f"is a {img.dtype.itemsize * 8}-bit image, expected 8-bit colour (colour and depth swapped?)", p
        )
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        raise ImageError(f"has {img.shape[2]} channels, expected 1, 3 or 4", p)
    _check_shape(p, img, shape, "colour")
    return img


def read_gray(path: str | Path) -> np.ndarray:
    """An 8-bit image as ``(H, W)`` uint8 grey (calibration images: IR or colour)."""
    p = Path(path)
    img = _decode(p, cv2.IMREAD_UNCHANGED)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageError(f"unsupported pixel type {img.dtype}", p)
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    return img


def read_depth(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A 16-bit depth PNG as ``(H, W)`` uint16 raw units."""
    p = Path(path)
    img = _decode(p, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint16:
        raise ImageError(
            f"is an {img.dtype.itemsize * 8}-bit image, expected 16-bit depth (colour and depth swapped?)", p
        )
    if img.ndim != 2:
        raise ImageError(f"has {img.shape[2]} channels, expected single-channel 16-bit depth", p)
    _check_shape(p, img, shape, "depth")
    return img


def encode_png(image: np.ndarray, rgb: bool = True) -> bytes:
    """PNG bytes of an ``(H, W)`` / ``(H, W, 3)`` uint8 or uint16 array (RGB order when ``rgb``)."""
    img = np.ascontiguousarray(image)
    if img.ndim == 3 and img.shape[2] == 3 and rgb:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ImageError(f"cannot encode a {img.shape} {img.dtype} array as PNG")
    return buf.tobytes()


def write_png(path: str | Path, image: np.ndarray, rgb: bool = True) -> None:
    """Atomically write an array as PNG (see :func:`encode_png`)."""
    atomic_write_bytes(path, encode_png(image, rgb=rgb))


def write_color(path: str | Path, color: np.ndarray) -> None:
    """Atomically write an ``(H, W, 3)`` uint8 RGB image as PNG."""
    if color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
        raise ImageError(f"colour must be (H, W, 3) uint8, got {color.shape} {color.dtype}", path)
    write_png(path, color)


def write_depth(path: str | Path, depth: np.ndarray) -> None:
    """Atomically write an ``(H, W)`` uint16 depth image as 16-bit PNG."""
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise ImageError(f"depth must be (H, W) uint16, got {depth.shape} {depth.dtype}", path)
    write_png(path, depth, rgb=False)
