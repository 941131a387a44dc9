"""Cost of resuming ``align`` on a complete 200-frame output: file facts first vs decoding every frame.

    .venv/bin/python bench/align_resume.py [--reps 5] [--frames 200]

The input is TUM fr1/rpy (shared data, ``tum_fr1_rpy``) as an image folder of links to its
first ``--frames`` colour/depth pairs, registered with the ``d415-paper`` rig (any rig with a
separate depth camera does; the figures are about reading, not registering). It is aligned once;
the output is copied, and the copy's ``.align-sources`` rewritten in the format of earlier runs
(``index content-hash``, no file facts), which makes a resume decode every kept frame twice (its
output to check it, its input to hash it), as every resume did before the facts were recorded.
Each repetition then times :func:`directfusion.align.batch.start_align` (what a resume does before
registering anything) on both folders, alternately, so that load from other processes hits both:

* ``ours``: the folder with file facts (size, mtime, ctime, inode): nothing is decoded;
* ``anchor``: the copy without them: every frame is decoded and hashed (the earlier behaviour).

Both must keep every frame (checked). Medians of wall and CPU time; the last line is one JSON
object ``{"ours_ms", "anchor_ms", "ratio", ...}`` (CPU ms of the whole resume check).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from results import emit  # bench/results.py: RESULTS.md and the JSON line

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("DIRECTFUSION_NO_PROGRESS", "1")

from directfusion.align import AlignConfig, align_capture  # noqa: E402
from directfusion.align.batch import SOURCES, start_align  # noqa: E402
from directfusion.io import open_capture  # noqa: E402
from directfusion.rig import load_rig  # noqa: E402


def _image_folder(src: Path, dst: Path, frames: int) -> Path:
    """``color/NNNNNN.png`` and ``depth/NNNNNN.png`` links to the first ``frames`` pairs of rgb.txt / depth.txt."""
    def listed(name: str) -> list[str]:
        return [ln.split()[1] for ln in (src / name).read_text().splitlines() if ln.strip() and not ln.startswith("#")]

    (dst / "color").mkdir(parents=True)
    (dst / "depth").mkdir()
    for i, (c, d) in enumerate(list(zip(listed("rgb.txt"), listed("depth.txt")))[:frames]):
        os.symlink(src / c, dst / "color" / f"{i:06d}.png")
        os.symlink(src / d, dst / "depth" / f"{i:06d}.png")
    return dst


def _timed(capture_path: Path, out: Path, rig, cfg: AlignConfig) -> tuple[float, float, int]:
    with open_capture(capture_path, rig=rig) as cap:
        w0, c0 = time.perf_counter(), time.process_time()
        job = start_align(cap, out, rig, cfg)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return wall * 1e3, cpu * 1e3, job.reused


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--frames", type=int, default=200)
    args = ap.parse_args()
    data = Path(os.environ.get("DIRECTFUSION_DATA", ROOT.parent / "shared" / "data")).expanduser()
    src = data / "tum_fr1_rpy"
    if not (src / "rgb.txt").is_file():
        sys.exit(f"{src}: TUM fr1/rpy not found (set DIRECTFUSION_DATA)")
    rig = load_rig("d415-paper")
    cfg = AlignConfig()
    with tempfile.TemporaryDirectory(prefix="bench-align-resume-") as tmp:
        tmp = Path(tmp)
        imgs = _image_folder(src, tmp / "fr1_rpy", args.frames)
        facts, legacy = tmp / "with-facts", tmp / "without-facts"
        with open_capture(imgs, rig=rig) as cap:
            t0 = time.perf_counter()
            align_capture(cap, facts, rig=rig, config=cfg)
            first_s = time.perf_counter() - t0
        shutil.copytree(facts, legacy)
        lines = (legacy / SOURCES).read_text().splitlines()
        (legacy / SOURCES).write_text("".join(f"{ln.split()[0]} {ln.split()[1]}\n" for ln in lines if not ln.startswith("#")))
        ours, anchor = [], []
        for _ in range(args.reps):
            for folder, into in ((facts, ours), (legacy, anchor)):
                wall, cpu, kept = _timed(imgs, folder, rig, cfg)
                if kept != args.frames:
                    sys.exit(f"{folder}: the resume kept {kept} of {args.frames} frames")
                into.append((wall, cpu))
    med = {name: (statistics.median(w for w, _ in xs), statistics.median(c for _, c in xs)) for name, xs in
           (("ours", ours), ("anchor", anchor))}
    print(f"first align of {args.frames} frames: {first_s:.1f} s wall")
    for name, (w, c) in med.items():
        print(f"resume check, {name:6s}: {w:8.1f} ms wall, {c:8.1f} ms CPU (median of {args.reps})")
    emit("align_resume", {"ours_ms": round(med["ours"][1], 1), "anchor_ms": round(med["anchor"][1], 1),
                          "ratio": round(med["ours"][1] / med["anchor"][1], 4),
                          "ours_wall_ms": round(med["ours"][0], 1), "anchor_wall_ms": round(med["anchor"][0], 1),
                          "frames": args.frames, "reps": args.reps, "first_align_s": round(first_s, 1),
                          "what": "CPU ms of start_align on a complete output: file facts vs decoding every kept frame"})


if __name__ == "__main__":
    main()
