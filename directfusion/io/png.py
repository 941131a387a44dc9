"""PNG decoding for the layouts RGB-D captures are stored in: libdeflate inflates, a kernel unfilters.

A PNG frame is a zlib stream of filtered scanlines. libpng (through ``imagecodecs.png_decode``,
what :mod:`directfusion.io.images` used before) inflates it with zlib, which is most of its time on
a 640x480 frame; libdeflate inflates the same stream faster (``bench/decode.py`` measures it), being
handed the whole stream and the exact output size at once (both are known: the IDAT chunks are in
memory and the header gives the size). The scanlines are then unfiltered by one compiled pass
(:func:`unfilter`, all five PNG filters), and 16-bit samples turned from PNG's big-endian order.
Both steps release the GIL, as libpng does.

What is checked, as libpng checks it: the CRC of every critical chunk (IHDR, PLTE, IDAT, IEND;
ancillary chunks are not read), the zlib stream (libdeflate verifies the deflate data and its
Adler-32), the decoded size and each scanline's filter type.

:func:`decodes` says which PNGs this module reads: 8- and 16-bit grey, grey + alpha, RGB and RGBA,
not interlaced, what depth cameras and capture tools write. The others (palettes, 1-4 bit grey,
Adam7 interlacing) are left to libpng by the caller.
"""

from __future__ import annotations

import imagecodecs
import numpy as np

from directfusion.jit import kernel

__all__ = ["PngDataError", "decodes", "decode", "unfilter"]

#: samples per pixel of the colour types read here (grey, RGB, grey + alpha, RGBA)
_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}
_CRITICAL = (b"IHDR", b"PLTE", b"IDAT", b"IEND")


class PngDataError(ValueError):
    """The PNG's data are damaged (a CRC, the compressed stream, a filter type or the size)."""


def decodes(data: bytes) -> bool:
    """Whether :func:`decode` reads this PNG (its IHDR, at bytes 16-29, already checked present)."""
    depth, colour, interlace = data[24], data[25], data[28]
    return depth in (8, 16) and colour in _CHANNELS and interlace == 0


def decode(data: bytes) -> np.ndarray:
    """The image of a PNG that :func:`decodes`: ``(H, W)`` grey or ``(H, W, C)``, uint8 or uint16,
    channels in the file's order (RGB(A)). Raises :class:`PngDataError` for damaged data."""
    view = memoryview(data)
    width = int.from_bytes(view[16:20], "big")
    height = int.from_bytes(view[20:24], "big")
    depth, channels = data[24], _CHANNELS[data[25]]
    bpp = channels * depth // 8
    crc = imagecodecs.deflate_crc32
    parts = []
    i, n = 8, len(data)
    while i + 12 <= n:
        length = int.from_bytes(view[i:i + 4], "big")
        kind = bytes(view[i + 4:i + 8])
        end = i + 8 + length
        if end + 4 > n:
            raise PngDataError("a chunk runs past the end of the file")
        if kind in _CRITICAL and crc(view[i + 4:end]) != int.from_bytes(view[end:end + 4], "big"):
            raise PngDataError(f"the CRC of a {kind.decode()} chunk does not match")
        if kind == b"IDAT":
            parts.append(view[i + 8:end])
        elif kind == b"IEND":
            break
        i = end + 4
    stride = width * bpp
    size = height * (stride + 1)
    try:
        raw = imagecodecs.deflate_decode(b"".join(parts), out=size)
    except imagecodecs.DeflateError:
        raise PngDataError("the compressed data are damaged") from None
    if len(raw) != size:
        raise PngDataError(f"the data decode to {len(raw)} bytes, the header's size needs {size}")
    out = np.empty((height, stride), np.uint8)
    bad = unfilter(np.frombuffer(raw, np.uint8).reshape(height, stride + 1), bpp, out)
    if bad >= 0:
        raise PngDataError(f"scanline {bad} has an unknown filter type")
    shape = (height, width) if channels == 1 else (height, width, channels)
    if depth == 16:
        return out.view(">u2").astype(np.uint16).reshape(shape)
    return out.reshape(shape)


@kernel
def unfilter(rows, bpp, out):
    """Undo the PNG filters of ``rows`` ``(H, 1 + S)`` uint8 (each scanline's filter type, then
    its ``S`` bytes) into ``out`` ``(H, S)``; ``bpp`` bytes per pixel (the filters' left neighbour).
    Returns -1, or the first scanline with an unknown filter type."""
    h, s = out.shape
    for r in range(h):
        f = rows[r, 0]
        if f == 0:
            for k in range(s):
                out[r, k] = rows[r, 1 + k]
        elif f == 1:  # Sub: + left; the running sums kept in registers for the common layouts
            if bpp == 3:
                p0 = np.uint8(0)
                p1 = np.uint8(0)
                p2 = np.uint8(0)
                for k in range(0, s, 3):
                    p0 = np.uint8(p0 + rows[r, 1 + k])
                    p1 = np.uint8(p1 + rows[r, 2 + k])
                    p2 = np.uint8(p2 + rows[r, 3 + k])
                    out[r, k] = p0
                    out[r, k + 1] = p1
                    out[r, k + 2] = p2
            elif bpp == 2:
                p0 = np.uint8(0)
                p1 = np.uint8(0)
                for k in range(0, s, 2):
                    p0 = np.uint8(p0 + rows[r, 1 + k])
                    p1 = np.uint8(p1 + rows[r, 2 + k])
                    out[r, k] = p0
                    out[r, k + 1] = p1
            else:
                for k in range(min(bpp, s)):
                    out[r, k] = rows[r, 1 + k]
                for k in range(bpp, s):
                    out[r, k] = np.uint8(rows[r, 1 + k] + out[r, k - bpp])
        elif f == 2:  # Up: + above
            if r == 0:
                for k in range(s):
                    out[r, k] = rows[r, 1 + k]
            else:
                for k in range(s):
                    out[r, k] = np.uint8(rows[r, 1 + k] + out[r - 1, k])
        elif f == 3:  # Average: + floor((left + above) / 2)
            for k in range(s):
                left = np.int32(out[r, k - bpp]) if k >= bpp else np.int32(0)
                up = np.int32(out[r - 1, k]) if r > 0 else np.int32(0)
                out[r, k] = np.uint8((np.int32(rows[r, 1 + k]) + ((left + up) >> 1)) & 255)
        elif f == 4:  # Paeth: + whichever of left, above, upper-left is nearest left + above - upper-left
            for k in range(s):
                a = np.int32(out[r, k - bpp]) if k >= bpp else np.int32(0)
                b = np.int32(out[r - 1, k]) if r > 0 else np.int32(0)
                c = np.int32(out[r - 1, k - bpp]) if (r > 0 and k >= bpp) else np.int32(0)
                pa = abs(b - c)
                pb = abs(a - c)
                pc = abs(a + b - 2 * c)
                if pa <= pb and pa <= pc:
                    pred = a
                elif pb <= pc:
                    pred = b
                else:
                    pred = c
                out[r, k] = np.uint8((np.int32(rows[r, 1 + k]) + pred) & 255)
        else:
            return r
    return -1
