"""Exposure times of a frame-rate camera from its jittery timestamps (an online frame clock).

A camera such as the Kinect of the TUM RGB-D benchmark exposes its images on a free-running
crystal clock, but the timestamps a driver writes are taken when the image reaches the host: the
regular exposure clock plus a transport delay that varies from frame to frame. In TUM fr1/rpy
the colour timestamps follow a line of slope 33.32 ms with residuals of +-3.8 ms (a repeating
32 / 32 / 36 ms pattern of intervals), the depth timestamps another line of slope 33.37 ms, so
that the real depth - colour offset drifts from 0.5 to 10 ms over the 200 frames while the raw
differences jump between 0 and 13.6 ms from one frame to the next. At 60 deg/s, 4 ms are 0.24 deg.

:class:`FrameClock` recovers the exposure clock from the timestamps alone: every frame gets an
integer frame number (``round`` of its distance to the last frame in periods, so dropped frames
are counted), and a least-squares line ``t = a + b n`` over a sliding window of recent frames
gives the regular time of each frame. The line is fitted to the timestamps themselves, so it has
no free offset: on average the regular times equal the timestamps (a constant latency common to
all frames cannot be seen in the timestamps and is not modelled). Causal: a frame's regular time
uses only that frame and earlier ones. A stream whose timestamps do not follow a line (variable
frame rate, pauses, a reset of the clock) falls back to the timestamps as they are until the line
holds again.

The tracker (:class:`directfusion.slam.tracker.Tracker`) estimates each pose at the colour
image's regular time and reports it at the frame's timestamp through the tracked velocity,
``T(t_stamp) = T(t_exp) exp((t_stamp - t_exp) v)``; the depth image's regular time says where the
geometric term's depth was taken.
"""

from __future__ import annotations

import math
from collections import deque

__all__ = ["FrameClock"]


class FrameClock:
    """Online estimate of the regular exposure clock of one image stream.

    Args:
        window: number of recent frames the line is fitted to (follows slow drift between the
            camera's and the host's clocks).
        min_frames: frames needed before the line replaces the timestamps.
        max_jitter: a timestamp farther than this many periods from the line restarts the clock
            (a jump of the timestamps); a fit whose RMS residual exceeds half of it is not used
            (the stream has no regular clock).
        max_gap: a gap longer than this (seconds) between two timestamps restarts the clock (a
            pause: frame numbers across it are not reliable).

    Call it with each frame's timestamp, in order; it returns the frame's regular time (seconds).
    """

    def __init__(self, window: int = 300, min_frames: int = 8, max_jitter: float = 0.3, max_gap: float = 1.0):
        if window < 3 or min_frames < 3 or not 0.0 < max_jitter < 0.5 or not max_gap > 0:
            raise ValueError("FrameClock: need window >= 3, min_frames >= 3, 0 < max_jitter < 0.5 and max_gap > 0")
        self.window, self.min_frames, self.max_jitter = int(window), int(min_frames), float(max_jitter)
        self.max_gap = float(max_gap)
        self.restarts = 0  # how often the line was abandoned (pauses, jumps)
        self.reset()

    def reset(self) -> None:
        """Forget the clock (the next timestamp starts a new one)."""
        self._t0: float | None = None  # origin of the fit (seconds), for numerical range
        self._obs: deque[tuple[int, float]] = deque()
        self._sums = [0.0, 0.0, 0.0, 0.0, 0.0]  # n, t, n^2, n t, t^2
        self._n_last = 0
        self._t_last = -math.inf
        self.period: float | None = None  # seconds per frame, once the line holds

    # -- the line -----------------------------------------------------------------------------
    def _add(self, n: int, t: float, sign: float = 1.0) -> None:
        s = self._sums
        s[0] += sign * n
        s[1] += sign * t
        s[2] += sign * n * n
        s[3] += sign * n * t
        s[4] += sign * t * t

    def _fit(self) -> tuple[float, float, float] | None:
        """``(a, b, rms)`` of ``t = a + b n`` over the window, or None."""
        m = len(self._obs)
        if m < 2:
            return None
        sn, st, snn, snt, stt = self._sums
        den = m * snn - sn * sn
        if den <= 0:
            return None
        b = (m * snt - sn * st) / den
        a = (st - b * sn) / m
        sse = stt - a * st - b * snt  # sum of squared residuals of the least-squares line
        return a, b, math.sqrt(max(sse, 0.0) / m)

    # -- per frame ----------------------------------------------------------------------------
    def __call__(self, timestamp: float) -> float:
        t_abs = float(timestamp)
        if not math.isfinite(t_abs):
            return t_abs
        if self._t0 is None or not 0.0 < t_abs - self._t_last <= self.max_gap:
            self.restarts += self._t0 is not None
            self.reset_to(t_abs)
            return t_abs
        t = t_abs - self._t0
        fit = self._fit()
        if fit is not None and fit[1] > 0:
            a, b, _ = fit
            n = max(self._n_last + 1, int(round((t - a) / b)))
            # a young line knows its period less well: accept up to half a period there
            tol = self.max_jitter if len(self._obs) >= self.min_frames else 0.45
            if abs(t - (a + b * n)) > tol * b:
                self.restarts += 1
                self.reset_to(t_abs)
                return t_abs
        else:
            n = self._n_last + 1
        self._obs.append((n, t))
        self._add(n, t)
        while len(self._obs) > self.window:
            self._add(*self._obs.popleft(), sign=-1.0)
        self._n_last, self._t_last = n, t_abs
        fit = self._fit()
        if fit is None or len(self._obs) < self.min_frames:
            return t_abs
        a, b, rms = fit
        if b <= 0 or rms > 0.5 * self.max_jitter * b:
            return t_abs
        self.period = b
        return self._t0 + a + b * n

    def reset_to(self, timestamp: float) -> None:
        """Start a new clock at this timestamp (frame number 0)."""
        self.reset()
        self._t0 = float(timestamp)
        self._obs.append((0, 0.0))
        self._t_last = float(timestamp)
