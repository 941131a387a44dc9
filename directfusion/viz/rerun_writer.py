"""The process that writes a Rerun recording for :class:`~directfusion.viz.rerun_viewer.RerunViewer`.

    python -P rerun_writer.py NAME [FILE.rrd]     (without a file: to a live viewer it spawns)

The messages come on stdin, pickled tuples ``(kind, *args)`` one after the other, from the
process that started this one (its own child: the pickles are trusted); ``("end",)`` finishes
the recording (exit code 0). Stdin closed without it means the run was given up: the recording
is dropped (the file removed) and the exit code is 1. An error is one line on stderr, exit code 2.

Why a process of its own: importing the SDK (its Python layer, and pandas, which pyarrow loads at
the first conversion to Arrow) and every ``log`` call run Python code that holds the GIL; in the
pipeline's process that code took the GIL from the tracking and mapping threads. Here it runs
beside the pipeline, on a core of its own when one is free, and the pipeline's side only
resamples and encodes the images (OpenCV, which releases the GIL) and writes bytes to a pipe.
A reader thread takes the messages in while the SDK is still being imported, so the pipeline
is not held up at the start either (up to ``INBOX`` messages; beyond them the pipe fills and the
viewer's own limit of frames waiting applies).

Two costs of that import are left out, this process being the SDK's alone: pyarrow imports
pandas at its first conversion only to ask whether an input is a pandas object (a large share of
the import's CPU time); everything logged here is a numpy array or bytes, so pandas is declared absent
in this process (:class:`_NoPandas`), and pyarrow takes that as it takes pandas not being
installed. And the interpreter's teardown of the SDK's modules at exit: the recording is
flushed and closed by then, so the process ends at once (``os._exit``).

This module imports only the standard library, numpy and rerun, so a process running it loads
nothing else (it is run by path, not as ``-m directfusion...``, which would import the package).
"""

from __future__ import annotations

import importlib.abc
import os
import pickle
import queue
import signal
import sys
import threading
from typing import Any, BinaryIO

# unpickling an array imports numpy: imported here, before the reader thread starts, so that the
# reader and the SDK's import (which imports numpy too) do not import it at once (a deadlock)
import numpy  # noqa: F401

__all__ = ["main", "INBOX"]

#: messages read ahead of the writer (frames are ~0.2 MB, maps up to ~3 MB)
INBOX = 64

_KEYFRAME_COLOR = (255, 160, 0)
_LOOP_COLOR = (255, 0, 255)
_PATH_COLOR = (0, 200, 255)
_EOF = ("eof",)


class _NoPandas(importlib.abc.MetaPathFinder):
    """An import finder for which pandas does not exist (installed first on ``sys.meta_path``)."""

    def find_spec(self, name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ImportError("pandas is not used by the Rerun writer process")
        return None


def _read(stream: BinaryIO, inbox: queue.Queue) -> None:
    """Unpickle messages from ``stream`` into ``inbox`` until the stream ends."""
    try:
        while True:
            inbox.put(pickle.load(stream))
    except EOFError:
        pass
    except Exception as e:  # noqa: BLE001 - a broken stream ends the recording like a lost parent
        inbox.put(("error", f"unreadable message: {e}"))
    inbox.put(_EOF)


class _Writer:
    """Logs each message kind to the recording (entities: :mod:`directfusion.viz.rerun_viewer`)."""

    def __init__(self, rr: Any, rec: Any):
        self.rr, self.rec = rr, rec

    def _time(self, index: int, seconds: float | None) -> None:
        self.rec.set_time("frame", sequence=int(index))
        if seconds is not None:
            self.rec.set_time("time", duration=float(seconds))

    def camera(self, K, width: int, height: int) -> None:
        rr = self.rr
        self.rec.log("world/camera/image", rr.Pinhole(image_from_camera=K, resolution=[width, height],
                                                       camera_xyz=rr.ViewCoordinates.RDF), static=True)

    def frame(self, index: int, seconds: float | None, T, jpeg: bytes | None, depth, meter: float) -> None:
        rr, rec = self.rr, self.rec
        self._time(index, seconds)
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        if jpeg is not None:
            rec.log("world/camera/image/color", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
        if depth is not None:
            rec.log("world/camera/image/depth", rr.DepthImage(depth, meter=meter))

    def path(self, index: int, seconds: float | None, path, keyframes) -> None:
        rr = self.rr
        self._time(index, seconds)
        if len(path) >= 2:
            self.rec.log("world/path", rr.LineStrips3D([path], colors=[_PATH_COLOR], radii=[0.002]))
        if keyframes is not None and len(keyframes):
            self.rec.log("world/keyframes", rr.Points3D(keyframes, colors=[_KEYFRAME_COLOR], radii=[0.01]))

    def loops(self, index: int, seconds: float | None, segments) -> None:
        self._time(index, seconds)
        self.rec.log("world/loops", self.rr.LineStrips3D(segments, colors=[_LOOP_COLOR], radii=[0.005]))

    def map(self, index: int, seconds: float | None, positions, colors, radii) -> None:
        self._time(index, seconds)
        self.rec.log("world/map", self.rr.Points3D(positions, colors=colors, radii=radii))


def main(argv: list[str] | None = None) -> int:
    name, *file = argv if argv is not None else sys.argv[1:]
    target = file[0] if file else None
    # the viewer's process decides when this one ends (it closes stdin or kills it): Ctrl-C in
    # the terminal, which reaches both, must not cut the recording short by itself
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.meta_path.insert(0, _NoPandas())
    inbox: queue.Queue = queue.Queue(INBOX)
    threading.Thread(target=_read, args=(sys.stdin.buffer, inbox), name="rerun-reader", daemon=True).start()
    rec = None
    ended = False
    try:
        # rerun-sdk is heavy (a Rust extension, its Python layer, pyarrow, pandas): imported in
        # this process, which exists to use it, while the reader thread takes the messages in
        import rerun as rr

        rec = rr.RecordingStream("directfusion")
        rec.set_log_time_enabled(False)  # the frame timeline only: the recording does not depend on
        rec.set_log_tick_enabled(False)  # how fast the machine was
        if target is None:
            rec.spawn(connect=True)
        else:
            rec.save(target)
        rec.send_recording_name(name)
        rec.log("world", rr.ViewCoordinates.RDF, static=True)
        writer = _Writer(rr, rec)
        while True:
            msg = inbox.get()
            if msg[0] == "end":
                rec.flush()
                ended = True
                break
            if msg is _EOF:
                break
            if msg[0] == "error":
                raise OSError(msg[1])
            getattr(writer, msg[0])(*msg[1:])
    except Exception as e:  # noqa: BLE001 - one line for the viewer's process, which reports it
        print(f"{type(e).__name__}: {e}", file=sys.stderr, flush=True)
        return 2
    finally:
        if rec is not None:
            rec.disconnect()
        if not ended and target is not None:
            try:
                os.unlink(target)
            except OSError:
                pass
    return 0 if ended else 1


if __name__ == "__main__":
    code = main()
    sys.stderr.flush()
    os._exit(code)  # no teardown of the SDK's modules: the recording is complete or removed
