"""The threads of ``reconstruct`` and how they hand work to each other.

Every hand-over is a :class:`Channel` (a bounded FIFO with one producer and one consumer) or a
:class:`Progress` (a count that only grows, which another thread can wait for); nobody polls,
and nobody reads another thread's private state. A thread owns what it created until it puts it
into a channel; from then on the consumer owns it.

* :class:`FrameReader` decodes the capture's frames ahead into its channel (PNG decoding,
  :mod:`directfusion.io.png`, releases the GIL, as OpenCV's does for other formats), or, with
  ``realtime``, plays them at the capture's clock into a one-frame slot where the newest frame
  replaces one not yet taken (a live camera's behaviour);
* :class:`Worker` runs one step per item of its channel (local mapping, loop closing, the dense
  map) and counts the items it has finished in :attr:`Worker.done`.

A failure in any thread is kept (``error``) and stops the run through the ``on_error`` callback,
which aborts every channel: waiting producers and consumers wake up at once.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any, Callable

import numpy as np

from directfusion.errors import DirectFusionError
from directfusion.frame import Capture, Frame

log = logging.getLogger(__name__)

__all__ = ["END", "Channel", "Progress", "Worker", "FrameReader", "REALTIME_MAX_WAIT_S"]

#: what :meth:`Channel.get` returns once the channel is closed and empty, or aborted
END = object()

#: the longest ``--realtime`` waits for one frame, in seconds (see :meth:`FrameReader._play`)
REALTIME_MAX_WAIT_S = 1.0


class Channel:
    """A bounded FIFO between two threads.

    ``put`` blocks while the channel is full (or returns False at once with ``block=False``);
    ``get`` blocks until an item comes and returns :data:`END` once the channel is closed and
    drained; ``close`` says nothing more will come; ``abort`` drops what is queued and wakes
    everyone (``put`` then returns False, ``get`` returns :data:`END`).
    """

    def __init__(self, maxsize: int):
        if maxsize < 1:
            raise ValueError("Channel: maxsize must be at least 1")
        self.maxsize = int(maxsize)
        self._items: deque = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._aborted = False

    def put(self, item: Any, block: bool = True) -> bool:
        with self._cond:
            while len(self._items) >= self.maxsize and not (self._closed or self._aborted):
                if not block:
                    return False
                self._cond.wait()
            if self._closed or self._aborted:
                return False
            self._items.append(item)
            self._cond.notify_all()
            return True

    def put_latest(self, item: Any) -> Any:
        """Queue ``item``, replacing the oldest unconsumed item when the channel is full; returns
        the replaced item (dropped), else None."""
        with self._cond:
            if self._closed or self._aborted:
                return None
            old = self._items.popleft() if len(self._items) >= self.maxsize else None
            self._items.append(item)
            self._cond.notify_all()
            return old

    def get(self) -> Any:
        with self._cond:
            while not self._items and not (self._closed or self._aborted):
                self._cond.wait()
            if self._aborted or not self._items:
                return END
            item = self._items.popleft()
            self._cond.notify_all()
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def abort(self) -> None:
        with self._cond:
            self._aborted = True
            self._items.clear()
            self._cond.notify_all()


class Progress:
    """A count that only grows (items finished, frames tracked), waited for by other threads.

    :meth:`finish` says it will grow no further: every wait returns at once from then on.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.value = 0
        self.finished = False

    def advance(self, n: int = 1) -> None:
        with self._cond:
            self.value += n
            self._cond.notify_all()

    def wait_for(self, k: int) -> int:
        """Block until the count reaches ``k`` or it is finished; returns the count."""
        with self._cond:
            while self.value < k and not self.finished:
                self._cond.wait()
            return self.value

    def finish(self) -> None:
        with self._cond:
            self.finished = True
            self._cond.notify_all()


class Worker(threading.Thread):
    """A thread running ``step(item)`` for each item put into it, in order, until :meth:`finish`.

    Keeps its CPU time (``cpu_s``), the wall time spent in ``step`` (``busy_s``) and the first
    exception (``error``; ``on_error`` is called with it, then the worker ends). :attr:`done`
    counts the items finished or dropped, in queue order.
    """

    def __init__(self, name: str, step: Callable[[Any], None], maxsize: int, on_error: Callable[[BaseException], None]):
        super().__init__(name=name, daemon=True)
        self.channel = Channel(maxsize)
        self.step = step
        self.on_error = on_error
        self.error: BaseException | None = None
        self.cpu_s = 0.0
        self.busy_s = 0.0
        self.items = 0
        self.done = Progress()

    def run(self) -> None:
        try:
            while True:
                item = self.channel.get()
                if item is END:
                    break
                t0 = time.perf_counter()
                self.step(item)
                self.busy_s += time.perf_counter() - t0
                self.items += 1
                self.done.advance()
        except BaseException as e:  # noqa: BLE001 - handed to the pipeline
            self.error = e
            self.on_error(e)
        finally:
            self.cpu_s = time.thread_time()
            self.done.finish()  # nothing more will come: nobody may wait on this worker

    def submit(self, item: Any, block: bool = True) -> bool:
        """Queue ``item``; False when it was dropped (``block=False`` and full, or the run stops).
        A dropped item counts as done, so that nobody waits for it."""
        if self.channel.put(item, block=block):
            return True
        self.done.advance()
        return False

    def finish(self) -> None:
        """Let the worker handle what is queued, then end; waits for it."""
        self.channel.close()
        if self.is_alive():
            self.join()

    def abort(self) -> None:
        """Drop what is queued and end as soon as the current step returns."""
        self.channel.abort()
        self.done.finish()


class FrameReader(threading.Thread):
    """Reads the capture's first ``count`` frames into :attr:`channel` (module docstring).

    ``on_bad_frame``: ``skip`` reports an unreadable frame in :attr:`skipped` and goes on,
    ``error`` stops the run with it. With ``realtime`` the frames come at the capture's clock
    (times ``speed``); the frames the consumer had no time for are listed in :attr:`dropped`.
    """

    def __init__(self, capture: Capture, count: int, *, realtime: bool, speed: float, queue_size: int,
                 on_bad_frame: str):
        super().__init__(name="reader", daemon=True)
        self.capture, self.count = capture, int(count)
        self.realtime, self.speed, self.on_bad_frame = realtime, float(speed), on_bad_frame
        self.channel = Channel(1 if realtime else queue_size)
        self.error: BaseException | None = None
        self.skipped: list[tuple[int, str]] = []
        self.dropped: list[int] = []
        self.decode_ms: list[float] = []
        self.cpu_s = 0.0
        self._halt = threading.Event()
        self._t0 = 0.0

    def get(self) -> Frame | Any:
        """The next frame, or :data:`END` after the last one (or once the run stops)."""
        return self.channel.get()

    def stop(self) -> None:
        """Stop reading and drop what is queued (the run ends early)."""
        self._halt.set()
        self.channel.abort()

    def run(self) -> None:
        try:
            n, cap = self.count, self.capture
            ts = cap.timestamps()[:n] if n else np.zeros(0)
            self._t0 = time.perf_counter()
            frames = self._random_access(ts) if cap.random_access else self._sequential(ts)
            for frame, due in frames:
                if self.realtime:
                    self._play(frame, due)
                elif not self.channel.put(frame):
                    break
        except BaseException as e:  # noqa: BLE001 - handed to the tracking thread
            self.error = e
        finally:
            self.cpu_s = time.thread_time()
            self.channel.close()

    def _random_access(self, ts: np.ndarray):
        for i in range(self.count):
            if self._halt.is_set():
                return
            if self.realtime and i + 1 < self.count and self._elapsed() * self.speed > ts[i + 1] - ts[0]:
                self.dropped.append(i)  # the camera already delivered the next frame: never read
                continue
            t = time.perf_counter()
            try:
                frame = self.capture.frame(i)
            except DirectFusionError as e:
                if self.on_bad_frame == "error":
                    raise
                self.skipped.append((i, str(e)))
                log.info("frame %d skipped: %s", i, e)
                continue
            self.decode_ms.append((time.perf_counter() - t) * 1e3)
            yield frame, float(ts[i] - ts[0])

    def _sequential(self, ts: np.ndarray):
        it = iter(self.capture)
        for _ in range(self.count):
            if self._halt.is_set():
                return
            t = time.perf_counter()
            try:
                frame = next(it)
            except StopIteration:
                return
            self.decode_ms.append((time.perf_counter() - t) * 1e3)
            yield frame, float(frame.timestamp - ts[0])

    def _elapsed(self) -> float:
        return time.perf_counter() - self._t0

    def _play(self, frame: Frame, due: float) -> None:
        """Deliver ``frame`` at its time on the capture's clock; the newest frame wins."""
        wait = due / self.speed - self._elapsed()
        if wait > REALTIME_MAX_WAIT_S:
            # a gap in the capture's clock (a paused recording, a wrong stamp unit): wait no longer
            # than this, as a camera that resumes, and move the playback clock on by the rest so the
            # frames after the gap are not all late
            self._t0 -= wait - REALTIME_MAX_WAIT_S
            wait = REALTIME_MAX_WAIT_S
        if wait > 0 and self._halt.wait(wait):
            return
        old = self.channel.put_latest(frame)
        if old is not None:
            self.dropped.append(old.index)
