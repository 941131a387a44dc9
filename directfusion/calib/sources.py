"""Where a camera's calibration images come from, and how images of different cameras pair up.

A camera source is

* a folder: every image file in it (png, jpg, jpeg, bmp, tif, tiff, pgm, ppm); the pairing key
  of an image is its file stem (``left/view03.png`` pairs with ``rgb/view03.png``);
* a glob pattern (``data/left*.jpg``): the key is the text the wildcards matched
  (``left03.jpg`` -> ``03``, pairing with ``right03.jpg`` of ``data/right*.jpg``), as mrcal does;
* an explicit list of image paths (Python API): key = file stem.

Images in different cameras with the same key were taken at the same moment.
"""

from __future__ import annotations

import fnmatch
import glob
import re
from pathlib import Path
from typing import Mapping, Sequence

from directfusion.calib.detect import ImageRef
from directfusion.errors import InputError

__all__ = ["IMAGE_SUFFIXES", "collect_images", "parse_camera_option"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*$")


def parse_camera_option(text: str) -> tuple[str, str]:
    """``NAME=SOURCE`` -> ``(name, source)``; names are identifiers (``left``, ``rgb``, ``cam_2``)."""
    if "=" not in text:
        raise InputError(f"--camera {text!r}: expected NAME=FOLDER (e.g. left=calib/left)")
    name, src = text.split("=", 1)
    name = name.strip()
    if not _NAME.match(name):
        raise InputError(f"--camera {text!r}: camera name {name!r} must be a letter followed by letters, digits, _ or -")
    if not src.strip():
        raise InputError(f"--camera {text!r}: no folder given")
    return name, src.strip()


def _glob_key(pattern_name: str, file_name: str) -> str:
    """The part of ``file_name`` matched by the wildcards of ``pattern_name`` (joined by ``_``)."""
    rx = "".join(
        "(.*)" if part == "*" else "(.)" if part == "?" else f"({fnmatch.translate(part)[4:-3]})" if part.startswith("[") else re.escape(part)
        for part in re.split(r"(\*|\?|\[[^\]]*\])", pattern_name)
        if part
    )
    m = re.fullmatch(rx, file_name)
    if not m or not m.groups():
        return Path(file_name).stem
    key = "_".join(g for g in m.groups() if g)
    return Path(key).stem if "." in key else key


def _from_source(camera: str, source: str | Path | Sequence[str | Path]) -> list[ImageRef]:
    if isinstance(source, (list, tuple)):
        paths = [Path(p) for p in source]
        if not paths:
            raise InputError(f"camera {camera}: the image list is empty")
        return [ImageRef(camera, p.stem, p) for p in paths]
    s = str(source)
    p = Path(s).expanduser()
    if any(ch in s for ch in "*?["):
        matches = sorted(Path(m) for m in glob.glob(str(p)) if Path(m).suffix.lower() in IMAGE_SUFFIXES)
        if not matches:
            raise InputError(f"camera {camera}: the pattern matches no image files", s)
        return [ImageRef(camera, _glob_key(p.name, m.name), m) for m in matches]
    if not p.exists():
        raise InputError(f"camera {camera}: folder not found", p)
    if p.is_file():
        raise InputError(f"camera {camera}: expected a folder of images (or a glob such as 'dir/left*.png'), got a file", p)
    files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        others = [f for f in p.iterdir() if not f.name.startswith(".")]
        what = "is empty" if not others else f"holds no image files ({', '.join(IMAGE_SUFFIXES)})"
        raise InputError(f"camera {camera}: folder {what}", p)
    return [ImageRef(camera, f.stem, f) for f in files]


def collect_images(cameras: Mapping[str, str | Path | Sequence[str | Path]]) -> dict[str, list[ImageRef]]:
    """Images per camera, in the order given; duplicate keys within a camera are an error."""
    if not cameras:
        raise InputError("no cameras given (use --camera NAME=FOLDER, the first one is the reference)")
    out: dict[str, list[ImageRef]] = {}
    for cam, src in cameras.items():
        refs = _from_source(cam, src)
        seen: dict[str, Path] = {}
        for r in refs:
            if r.key in seen:
                raise InputError(
                    f"camera {cam}: two images share the pairing key {r.key!r} ({seen[r.key].name}, {r.path.name})", r.path.parent
                )
            seen[r.key] = r.path
        out[cam] = refs
    return out
