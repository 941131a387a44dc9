"""Frame decoding of a TUM RGB-D folder: ours (what ``reconstruct``'s reader runs) against OpenCV.

    .venv/bin/python bench/decode.py [--data ../shared/data] [--frames 200] [--repeats 3]

Ours: ``TumCapture.frame`` (:mod:`directfusion.io.images`: the file read, its checks, the PNG
inflated by libdeflate and unfiltered by a kernel, :mod:`directfusion.io.png`, colour in RGB order). Anchor: what the anchor of
``bench/reconstruct.py`` reads, ``cv2.imread`` of the colour PNG (BGR) and
``cv2.imread(IMREAD_UNCHANGED)`` of the depth PNG, with OpenCV's libpng. One thread each
(``cv2.setNumThreads(1)``, as the tracker runs), CPU by ``time.process_time``, the two
alternated within each repeat so that both see the same load; the medians are reported. Every
frame's arrays are compared: ours must equal OpenCV's pixels (colour channels reversed).
The LAST line is one JSON object ``{"ours_ms", "anchor_ms", "ratio", ...}`` (per frame, colour + depth).
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from directfusion.io.tum import TumCapture  # noqa: E402
from directfusion.rig import load_rig  # noqa: E402

from fr1_rpy import arguments, data_dir  # noqa: E402
from results import emit  # noqa: E402


def ours(cap: TumCapture, n: int) -> tuple[float, list]:
    t = time.process_time()
    frames = [cap.frame(i) for i in range(n)]
    return (time.process_time() - t) / n * 1e3, frames


def anchor(cap: TumCapture, n: int) -> tuple[float, list]:
    t = time.process_time()
    out = []
    for i in range(n):
        c, d = cap.files(i)
        out.append((cv2.imread(str(c)), cv2.imread(str(d), cv2.IMREAD_UNCHANGED)))
    return (time.process_time() - t) / n * 1e3, out


def main() -> None:
    ap = arguments(__doc__, 200)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    cv2.setNumThreads(1)
    root = data_dir(a.data) / "tum_fr1_rpy"
    cap = TumCapture(root, load_rig("tum-fr1"))
    n = min(a.frames, len(cap))
    mine, theirs = [], []
    identical = True
    for _ in range(a.repeats):
        ms, frames = ours(cap, n)
        mine.append(ms)
        ms, ref = anchor(cap, n)
        theirs.append(ms)
        identical &= all(np.array_equal(f.color, c[..., ::-1]) and np.array_equal(f.depth, d)
                         for f, (c, d) in zip(frames, ref))
        del frames, ref
    o, r = statistics.median(mine), statistics.median(theirs)
    print(f"{n} frames of {root}, {a.repeats} repeats: ours {o:.2f} ms/frame CPU "
          f"({', '.join(f'{x:.2f}' for x in mine)}), OpenCV cv2.imread {r:.2f} "
          f"({', '.join(f'{x:.2f}' for x in theirs)}); same arrays: {identical}")
    emit("decode", {"ours_ms": round(o, 3), "anchor_ms": round(r, 3), "ratio": round(o / r, 3), "frames": n,
                    "identical": identical})


if __name__ == "__main__":
    main()
