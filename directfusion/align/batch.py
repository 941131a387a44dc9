"""Batch registration of a whole capture into a directfusion capture folder (``directfusion align``).

``align_capture`` reads every frame of a capture, registers its depth to the colour camera
(:class:`~directfusion.align.register.DepthRegistrar`) and writes a capture folder through
:class:`~directfusion.io.capture_folder.CaptureWriter`: colour frames unchanged, registered depth
as 16-bit PNG in the same depth scale, the rig ``rig.registered_to_color()``, timestamps kept.

Resumability: the output folder is claimed under the output-folder rule
(:class:`~directfusion.io.atomic.OutputFolder`, fingerprint of everything that determines the
output: source path, frame count and timestamps, registration settings, rig); ``config.yaml`` is
written first and ``capture.yaml`` last. Each registered frame's input signature goes to
``.align-sources`` (:class:`FrameSource`): a hash of its decoded images and timestamps, and the
size, mtime, ctime and inode of the files it was read from and of the two it was written to. A rerun
with the same arguments keeps every frame whose two images exist and decode at the right size
(writes are atomic, so such a frame is complete) and whose input still has the recorded content
(a frame changed under the same name is registered again), and redoes the rest; the encoder is
deterministic, so the result is byte-identical to an uninterrupted run. Decoding every kept
frame twice (its input to hash it, its output to check it) made a resume cost as much CPU as
reading the whole capture, so the file facts are compared first and only a frame whose files
differ in one of them is decoded: a rewrite (new inode), an edit in place (new mtime and ctime)
and ``touch``/``utime`` (new ctime) all differ. What the cheap check cannot see is a change of
content that keeps size, mtime, ctime and inode: that takes resetting the clock or writing the
disk beneath the file system (CONVENTIONS.md, "Batch output"). A rerun with different arguments is refused unless
``force``; ``force`` replaces the whole earlier output (no frame of it is left). Ctrl-C stops at
a frame boundary, keeps what is complete and says how to resume.

Bad frames (unreadable, truncated, wrong size in the middle of a capture) are skipped and listed
(summary, log, ``capture.yaml`` metadata ``skipped_frames``) with ``on_bad_frame="skip"``, or stop
the run with a one-line error with ``"error"``. Output frames are renumbered 0..N-1 in
frames.txt; image files keep the input frame number.

Parallelism: a process pool over frames (``fork`` when no other thread runs, else ``spawn``). Random-access captures that can be pickled
are read by the workers themselves; sequential readers (RealSense playback) are read by the main
process, which hands the decoded frames to the workers.

A run is three steps that need not happen in one process: :func:`start_align` (checks, output
folder, ``config.yaml``, which frames are left: an :class:`AlignJob`), :func:`process_frames`
(registers and writes frames; any process that sees the capture and the output folder) and
:func:`finish_align` (``frames.txt``, ``capture.yaml``). ``align_capture`` runs them here;
:mod:`directfusion.cli.cluster` runs them as tasks on a Dask cluster.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import hashlib
import logging
import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence

import numpy as np
import yaml

from directfusion.align.register import AlignError, DepthRegistrar, RegisterConfig, check_rig
from directfusion.config import option, to_plain, validated
from directfusion.errors import DirectFusionError, Interrupted
from directfusion.frame import Capture, Frame
from directfusion.io import open_capture
from directfusion.io.atomic import OutputFolder, atomic_write_bytes, atomic_write_text
from directfusion.io.capture_folder import CaptureWriter
from directfusion.io.images import read_image_bytes, write_color, write_depth
from directfusion.io.runconfig import write_config
from directfusion.rig import Rig, resolve_rig

__all__ = ["AlignConfig", "AlignJob", "AlignSummary", "align_capture", "default_workers", "ON_BAD_FRAME",
           "finish_align", "process_frames", "start_align", "FrameSource", "file_facts"]

log = logging.getLogger(__name__)

SOURCES = ".align-sources"  # per-frame input signatures (FrameSource): what a resume compares
ON_BAD_FRAME = ("skip", "error")
ProgressFn = Callable[..., None]


def default_workers() -> int:
    """One worker per core available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


@dataclass
@validated
class AlignConfig:
    """Configuration of ``directfusion align`` (written to ``config.yaml``)."""

    register: RegisterConfig = field(default_factory=RegisterConfig)
    workers: int = option(0, ge=0)  # 0: one process per core (one process for fewer than 64 frames to do)
    on_bad_frame: str = option("skip", choices=ON_BAD_FRAME)
    force: bool = False


@dataclass
class AlignSummary:
    """What ``align_capture`` did."""

    out_dir: Path
    source: str
    method: str
    frames_in: int
    frames_out: int
    written: int
    reused: int
    skipped: list[tuple[int, str]]
    workers: int
    seconds: float
    valid_share: float  # mean share of colour pixels with registered depth, over frames written now

    @property
    def fps(self) -> float:
        done = self.written
        return done / self.seconds if self.seconds > 0 and done else 0.0

    def rows(self) -> list[tuple[str, Any]]:
        return [
            ("output", str(self.out_dir)),
            ("source", self.source),
            ("method", self.method),
            ("input frames", self.frames_in),
            ("output frames", self.frames_out),
            ("registered now", self.written),
            ("kept from an earlier run", self.reused),
            ("skipped (bad input)", len(self.skipped)),
            ("workers", self.workers),
            ("time (s)", round(self.seconds, 2)),
            ("frames/s", round(self.fps, 2)),
            ("depth coverage of colour pixels", f"{100 * self.valid_share:.1f}%" if self.written else "-"),
        ]


# -- the per-frame job (runs in workers or inline) -------------------------------------------------
_W: dict[str, Any] = {}


def _init_worker(state: bytes) -> None:
    """Process-pool initializer: unpickle the capture (if workers read it) and build the registrar."""
    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    torch.set_num_threads(1)
    st = pickle.loads(state)
    _W.clear()
    _W.update(st)
    reg_cfg = RegisterConfig(**{**st["register"].__dict__, "threads": 1})  # one process per core already
    _W["registrar"] = DepthRegistrar(st["rig"], reg_cfg)


def _rgb8_png_source(capture: Capture | None, index: int) -> Path | None:
    """The input file of frame ``index``'s colour image when it is already an 8-bit RGB PNG.

    Colour passes through ``align`` unchanged, so such a file is copied byte for byte instead of
    being encoded again (PNG encoding is most of a frame's cost). Only directfusion capture
    folders are recognised; the frame has been decoded (validated) before.
    """
    recs = getattr(capture, "records", None) if capture is not None else None
    if recs is None or index >= len(recs) or not hasattr(recs[index], "color"):
        return None
    p = Path(capture.path) / recs[index].color
    if p.suffix.lower() != ".png":
        return None
    try:
        with open(p, "rb") as f:
            head = f.read(26)
    except OSError:
        return None
    # PNG signature, IHDR first; byte 24 = bit depth, byte 25 = colour type (2 = RGB)
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR" or head[24] != 8 or head[25] != 2:
        return None
    return p


def _process(st: dict[str, Any], index: int, frame: Frame | None) -> tuple[int, str, Any]:
    """Register and write one frame with the worker state ``st`` (capture, registrar, output).
    Returns ``(index, "ok", (ts, dts, valid, FrameSource))`` or ``(index, "bad", reason)``."""
    facts = None
    try:
        if frame is None:
            # the files' facts before decoding: a change during the read then shows at the next resume
            facts = file_facts(st["capture"].frame_files(index))
            frame = st["capture"].frame(index)
        depth = st["registrar"](frame.depth)
    except DirectFusionError as e:
        return index, "bad", str(e)
    color = frame.color
    if color.shape[:2] != st["color_shape"]:
        return index, "bad", (f"frame {index}: colour is {color.shape[1]}x{color.shape[0]}, the rig's colour camera is "
                              f"{st['color_shape'][1]}x{st['color_shape'][0]}")
    out = Path(st["out"])
    c, d = CaptureWriter.relpaths(index)
    src = _rgb8_png_source(st.get("capture"), index)
    if src is not None:
        try:
            data = read_image_bytes(src)
        except DirectFusionError as e:
            return index, "bad", str(e)
        atomic_write_bytes(out / c, data)
    else:
        write_color(out / c, color)
    write_depth(out / d, depth)
    valid = float(np.count_nonzero(depth)) / depth.size
    source = FrameSource(frame_signature(frame), facts, float(frame.timestamp), frame.depth_timestamp)
    return index, "ok", (float(frame.timestamp), frame.depth_timestamp, valid, source)


def _process_batch(indices: list[int]) -> list[tuple[int, str, Any]]:
    return [_process(_W, i, None) for i in indices]


def _process_frame(index: int, frame: Frame) -> tuple[int, str, Any]:
    return _process(_W, index, frame)


def process_frames(job: "AlignJob", capture: Capture, indices: list[int], lo: int = 0, hi: int | None = None,
                   registrar: DepthRegistrar | None = None) -> list[tuple[int, str, Any]]:
    """Register and write the frames ``indices`` of ``job`` (the capture opened by the caller).

    Random-access captures: one result per index, ``(index, "ok", (ts, dts, valid, FrameSource))`` or
    ``(index, "bad", reason)``. Sequential readers are played from the start to frame ``hi``
    (default: the end); every frame of ``[lo, hi)`` gets a result, those not in ``indices`` (kept
    from an earlier run) ``(index, "kept", (ts, dts))`` unless their input changed since (then they
    are registered again). Rerunning it rewrites the same bytes.
    """
    st = job.worker_state(capture, registrar)
    if capture.random_access:
        return [_process(st, i, None) for i in indices]
    hi = job.frames if hi is None else hi
    wanted = set(indices)
    results: list[tuple[int, str, Any]] = []
    times: dict[int, tuple[float, float | None]] = {}
    skipped: dict[int, str] = {}
    keep_going = AlignConfig(register=job.config.register, on_bad_frame="skip")
    for i, f in _iter_frames(capture, wanted, skipped, times, job.recorded, keep_going, lambda **_: None, stop=hi):
        results.append(_process(st, i, f))
    results += [(i, "kept", times[i]) for i in range(lo, hi) if i in times]
    results += [(i, "bad", skipped[i]) for i in range(lo, hi) if i in skipped]
    return sorted(results)


# -- helpers ------------------------------------------------------------------------------------
def _fingerprint(doc: dict[str, Any]) -> str:
    return hashlib.sha256(yaml.safe_dump(doc, sort_keys=True).encode()).hexdigest()[:16]


def frame_signature(frame: Frame) -> str:
    """A hash of what a frame's registration depends on in the input: both images and the timestamps."""
    h = hashlib.blake2b(digest_size=12)
    h.update(np.array([frame.timestamp, np.nan if frame.depth_timestamp is None else frame.depth_timestamp],
                      dtype="<f8").tobytes())
    for img in (frame.color, frame.depth):
        h.update(repr((img.dtype.str, img.shape)).encode())
        h.update(np.ascontiguousarray(img).tobytes())
    return h.hexdigest()


class FrameSource(NamedTuple):
    """What ``.align-sources`` records of a registered frame (one line: ``index content inputs
    timestamp depth_timestamp outputs``, ``-`` for none).

    ``content`` is :func:`frame_signature` (the truth a resume goes by); ``inputs`` and ``outputs``
    are :func:`file_facts` of the files the frame was read from (None where the reader cannot say,
    e.g. a recording) and of its two output images; the timestamps are the frame's, so a frame
    whose files are unchanged is kept without decoding it.
    """

    content: str
    inputs: str | None
    timestamp: float
    depth_timestamp: float | None
    outputs: str | None = None


def file_facts(paths: Sequence[str | Path] | None) -> str | None:
    """A hash of the name, size, mtime, ctime, inode and device of each file (symlinks followed), or None
    when there are no paths or one cannot be read. Any write changes one of them: a rewrite through
    a new file the inode, an edit in place mtime and ctime, restoring mtime (``utime``) the ctime."""
    if not paths:
        return None
    h = hashlib.blake2b(digest_size=12)
    for p in paths:
        try:
            st = os.stat(p)
        except OSError:
            return None
        h.update(os.fsencode(str(p)))
        h.update(np.array([st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, st.st_dev], dtype="<i8").tobytes())
    return h.hexdigest()


def _opt(text: str) -> str | None:
    return None if text == "-" else text


def _read_sources(out: Path) -> dict[int, FrameSource]:
    """The frames ``.align-sources`` recorded (:class:`FrameSource`; a line of an older run, ``index
    content``, has no file facts and is checked by content; anything else is ignored)."""
    try:
        text = (out / SOURCES).read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError):
        return {}
    rec: dict[int, FrameSource] = {}
    for line in text.splitlines():
        parts = line.split()
        if not parts or not parts[0].isdigit():
            continue
        if len(parts) == 2:
            rec[int(parts[0])] = FrameSource(parts[1], None, float("nan"), None)
        elif len(parts) == 6:
            try:
                ts, dts = float(parts[3]), _opt(parts[4])
                rec[int(parts[0])] = FrameSource(parts[1], _opt(parts[2]), ts, None if dts is None else float(dts),
                                                 _opt(parts[5]))
            except ValueError:
                continue
    return rec


def _write_sources(out: Path, sources: dict[int, FrameSource]) -> None:
    """Write ``.align-sources``, with the file facts of each frame's output images as they are now."""
    lines = []
    for i, s in sorted(sources.items()):
        outputs = file_facts([out / rel for rel in CaptureWriter.relpaths(i)])
        dts = "-" if s.depth_timestamp is None else repr(float(s.depth_timestamp))
        lines.append(f"{i} {s.content} {s.inputs or '-'} {float(s.timestamp)!r} {dts} {outputs or '-'}\n")
    atomic_write_text(out / SOURCES, "# frame content-hash input-file-facts timestamp depth-timestamp output-file-facts "
                      "(align's resume: blake2b of the decoded images and timestamps; size, mtime, ctime, inode)\n"
                      + "".join(lines))


def _preflight(capture: Capture, registrar: DepthRegistrar, rig: Rig) -> None:
    """Decode the first readable frame (of the first three) and check its sizes against the rig."""
    errors = []
    for i in range(min(3, len(capture))):
        try:
            f = capture.frame(i) if capture.random_access else next(iter(capture))
        except DirectFusionError as e:
            errors.append(str(e))
            if not capture.random_access:
                break
            continue
        if f.depth.shape != rig.depth.shape:
            raise AlignError(f"depth images are {f.depth.shape[1]}x{f.depth.shape[0]} but the rig's depth camera "
                             f"{rig.depth_camera!r} is {rig.depth.width}x{rig.depth.height}", capture.path)
        if f.color.shape[:2] != rig.color.shape:
            raise AlignError(f"colour images are {f.color.shape[1]}x{f.color.shape[0]} but the rig's colour camera "
                             f"{rig.color_camera!r} is {rig.color.width}x{rig.color.height}", capture.path)
        return
    if errors:
        raise AlignError(f"cannot read the first frames: {errors[0]}", capture.path)


def _pool_context():
    """``fork`` when this process runs no other Python thread (workers start in milliseconds and
    never start OpenMP work: torch runs on one thread there), else ``spawn`` (each worker imports
    directfusion afresh, a few seconds)."""
    if sys.platform.startswith("linux") and threading.active_count() == 1:
        return mp.get_context("fork")
    return mp.get_context("spawn")


def _picklable(obj: Any) -> bytes | None:
    try:
        data = pickle.dumps(obj)
        pickle.loads(data)
        return data
    except Exception:  # noqa: BLE001 - anything unpicklable (devices, locks) means "read in main"
        return None


# -- the batch ----------------------------------------------------------------------------------
def align_capture(
    capture: Capture | str | Path,
    out_dir: str | Path,
    rig: Rig | str | Path | None = None,
    method: str | None = None,
    workers: int | None = None,
    force: bool | None = None,
    on_bad_frame: str | None = None,
    progress: ProgressFn | None = None,
    config: AlignConfig | None = None,
) -> AlignSummary:
    """Register every frame of ``capture`` to its colour camera and write a capture folder to ``out_dir``.

    ``capture``: a :class:`Capture` or a path (``open_capture``). ``rig`` (preset, rig file or
    :class:`Rig`) replaces the capture's own calibration. Keyword arguments override ``config``.
    ``progress(done, total, **fields)`` is called after each frame. Returns an :class:`AlignSummary`.
    """
    cfg = config or AlignConfig()
    reg_cfg = RegisterConfig(**{**cfg.register.__dict__, **({"method": method} if method is not None else {})})
    cfg = AlignConfig(
        register=reg_cfg,
        workers=cfg.workers if workers is None else workers,
        on_bad_frame=cfg.on_bad_frame if on_bad_frame is None else on_bad_frame,
        force=cfg.force if force is None else force,
    )
    rig_obj = resolve_rig(rig)
    owns_capture = not isinstance(capture, Capture)
    if owns_capture:
        capture = open_capture(capture, rig=rig_obj)
    try:
        return _align(capture, Path(out_dir), rig_obj or capture.rig, cfg, progress)
    finally:
        if owns_capture:
            capture.close()


@dataclass
class AlignJob:
    """One capture's run after :func:`start_align`: the output folder is prepared, ``config.yaml``
    written, and ``todo`` lists the frames left (the others are complete from an earlier run).
    Picklable, so that other processes can do the frames and finish the run."""

    source: str
    out: Path
    rig: Rig
    config: AlignConfig
    frames: int
    todo: list[int]
    kept_times: dict[int, tuple[float, float | None]]  # random-access captures; sequential ones learn them by playing
    random_access: bool
    writer_name: str
    writer_metadata: dict[str, Any]
    started: float  # time.time() when the run began
    folder: OutputFolder | None = None  # the claimed output folder (the marker is finished with the run)
    recorded: dict[int, FrameSource] = field(default_factory=dict)  # input signatures of the frames kept so far

    @property
    def reused(self) -> int:
        return self.frames - len(self.todo)

    def worker_state(self, capture: Capture | None, registrar: DepthRegistrar | None = None) -> dict[str, Any]:
        """What :func:`_process` needs: the capture (random access), the registrar, the output."""
        return {"rig": self.rig, "register": self.config.register, "out": str(self.out), "color_shape": self.rig.color.shape,
                "capture": capture if capture is not None and capture.random_access else None,
                "registrar": registrar or DepthRegistrar(self.rig, self.config.register)}

    def writer(self) -> CaptureWriter:
        """The output's writer. Opening it marks the folder unfinished (idempotent while it is)."""
        return CaptureWriter(self.out, self.rig.registered_to_color(), name=self.writer_name, source=self.source,
                             metadata=self.writer_metadata)


def start_align(capture: Capture, out: Path, rig: Rig, cfg: AlignConfig) -> AlignJob:
    """Check the capture, claim ``out`` (the output-folder rule; another run's folder is refused
    unless ``cfg.force``, which replaces it), write ``config.yaml`` and find the frames left to do:
    those not complete in the folder or whose input changed since they were registered."""
    t_start = time.time()
    src = str(capture.path)
    check_rig(rig, src)
    registrar = DepthRegistrar(rig, cfg.register)
    n = len(capture)
    if n == 0:
        raise AlignError("capture has no frames", capture.path)
    fingerprint = _fingerprint({
        "source": os.path.abspath(src),
        "frames": n,
        "timestamps": hashlib.sha256(np.ascontiguousarray(capture.timestamps(), dtype="<f8").tobytes()).hexdigest()[:16],
        "register": to_plain(cfg.register),
        "rig": rig.to_dict(),
    })
    _preflight(capture, registrar, rig)  # before anything is created
    folder = OutputFolder.claim(out, "align", inputs=[capture.path], fingerprint=fingerprint, resume=True,
                                force=cfg.force)
    with folder:  # a failure before the frames (disk full) leaves no folder it created
        return _start(capture, folder, rig, cfg, registrar, n, fingerprint, t_start)


def _start(capture: Capture, folder: OutputFolder, rig: Rig, cfg: AlignConfig, registrar: DepthRegistrar, n: int,
           fingerprint: str, t_start: float) -> AlignJob:
    """:func:`start_align` once the folder is claimed: the config, the writer, the frames to do."""
    src = str(capture.path)
    out = folder.path
    recorded = _read_sources(out) if folder.resumed else {}
    out_rig = rig.registered_to_color()
    folder.begin()
    write_config(out, "align", cfg, arguments={"source": src, "rig": rig.name, "fingerprint": fingerprint})
    meta = {
        "aligned_by": "directfusion align",
        "method": cfg.register.method,
        "splat": registrar.splat,
        "exact_z": cfg.register.exact_z if cfg.register.method == "w-matrix" else None,
        "input_frames": n,
        "input_rig": rig.name,
        "input_depth_camera": rig.depth_camera,
    }
    writer = CaptureWriter(out, out_rig, inputs=[capture.path], name=getattr(capture, "metadata", {}).get("name") or out.name,
                           source=src, metadata=meta)

    # an output whose files are as they were written is complete; any other is decoded to tell
    recorded = {i: s for i, s in recorded.items() if i < n and (
        (s.outputs is not None and file_facts([out / rel for rel in CaptureWriter.relpaths(i)]) == s.outputs)
        or writer.has_frame(i, verify=True))}
    kept: dict[int, tuple[float, float | None]] = {}
    if capture.random_access:  # the input of a kept frame is checked now; sequential readers check it while playing
        for i in sorted(recorded):
            s = recorded[i]
            if s.inputs is not None and file_facts(capture.frame_files(i)) == s.inputs:
                kept[i] = (s.timestamp, s.depth_timestamp)  # the files it was read from are unchanged
                continue
            try:
                facts = file_facts(capture.frame_files(i))
                f = capture.frame(i)
            except DirectFusionError:
                f = None
            if f is not None and frame_signature(f) == s.content:
                kept[i] = (float(f.timestamp), f.depth_timestamp)
                # same content (copied, touched, or recorded by an older run): the facts as they are now
                recorded[i] = FrameSource(s.content, facts, float(f.timestamp), f.depth_timestamp)
            else:  # changed (or now unreadable) under the same name: register it again
                del recorded[i]
    todo = [i for i in range(n) if i not in recorded]
    return AlignJob(source=src, out=out, rig=rig, config=cfg, frames=n, todo=todo, kept_times=kept,
                    random_access=capture.random_access, writer_name=writer.name, writer_metadata=meta, started=t_start,
                    folder=folder, recorded=recorded)


def finish_align(job: AlignJob, times: dict[int, tuple[float, float | None]], skipped: dict[int, str],
                 valid: list[float], workers: int, writer: CaptureWriter | None = None,
                 signatures: dict[int, FrameSource] | None = None) -> AlignSummary:
    """Write ``frames.txt`` and ``capture.yaml`` of the frames in ``times`` (in input order).

    ``times`` holds every good frame's ``(timestamp, depth_timestamp)``, ``skipped`` the bad ones'
    reasons, ``valid`` the depth coverage of the frames written now. Without ``writer`` the
    folder is opened afresh, which removes the temporaries of a process killed while writing a
    frame (another process may have redone that frame). ``signatures`` are the input signatures
    of the frames registered now (``.align-sources`` with those of the kept frames; a frame without
    one is registered again by a resume); the marker then records the complete output.
    """
    writer = writer or job.writer()
    n = job.frames
    good = [i for i in range(n) if i in times]
    if not good:
        raise AlignError(f"no frame could be read ({len(skipped)} bad); nothing written", job.source)
    for i in skipped:  # an earlier run's images of a frame that is bad now: not part of this output
        for rel in CaptureWriter.relpaths(i):
            (job.out / rel).unlink(missing_ok=True)
    kept = set(good)
    _write_sources(job.out, {i: sig for i, sig in {**job.recorded, **(signatures or {})}.items() if i in kept})
    writer.metadata["skipped_frames"] = [{"index": i, "reason": skipped[i]} for i in sorted(skipped)]
    writer.finish([(k, times[i][0], times[i][1], i) for k, i in enumerate(good)])
    if job.folder is not None:
        job.folder.finish()
    return AlignSummary(
        out_dir=job.out, source=job.source, method=job.config.register.method, frames_in=n, frames_out=len(good),
        written=len(valid), reused=job.reused, skipped=sorted(skipped.items()), workers=workers,
        seconds=time.time() - job.started, valid_share=float(np.mean(valid)) if valid else 0.0,
    )


def _align(capture: Capture, out: Path, rig: Rig, cfg: AlignConfig, progress: ProgressFn | None) -> AlignSummary:
    job = start_align(capture, out, rig, cfg)
    with job.folder:  # a run that fails or is stopped before any frame leaves no folder it created
        return _run(job, capture, rig, cfg, progress)


def _run(job: AlignJob, capture: Capture, rig: Rig, cfg: AlignConfig, progress: ProgressFn | None) -> AlignSummary:
    out = job.out
    writer = job.writer()
    n, todo = job.frames, job.todo
    todo_set = set(todo)
    registrar = DepthRegistrar(rig, cfg.register)
    times: dict[int, tuple[float, float | None]] = dict(job.kept_times)
    skipped: dict[int, str] = {}
    done = 0

    def report(**fields: Any) -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, n, **fields)

    for _ in job.kept_times:
        report(state="kept")

    if cfg.workers:
        nworkers = cfg.workers
    else:  # automatic: one per core, but a process pool only pays for itself past a few dozen frames
        nworkers = max(1, min(default_workers(), len(todo) // 32))
    nworkers = max(1, min(nworkers, len(todo))) if todo else 1
    valid: list[float] = []
    signatures: dict[int, FrameSource] = {}

    def handle(res: tuple[int, str, Any]) -> None:
        idx, status, payload = res
        if status == "ok":
            ts, dts, v, sig = payload
            times[idx] = (ts, dts)
            valid.append(v)
            signatures[idx] = sig
            report(state="ok")
        else:
            if cfg.on_bad_frame == "error":
                raise AlignError(f"frame {idx}: {payload} (run with on_bad_frame=skip to skip bad frames)", capture.path)
            log.warning("skipping frame %d: %s", idx, payload)
            skipped[idx] = payload
            report(state="skipped")

    try:
        _register_frames(job, capture, rig, cfg, nworkers, registrar, handle, skipped, times, report)
        return finish_align(job, times, skipped, valid, nworkers, writer, signatures)
    except BaseException as e:  # stopped (Ctrl-C) or failed (a bad frame with on_bad_frame=error, disk full)
        if not signatures and not job.recorded:  # nothing complete: leave the folder as it was found
            job.folder.discard()
            if isinstance(e, KeyboardInterrupt):
                raise Interrupted(f"align stopped before any frame was complete; nothing kept in {job.folder.display}") from None
            raise
        with contextlib.suppress(DirectFusionError):  # the first error is the one to report
            _write_sources(out, {**job.recorded, **signatures})  # what a resume may keep
        if isinstance(e, KeyboardInterrupt):
            raise Interrupted(f"align stopped; {len(job.recorded) + len(signatures)} of {n} frames are registered and "
                              f"kept in {job.folder.display}; rerun the same command to resume") from None
        raise


def _register_frames(job: AlignJob, capture: Capture, rig: Rig, cfg: AlignConfig, nworkers: int,
                     registrar: DepthRegistrar, handle: Callable[[tuple[int, str, Any]], None],
                     skipped: dict[int, str], times: dict[int, tuple[float, float | None]],
                     report: Callable[..., None]) -> None:
    """Register the frames ``job.todo`` inline or in a process pool; ``handle`` takes each result."""
    todo, todo_set = job.todo, set(job.todo)
    state = {"rig": rig, "register": cfg.register, "out": str(job.out), "color_shape": rig.color.shape}
    if todo:
        if nworkers == 1:
            st = job.worker_state(capture, registrar)
            if capture.random_access:
                for i in todo:
                    handle(_process(st, i, None))
            else:
                for i, f in _iter_frames(capture, todo_set, skipped, times, job.recorded, cfg, report):
                    handle(_process(st, i, f))
        else:
            cap_bytes = _picklable(capture) if capture.random_access else None
            if cap_bytes is not None:
                state["capture"] = capture
            payload = pickle.dumps(state)
            ctx = _pool_context()
            with cf.ProcessPoolExecutor(max_workers=nworkers, mp_context=ctx, initializer=_init_worker,
                                        initargs=(payload,)) as pool:
                try:
                    if cap_bytes is not None:
                        chunk = max(1, min(8, len(todo) // (4 * nworkers) or 1))
                        futs = [pool.submit(_process_batch, todo[k:k + chunk]) for k in range(0, len(todo), chunk)]
                        for fut in cf.as_completed(futs):
                            for res in fut.result():
                                handle(res)
                    else:
                        inflight: deque = deque()
                        for i, f in _iter_frames(capture, todo_set, skipped, times, job.recorded, cfg, report):
                            inflight.append(pool.submit(_process_frame, i, f))
                            while len(inflight) >= 2 * nworkers:
                                handle(inflight.popleft().result())
                        while inflight:
                            handle(inflight.popleft().result())
                except BaseException:
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
    elif not capture.random_access:  # nothing to register: play the recording for the kept frames' times
        for i, f in _iter_frames(capture, todo_set, skipped, times, job.recorded, cfg, report):
            handle(_process(job.worker_state(capture, registrar), i, f))  # a kept frame whose input changed


def _iter_frames(capture: Capture, wanted: set[int], skipped: dict[int, str],
                 times: dict[int, tuple[float, float | None]], recorded: dict[int, FrameSource], cfg: AlignConfig,
                 report: Callable[..., None], stop: int | None = None) -> Iterator[tuple[int, Frame]]:
    """Frames of a sequential reader with the indices in ``wanted``, up to ``stop`` (default: all);
    read errors become bad frames.

    A frame not wanted (kept from an earlier run) only has its timestamps recorded, unless its
    signature differs from the one ``recorded``: then it changed and is yielded to be registered again.
    """
    it = iter(capture)
    i = 0
    n = len(capture) if stop is None else min(stop, len(capture))
    while i < n:
        try:
            f = next(it)
        except StopIteration:
            break
        except DirectFusionError as e:
            if i in wanted or i in recorded:
                if cfg.on_bad_frame == "error":
                    raise AlignError(f"frame {i}: {e}", capture.path) from None
                log.warning("skipping frame %d: %s", i, e)
                skipped[i] = str(e)
                report(state="skipped")
            i += 1
            continue
        if i in wanted or (i in recorded and frame_signature(f) != recorded[i].content):
            yield i, f
        else:
            times[i] = (float(f.timestamp), f.depth_timestamp)
            report(state="kept")
        i += 1
    for j in range(i, n):
        if j in wanted and j not in skipped:
            skipped[j] = "the recording ended early"
            report(state="skipped")
