"""Image reading and writing with validation (colour: 8-bit RGB; depth: 16-bit single channel).

Errors name the file and say what is wrong with it (missing, empty, truncated, not an image, wrong
bit depth, channel count or size). Writes are atomic and byte-deterministic (same array, same
bytes), which resumable commands rely on.

PNGs in the layouts captures use (8/16-bit grey, RGB, RGBA, not interlaced) are decoded by
:mod:`directfusion.io.png` (libdeflate and a compiled unfilter: the same pixels as libpng and OpenCV,
the tests compare them, in less time, ``bench/decode.py``); the rest (palettes, 1-4 bit, interlaced)
by libpng through ``imagecodecs``. Both release the GIL, as OpenCV does, and both report damaged
data (a CRC mismatch, a damaged compressed stream) as an exception: OpenCV's libpng prints its own
``libpng error: ...`` lines on stderr before it gives up, which needed a walk over every chunk's
CRC in Python before each decode to keep them off the terminal (and still let damaged data with
valid CRCs through). Colour comes in RGB order. Other formats go through OpenCV.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import imagecodecs
import numpy as np

from directfusion.camera import image_size_problem
from directfusion.errors import ImageError
from directfusion.io import png
from directfusion.io.atomic import atomic_write_bytes

__all__ = ["read_image_bytes", "image_size", "read_color", "read_gray", "read_depth", "encode_png", "write_png", "write_color", "write_depth"]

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
    elif data[:2] == b"\xff\xd8":
        if b"\xff\xd9" not in data[-64:]:
            raise ImageError(f"truncated JPEG ({len(data)} bytes, no end marker)", p)
    return data


_JPEG_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # frame headers (not DHT, JPG, DAC)


def image_size(data: bytes, path: str | Path | None = None) -> tuple[int, int]:
    """``(width, height)`` from the header of a PNG, JPEG, BMP, TIFF or PNM image, without decoding it.

    A decoder allocates what the header claims before it finds the data missing: a 1 MB PNG that
    says 20000x20000 costs gigabytes and seconds. So the size is read first and checked, and a
    format whose header cannot be read here is refused (OpenCV would decode more formats than
    these five, each with its own header).
    """
    def bad(what: str) -> ImageError:
        return ImageError(f"not a readable image: {what}", path)

    n = len(data)
    if data.startswith(_PNG_SIG):
        if n < 24 or data[12:16] != b"IHDR":
            raise bad("corrupt PNG (no IHDR header chunk first)")
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 4 <= n:
            if data[i] != 0xFF:
                raise bad(f"corrupt JPEG (no marker at byte {i})")
            kind = data[i + 1]
            if kind == 0xFF:  # fill byte
                i += 1
                continue
            if kind in (0x01, *range(0xD0, 0xD8)):  # markers without a length
                i += 2
                continue
            if kind in (0xD9, 0xDA):  # end of image, start of scan: no frame header before the data
                break
            length = int.from_bytes(data[i + 2:i + 4], "big")
            if kind in _JPEG_SOF:
                if i + 9 > n:
                    break
                return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
            i += 2 + length
        raise bad("corrupt JPEG (no frame header)")
    if data[:2] == b"BM":
        if n < 26:
            raise bad("truncated BMP header")
        return abs(int.from_bytes(data[18:22], "little", signed=True)), abs(int.from_bytes(data[22:26], "little", signed=True))
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        order = "little" if data[:2] == b"II" else "big"
        ifd = int.from_bytes(data[4:8], order)
        if ifd + 2 > n:
            raise bad("corrupt TIFF (the first directory lies past the end of the file)")
        size: dict[int, int] = {}
        count = int.from_bytes(data[ifd:ifd + 2], order)
        for k in range(count):
            e = ifd + 2 + 12 * k
            if e + 12 > n:
                break
            tag, typ = int.from_bytes(data[e:e + 2], order), int.from_bytes(data[e + 2:e + 4], order)
            if tag in (256, 257):
                size[tag] = int.from_bytes(data[e + 8:e + 10], order) if typ == 3 else int.from_bytes(data[e + 8:e + 12], order)
        if 256 not in size or 257 not in size:
            raise bad("corrupt TIFF (no image width and length in its first directory)")
        return size[256], size[257]
    if data[:1] == b"P" and data[1:2] in b"123456":
        fields: list[bytes] = []
        for line in data[2:4096].split(b"\n"):
            fields += line.split(b"#", 1)[0].split()
            if len(fields) >= 2:
                break
        try:
            return int(fields[0]), int(fields[1])
        except (IndexError, ValueError):
            raise bad("corrupt PNM header (no width and height)") from None
    raise bad("unsupported format (directfusion reads PNG, JPEG, BMP, TIFF and PNM images)")


def _decode(path: Path, shape: tuple[int, int] | None = None, what: str = "") -> np.ndarray:
    """Decode ``path`` as stored (bit depth and channels unchanged, colour in **RGB(A)** order) once
    its header's size is known to be ``shape`` (``(H, W)``, when given) and within
    :func:`~directfusion.camera.image_size_problem`'s bounds: nothing is allocated for a size that
    would be refused anyway."""
    data = read_image_bytes(path)
    width, height = image_size(data, path)
    if shape is not None and (height, width) != tuple(shape):
        raise ImageError(f"{what} image is {width}x{height}, expected {shape[1]}x{shape[0]} (camera size in the rig)", path)
    too_large = image_size_problem(width, height)
    if too_large:
        raise ImageError(f"image header says {too_large}", path)
    if data.startswith(_PNG_SIG):
        try:
            img = png.decode(data) if png.decodes(data) else imagecodecs.png_decode(data)
        except png.PngDataError as e:
            raise ImageError(f"not a readable image: corrupt PNG ({e})", path) from None
        except (imagecodecs.PngError, UnicodeDecodeError):
            # libpng refused the data (a CRC mismatch, damaged compressed data). Its message is not
            # quoted: imagecodecs reads it after libpng left the function that formatted it, so it
            # may be garbled, or not even decode as text (the UnicodeDecodeError).
            raise ImageError("not a readable image: corrupt PNG (a checksum or the compressed data is damaged)",
                             path) from None
        if img.ndim == 3 and img.shape[2] == 2:  # grey + alpha, as OpenCV expands it
            img = np.dstack([img[..., 0], img[..., 0], img[..., 0], img[..., 1]])
    else:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ImageError("not a readable image (corrupt or unsupported format)", path)
        if img.ndim == 3 and img.shape[2] in (3, 4):
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    if img.shape[:2] != (height, width):  # the size checks above were made on the header's word
        raise ImageError(f"not a readable image: the header says {width}x{height}, the data decode to "
                         f"{img.shape[1]}x{img.shape[0]}", path)
    return img


def read_color(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """An 8-bit colour image as ``(H, W, 3)`` uint8 **RGB**; grey images are replicated to 3 channels.

    ``shape`` ``(H, W)``, when given, is checked.
    """
    p = Path(path)
    img = _decode(p, shape, "colour")
    if img.dtype != np.uint8:
        raise ImageError(
            f"is a {img.dtype.itemsize * 8}-bit image, expected 8-bit colour (colour and depth swapped?)", p
        )
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2RGB)
    elif img.shape[2] != 3:
        raise ImageError(f"has {img.shape[2]} channels, expected 1, 3 or 4", p)
    return img


def read_gray(path: str | Path) -> np.ndarray:
    """An 8-bit image as ``(H, W)`` uint8 grey (calibration images: IR or colour)."""
    p = Path(path)
    img = _decode(p)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageError(f"unsupported pixel type {img.dtype}", p)
    if img.ndim == 3:
        code = cv2.COLOR_RGBA2GRAY if img.shape[2] == 4 else cv2.COLOR_RGB2GRAY
        img = cv2.cvtColor(img, code)
    return img


def read_depth(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A 16-bit depth PNG as ``(H, W)`` uint16 raw units."""
    p = Path(path)
    img = _decode(p, shape, "depth")
    if img.dtype != np.uint16:
        raise ImageError(
            f"is an {img.dtype.itemsize * 8}-bit image, expected 16-bit depth (colour and depth swapped?)", p
        )
    if img.ndim != 2:
        raise ImageError(f"has {img.shape[2]} channels, expected single-channel 16-bit depth", p)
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
