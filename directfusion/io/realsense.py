"""RealSense recordings (``.bag`` ROS1, ``.db3`` ROS2) played back through pyrealsense2.

:class:`RealSenseCapture` plays a recording without real-time pacing (every frame is delivered),
decodes one frame at a time and pairs colour with depth frames:

* **Calibration.** The factory intrinsics (model and coefficients), extrinsics and depth scale
  recorded in the file go into a :class:`~directfusion.rig.Rig` with cameras ``color`` and
  ``depth``, plus ``infrared`` / ``infrared2`` when those streams were recorded. Its reference is
  the **colour** camera, so ``rig.T_color_depth`` is *exactly* librealsense's
  ``depth_profile.get_extrinsics_to(color_profile)`` (float32 values, kept bit for bit: see
  ``geometry.KEEP_EXACT_TOL``), the transform ``rs.align`` uses; a depth-referenced rig would have
  to invert it, which changes float32 roundings. A ``rig`` given by the user replaces the factory
  calibration (its colour and depth cameras must have the recorded stream sizes).
* **Pairing.** A frame is a colour frame and a depth frame. Every colour frame is paired with the
  depth frame nearest in time, each depth frame used at most once, pairs taken greedily by
  increasing time difference (TUM's ``associate.py``, as :func:`directfusion.io.tum.associate`),
  less than ``max_diff`` seconds apart: by default one frame period of the slower stream (librealsense's
  syncer matches within half a period; a full period also pairs streams that are not hardware
  synchronised). Colour frames without a partner are skipped (counted in ``metadata``). Frames are
  keyed by the colour timestamp, so timestamps strictly increase and nothing is duplicated.
* **Laziness.** Opening the capture plays the file once without copying any pixel (an index of
  frame numbers and timestamps: ``len()`` and :meth:`timestamps` are exact); iterating plays it
  again and yields frames as their two halves arrive, holding a few frames at most. The capture is
  sequential-only (``random_access`` is False): iterate over it, as many times as needed.
* **Formats.** Colour RGB8/BGR8/RGBA8/BGRA8/YUYV becomes ``(H, W, 3)`` uint8 RGB (YUYV with
  librealsense's own decoder, ``rs.yuy_decoder``); depth Z16 stays ``(H, W)`` uint16 in units of
  ``rig.depth_scale`` metres. Timestamps are librealsense's frame timestamps in seconds.
* **Errors.** A missing file, a file that is not a recording, a truncated or corrupt recording (the
  file's own index, checked with :func:`stored_frame_counts`, holds more frames than playback
  delivers; for ``.db3`` also SQLite's ``quick_check``), a recording without a depth or colour stream raise :class:`~directfusion.errors.CaptureError` with
  one line naming the file; playback waits are bounded by ``timeout_s`` (never a hang). Playback
  sensors are always stopped and closed, also when iteration stops early.
"""

from __future__ import annotations

import heapq
import logging
import os
import queue
import sqlite3
import struct
import threading
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from directfusion.camera import Distortion, Intrinsics
from directfusion.errors import CaptureError, DependencyError, RigError
from directfusion.frame import Capture, Frame
from directfusion.geometry import make_T
from directfusion.io.tum import associate
from directfusion.rig import Rig

log = logging.getLogger(__name__)

__all__ = ["RealSenseCapture", "StreamInfo", "StreamFrame", "SUFFIXES", "stored_frame_counts"]

SUFFIXES = (".bag", ".db3")
COLOR_FORMATS = ("rgb8", "bgr8", "rgba8", "bgra8", "yuyv")
_DISTORTION = {
    "none": "none",
    "brown_conrady": "brown_conrady",
    "modified_brown_conrady": "modified_brown_conrady",
    "inverse_brown_conrady": "inverse_brown_conrady",
}
_QUEUE_FRAMES = 4  # decoded frames waiting between librealsense's thread and the reader


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as e:  # pragma: no cover - pyrealsense2 is a runtime dependency
        raise DependencyError(f"pyrealsense2 is needed to read RealSense recordings ({e})") from None
    return rs


def _enum_name(v: Any) -> str:
    """``format.rgb8`` / ``distortion.brown_conrady`` -> ``rgb8`` / ``brown_conrady``."""
    return str(v).split(".")[-1]


def _T_of(e) -> np.ndarray:
    """4x4 ``T_to_from`` of an ``rs.extrinsics`` (column-major rotation)."""
    R = np.array(e.rotation, dtype=np.float64).reshape(3, 3).T
    return make_T(R, np.array(e.translation, dtype=np.float64))


@dataclass(frozen=True)
class StreamInfo:
    """A recorded video stream: our camera name, librealsense's description and its intrinsics."""

    name: str  # color | depth | infrared | infrared2
    stream: str  # librealsense stream type: color, depth, infrared
    index: int
    format: str  # librealsense format: rgb8, z16, y8, ...
    fps: int
    width: int
    height: int
    intrinsics: Intrinsics


@dataclass
class StreamFrame:
    """One frame of one stream, in file order (:meth:`RealSenseCapture.stream_frames`)."""

    stream: str  # camera name: color | depth | infrared | infrared2
    frame_number: int
    timestamp: float  # seconds
    image: np.ndarray | None  # RGB uint8 (colour), uint16 (depth), uint8 (infrared); None if not decoded


class RealSenseCapture(Capture):
    """A RealSense ``.bag`` / ``.db3`` recording (see the module documentation).

    Args:
        path: the recording.
        rig: replaces the factory calibration; its colour and depth cameras must have the sizes
            of the recorded colour and depth streams.
        max_diff: largest colour-depth time difference of a frame, seconds; default one frame
            period of the slower of the two streams.
        timeout_s: longest wait for librealsense's playback thread before giving up.
        rgbd: False opens a recording without depth or without colour too (a board recording of
            the infrared and colour streams, for ``info`` and ``calibrate``): it then has no RGB-D
            frames (``len() == 0``) unless both streams are there, and its factory rig's depth
            camera is ``infrared`` (the D4xx's depth is computed in the left imager's frame) or,
            without infrared, ``color``. :meth:`stream_frames` reads any stream.
    """

    kind = "RealSense recording"

    def __init__(self, path: str | Path, rig: Rig | None = None, max_diff: float | None = None,
                 timeout_s: float = 10.0, rgbd: bool = True):
        self.path = Path(path)
        self.rgbd = bool(rgbd)
        self.timeout_s = float(timeout_s)
        self._players: weakref.WeakSet = weakref.WeakSet()  # iterations running, stopped by close()
        if not self.path.exists():
            raise CaptureError("recording not found", self.path)
        if self.path.is_dir():
            raise CaptureError("is a folder, expected a RealSense .bag/.db3 recording", self.path)
        if self.path.suffix.lower() not in SUFFIXES:
            raise CaptureError(f"unknown recording type {self.path.suffix!r}; expected .bag (ROS1) or .db3 (ROS2)", self.path)
        if self.path.stat().st_size == 0:
            raise CaptureError("empty file (0 bytes), not a RealSense recording", self.path)
        if not os.access(self.path, os.R_OK):  # librealsense would call it corrupt ("SQLite error (14)")
            raise CaptureError("not readable (permission denied)", self.path)
        rs = _rs()
        #: image messages per stream stored in the file (None when the file's index is unreadable)
        self.stored_frames = stored_frame_counts(self.path)
        ctx = rs.context()
        dev = self._load(ctx)
        try:
            self.device = self._device_info(dev)
            self.streams = self._stream_infos(dev)
            if not self.streams and not self.rgbd:
                raise CaptureError("recording has no video stream (recorded streams: none)", self.path)
            for need in ("depth", "color") if self.rgbd else ():
                if need not in self.streams:
                    have = ", ".join(f"{s.stream} {s.format}" for s in self.streams.values()) or "none"
                    what = "depth (Z16)" if need == "depth" else "colour"
                    raise CaptureError(f"recording has no {what} stream (recorded streams: {have})", self.path)
            self.depth_scale = self._depth_scale(dev)
            #: librealsense's own extrinsics ``T_b_a`` between every pair of streams ``(a, b)``
            self.factory_extrinsics = self._extrinsics()
        finally:
            del dev
        self.factory_rig = self._factory_rig()
        if rig is not None:
            self._check_user_rig(rig)
        self.rig = rig if rig is not None else self.factory_rig
        c, d = self.streams.get("color"), self.streams.get("depth")
        self.max_diff = float(max_diff) if max_diff is not None else 1.0 / max(1, min(s.fps for s in self.streams.values()))
        if c is not None and d is not None and max_diff is None:
            self.max_diff = 1.0 / max(1, min(c.fps, d.fps))
        self._build_index()
        self.metadata = {
            "name": self.path.stem,
            "device": self.device.get("name", ""),
            "serial": self.device.get("serial", ""),
            "firmware": self.device.get("firmware", ""),
            "streams": ", ".join(f"{s.name}: {s.stream} {s.format} {s.width}x{s.height}@{s.fps}" for s in self.streams.values()),
            **{f"recorded_{n}_frames": k for n, k in self._n_raw.items()},
            "calibration": "factory" if rig is None else "user rig",
        }
        if c is not None and d is not None:
            self.metadata["unpaired_color_frames"] = self._n_raw["color"] - len(self._pairs)
            self.metadata["pairing"] = f"colour with nearest depth, each used once, closer than {self.max_diff:.4g} s"

    # -- opening ---------------------------------------------------------------------------------
    def _load(self, ctx):
        try:
            return ctx.load_device(str(self.path))
        except RuntimeError as e:
            msg = " ".join(str(e).split())
            raise CaptureError(f"not a readable RealSense recording (truncated or corrupt?): {msg}", self.path) from None

    @staticmethod
    def _device_info(dev) -> dict[str, str]:
        rs = _rs()
        out = {}
        for key, info in (("name", rs.camera_info.name), ("serial", rs.camera_info.serial_number),
                          ("firmware", rs.camera_info.firmware_version)):
            try:
                if dev.supports(info):
                    out[key] = dev.get_info(info)
            except RuntimeError:
                pass
        return out

    def _stream_infos(self, dev) -> dict[str, StreamInfo]:
        rs = _rs()
        found: dict[str, StreamInfo] = {}
        self._profiles: dict[str, Any] = {}
        self._sensor_of: dict[str, int] = {}
        for si, sensor in enumerate(dev.query_sensors()):
            for p in sensor.get_stream_profiles():
                if not p.is_video_stream_profile():
                    continue
                st = p.stream_type()
                fmt = _enum_name(p.format())
                if st == rs.stream.depth and fmt == "z16":
                    name = "depth"
                elif st == rs.stream.color:
                    name = "color"
                elif st == rs.stream.infrared:
                    name = "infrared2" if p.stream_index() == 2 else "infrared"
                else:
                    continue
                if name in found:
                    log.warning("%s: more than one %s stream recorded; using the first", self.path, name)
                    continue
                vp = p.as_video_stream_profile()
                if name == "color" and fmt not in COLOR_FORMATS:
                    raise CaptureError(f"colour stream format {fmt} is not supported (expected one of {', '.join(COLOR_FORMATS)})", self.path)
                intr = self._intrinsics(name, vp)
                found[name] = StreamInfo(name, _enum_name(st), p.stream_index(), fmt, int(p.fps()),
                                         vp.width(), vp.height(), intr)
                self._profiles[name] = p
                self._sensor_of[name] = si
        order = ("color", "depth", "infrared", "infrared2")
        return {k: found[k] for k in order if k in found}

    def _intrinsics(self, name: str, vp) -> Intrinsics:
        try:
            i = vp.get_intrinsics()
        except RuntimeError as e:
            raise CaptureError(f"{name} stream has no intrinsics: {e}", self.path) from None
        model = _enum_name(i.model)
        if model not in _DISTORTION:
            raise CaptureError(f"{name} stream: distortion model {model} is not supported", self.path)
        coeffs = [float(c) for c in i.coeffs]
        dist = Distortion("none") if model == "none" else Distortion(_DISTORTION[model], tuple(coeffs))
        if model == "none" and any(coeffs):
            log.info("%s: %s stream has model 'none' with non-zero coefficients; ignored", self.path, name)
        try:
            return Intrinsics(int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.ppx), float(i.ppy), dist)
        except RigError as e:
            raise CaptureError(f"{name} stream: bad intrinsics: {e.problem}", self.path) from None

    def _depth_scale(self, dev) -> float:
        rs = _rs()
        stereo = next((n for n in ("depth", "infrared", "infrared2") if n in self._sensor_of), None)
        if stereo is None:
            return 0.001  # a colour-only recording: no depth to scale
        sensor = dev.query_sensors()[self._sensor_of[stereo]]
        try:
            if sensor.supports(rs.option.depth_units):
                ds = float(sensor.get_option(rs.option.depth_units))
                if ds > 0:
                    return ds
        except RuntimeError:
            pass
        log.warning("%s: no depth units recorded; assuming 0.001 m per unit (the D400 default)", self.path)
        return 0.001

    def _extrinsics(self) -> dict[tuple[str, str], np.ndarray]:
        out = {}
        for a, pa in self._profiles.items():
            for b, pb in self._profiles.items():
                if a == b:
                    continue
                try:
                    out[(a, b)] = _T_of(pa.get_extrinsics_to(pb))
                except RuntimeError:
                    pass
        if ("depth", "color") not in out and "depth" in self._profiles and "color" in self._profiles:
            raise CaptureError("recording has no extrinsics between its depth and colour streams", self.path)
        return out

    def _factory_rig(self) -> Rig:
        cams = {name: s.intrinsics for name, s in self.streams.items()}
        ref = "color" if "color" in cams else next(iter(cams))
        T_ref_cam = {}
        for name in cams:
            if name == ref:
                continue
            T = self.factory_extrinsics.get((name, ref))
            if T is None:
                log.warning("%s: no extrinsics from %s to %s; %s left out of the rig", self.path, name, ref, name)
                continue
            T_ref_cam[name] = T
        cams = {n: c for n, c in cams.items() if n == ref or n in T_ref_cam}
        depth = next((n for n in ("depth", "infrared") if n in cams), ref)
        dev = self.device.get("name", "RealSense")
        serial = self.device.get("serial", "")
        try:
            return Rig(cams, depth_camera=depth, color_camera="color" if "color" in cams else ref,
                       depth_scale=self.depth_scale, T_ref_cam=T_ref_cam, reference=ref,
                       name=f"{dev} {serial} factory calibration ({self.path.name})".strip())
        except RigError as e:
            raise CaptureError(f"factory calibration is unusable: {e.problem}", self.path) from None

    def _check_user_rig(self, rig: Rig) -> None:
        if rig.registered:
            raise RigError("rig says depth is registered to colour, but a RealSense recording's depth comes from the depth "
                           "camera; give a rig with separate depth and colour cameras", self.path)
        for role, cam, stream in (("colour", rig.color, self.streams.get("color")), ("depth", rig.depth, self.streams.get("depth"))):
            if stream is not None and (cam.width, cam.height) != (stream.width, stream.height):
                raise RigError(
                    f"rig {rig.name or ''} {role} camera is {cam.width}x{cam.height} but the recording's {role} stream "
                    f"is {stream.width}x{stream.height}", self.path)

    # -- index -----------------------------------------------------------------------------------
    def _build_index(self) -> None:
        raw: dict[str, list[tuple[int, float]]] = {n: [] for n in self.streams}
        for sf in self._play(tuple(self.streams), decode=False):
            raw[sf.stream].append((sf.frame_number, sf.timestamp))
        self._n_raw = {k: len(v) for k, v in raw.items()}
        #: per stream, the frame numbers and timestamps (seconds) of every recorded frame
        self.stream_index = {k: list(v) for k, v in raw.items()}
        # librealsense stops quietly at data it cannot read: compare with what the file holds
        for k, n in self._n_raw.items():
            stored = (self.stored_frames or {}).get(k)
            if stored is not None and n < stored:
                raise CaptureError(f"damaged recording: only {n} of its {stored} {'colour' if k == 'color' else k} frames "
                                   "could be played back (corrupt or truncated data)", self.path)
        self._raw = raw
        self._pairs: list[tuple[int, int]] = []
        if not self.rgbd:
            if not any(raw.values()):
                raise CaptureError("recording holds no frames", self.path)
            if not raw.get("depth") or not raw.get("color"):
                return
        if not raw["depth"]:
            raise CaptureError("recording holds no depth frames", self.path)
        if not raw["color"]:
            raise CaptureError("recording holds no colour frames", self.path)
        cts = np.array([t for _, t in raw["color"]])
        dts = np.array([t for _, t in raw["depth"]])
        # colour frames whose timestamp does not increase (after a device reset) cannot key a frame
        keep = np.nonzero(cts > np.concatenate([[-np.inf], np.maximum.accumulate(cts)[:-1]]))[0]
        if len(keep) < len(cts):
            log.warning("%s: %d colour frame(s) with non-increasing timestamps are skipped", self.path, len(cts) - len(keep))
        pairs = associate(cts[keep], dts, self.max_diff)
        #: (colour ordinal, depth ordinal) of every frame, in colour order
        self._pairs = [(int(keep[i]), j) for i, j in pairs]
        if not self._pairs and self.rgbd:
            raise CaptureError(
                f"no colour frame has a depth frame within {self.max_diff:.3g} s ({len(cts)} colour, {len(dts)} depth frames)",
                self.path)
        unpaired = self._n_raw["color"] - len(self._pairs)
        if unpaired and self._pairs:
            log.info("%s: %d colour frame(s) without a depth frame within %.3g s are skipped", self.path, unpaired, self.max_diff)

    def __len__(self) -> int:
        return len(self._pairs)

    def timestamps(self) -> np.ndarray:
        return np.array([self._raw["color"][i][1] for i, _ in self._pairs], dtype=np.float64)

    def depth_timestamps(self) -> np.ndarray:
        """``(N,)`` seconds: the depth frame's timestamp of each frame."""
        return np.array([self._raw["depth"][j][1] for _, j in self._pairs], dtype=np.float64)

    # -- frames ----------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Frame]:
        frames = self._frames()
        self._players.add(frames)
        return frames

    def _frames(self) -> Iterator[Frame]:
        want_c = {i: k for k, (i, _) in enumerate(self._pairs)}  # colour ordinal -> frame index
        want_d = {j: k for k, (_, j) in enumerate(self._pairs)}
        colors: dict[int, np.ndarray] = {}
        depths: dict[int, np.ndarray] = {}
        seen = {"color": 0, "depth": 0}
        nxt = 0
        n = len(self._pairs)
        for sf in self._play(("color", "depth"), decode=True):
            ordinal = seen[sf.stream]
            seen[sf.stream] += 1
            ref = self._raw[sf.stream]
            if ordinal >= len(ref) or ref[ordinal][0] != sf.frame_number:
                raise CaptureError(f"{sf.stream} frame {sf.frame_number} was not in the index (recording changed while reading?)", self.path)
            table, store = (want_c, colors) if sf.stream == "color" else (want_d, depths)
            k = table.get(ordinal)
            if k is None:
                continue
            store[k] = sf.image
            while nxt < n and nxt in colors and nxt in depths:
                i, j = self._pairs[nxt]
                yield Frame(nxt, self._raw["color"][i][1], colors.pop(nxt), depths.pop(nxt), self.rig.depth_scale,
                            self._raw["depth"][j][1],
                            {"color_frame_number": self._raw["color"][i][0], "depth_frame_number": self._raw["depth"][j][0]})
                nxt += 1
            if len(colors) + len(depths) > 64:
                raise CaptureError("colour and depth frames are too far apart in the file to pair lazily", self.path)
        if nxt < n:
            raise CaptureError(f"playback ended after {nxt} of {n} frames (truncated recording?)", self.path)

    def stream_frames(self, streams: Iterable[str] = ("color", "depth"), decode: bool = True) -> Iterator[StreamFrame]:
        """Every frame of the given streams, unpaired, one decoded at a time.

        Frames of one sensor (depth and infrared share the stereo module) come in file order;
        frames of several sensors are merged by timestamp.
        """
        streams = tuple(streams)
        for s in streams:
            if s not in self.streams:
                raise CaptureError(f"recording has no {s} stream (streams: {', '.join(self.streams)})", self.path)
        frames = self._play(streams, decode)
        self._players.add(frames)
        return frames

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["random_access"] = False
        for name, role in (("depth", "depth"), ("color", "color")):
            if name not in self.streams:
                d[role] = f"none (no {'depth (Z16)' if name == 'depth' else 'colour'} stream; RGB-D frames: 0)"
        for name, st in self.streams.items():
            ts = [t for _, t in self.stream_index.get(name, [])]
            rate = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else 0.0
            d[f"stream {name}"] = (f"{st.stream} {st.index} {st.format} {st.width}x{st.height}@{st.fps}: "
                                   f"{len(ts)} frames" + (f", {rate:.2f} fps measured" if rate else ""))
        return d

    def close(self) -> None:
        """Stop every playback still running (iterations left unfinished)."""
        for player in list(self._players):
            player.close()
        self._players.clear()

    # -- playback --------------------------------------------------------------------------------
    def _play(self, names: Iterable[str], decode: bool) -> Iterator[StreamFrame]:
        """Play the recording non-real-time; yield the frames of streams ``names``.

        Each recorded sensor is played by its own playback device, with only that sensor started,
        so no frame can reach a sensor before it is started (with several sensors on one device,
        the first one started sets the file reading off); and no call that holds Python's GIL
        (``playback.pause/resume``) ever waits for librealsense's thread. Frames of one sensor come
        in file order; several sensors are merged by timestamp.
        """
        names = tuple(names)
        groups: dict[int, list[str]] = {}
        for n in names:
            groups.setdefault(self._sensor_of[n], []).append(n)
        players = [self._play_sensor(si, tuple(ns), decode) for si, ns in groups.items()]
        if len(players) == 1:
            yield from players[0]
            return
        try:
            heap: list[tuple[float, int, int, StreamFrame]] = []
            seq = 0
            for k, pl in enumerate(players):
                sf = next(pl, None)
                if sf is not None:
                    heapq.heappush(heap, (sf.timestamp, k, seq, sf))
                    seq += 1
            while heap:
                _, k, _, sf = heapq.heappop(heap)
                yield sf
                nxt = next(players[k], None)
                if nxt is not None:
                    heapq.heappush(heap, (nxt.timestamp, k, seq, nxt))
                    seq += 1
        finally:
            for pl in players:
                pl.close()

    def _play_sensor(self, sensor_index: int, names: tuple[str, ...], decode: bool) -> Iterator[StreamFrame]:
        """Frames of streams ``names`` (all on sensor ``sensor_index``), in file order.

        librealsense calls back on its own thread and, in non-real-time mode, waits for each
        callback to return before reading on: the callback's bounded queue keeps memory flat.
        The sensor is stopped and closed however the generator ends.
        """
        rs = _rs()
        ctx = rs.context()
        dev = self._load(ctx)
        pb = dev.as_playback()
        pb.set_real_time(False)
        sensor = dev.query_sensors()[sensor_index]
        # profile unique ids are per loaded device: match streams by type, index and format
        key_name = {(self.streams[n].stream, self.streams[n].index, self.streams[n].format): n for n in names}
        uid_name: dict[int, str] = {}
        profiles = []
        for p in sensor.get_stream_profiles():
            name = key_name.get((_enum_name(p.stream_type()), p.stream_index(), _enum_name(p.format())))
            if name is not None and name not in uid_name.values():
                uid_name[p.unique_id()] = name
                profiles.append(p)
        q: queue.Queue = queue.Queue(maxsize=_QUEUE_FRAMES)
        stop = threading.Event()
        formats = {n: self.streams[n].format for n in names}
        decoder = rs.yuy_decoder() if decode and formats.get("color") == "yuyv" else None

        def on_frame(f) -> None:
            if stop.is_set():
                return
            try:
                name = uid_name.get(f.get_profile().unique_id())
                if name is None:
                    return
                img = _decode(f, name, formats[name], decoder) if decode else None
                item: Any = StreamFrame(name, int(f.get_frame_number()), float(f.get_timestamp()) / 1000.0, img)
            except Exception as e:  # noqa: BLE001 - reported on the reader's thread
                item = e
            while not stop.is_set():  # waits with the GIL released
                try:
                    q.put(item, timeout=0.05)
                    return
                except queue.Full:
                    continue

        opened = started = False
        try:
            try:
                sensor.open(profiles)
                opened = True
                sensor.start(on_frame)
                started = True
            except RuntimeError as e:
                raise CaptureError(f"cannot play back: {' '.join(str(e).split())}", self.path) from None
            last = time.monotonic()
            ended = False
            while True:
                try:
                    item = q.get(timeout=0.05)
                except queue.Empty:
                    if ended:
                        break
                    # once stopped, every frame librealsense read is in the queue: drain, then end
                    ended = pb.current_status() == rs.playback_status.stopped
                    if not ended and time.monotonic() - last > self.timeout_s:
                        raise CaptureError(f"playback stalled: no frame for {self.timeout_s:g} s", self.path) from None
                    continue
                last = time.monotonic()
                if isinstance(item, Exception):
                    raise CaptureError(f"cannot decode a frame: {' '.join(str(item).split())}", self.path)
                yield item
        finally:
            stop.set()  # a callback waiting on the full queue returns at once
            if started:
                try:
                    sensor.stop()
                except RuntimeError:
                    pass  # the playback stops its sensors itself at the end of the file
            # Release the device only once its reading thread has stopped: stopping early can race
            # with the playback's own stop at the end of the file, and destroying the device while
            # that thread still runs crashes librealsense ("pure virtual method called").
            deadline = time.monotonic() + 2.0
            while pb.current_status() != rs.playback_status.stopped and time.monotonic() < deadline:
                time.sleep(0.005)
            if opened:
                try:
                    sensor.close()
                except RuntimeError:
                    pass
            del sensor, pb, dev


def _decode(f, name: str, fmt: str, decoder) -> np.ndarray:
    """Copy a librealsense frame into numpy: colour -> RGB uint8, depth -> uint16, infrared -> uint8."""
    if name == "color":
        if fmt == "yuyv":
            return np.asanyarray(decoder.process(f).get_data()).copy()
        a = np.asanyarray(f.get_data())
        if fmt == "rgb8":
            return a.copy()
        if fmt == "bgr8":
            return np.ascontiguousarray(a[..., ::-1])
        if fmt == "rgba8":
            return np.ascontiguousarray(a[..., :3])
        return np.ascontiguousarray(a[..., 2::-1])  # bgra8
    a = np.asanyarray(f.get_data())
    if name == "depth":
        return a.astype(np.uint16, copy=True)
    if a.dtype == np.uint16:  # Y16 infrared
        return (a >> 8).astype(np.uint8)
    return a.copy()


# -- what the file holds ----------------------------------------------------------------------------
_TOPIC_STREAM = {"Depth_0": "depth", "Color_0": "color", "Infrared_1": "infrared", "Infrared_0": "infrared",
                 "Infrared_2": "infrared2"}


def _stream_of_topic(topic: str) -> str | None:
    """``/device_0/sensor_0/Depth_0/image/data[/compressedDepth]`` -> ``depth`` (None for other topics)."""
    parts = topic.strip("/").split("/")
    if len(parts) >= 5 and parts[3] == "image" and parts[4] == "data":
        return _TOPIC_STREAM.get(parts[2])
    return None


def stored_frame_counts(path: str | Path) -> dict[str, int] | None:
    """Frames per stream (``color``, ``depth``, ...) that a recording's index says it holds.

    ``.db3``: SQLite's ``quick_check`` first (a damaged database raises :class:`CaptureError`),
    then the messages per image topic. ``.bag``: the message counts of the ROS1 bag's chunk index.
    None when the counts cannot be read (librealsense's own reader then has the last word).
    """
    p = Path(path)
    try:
        if p.suffix.lower() == ".db3":
            return _db3_counts(p)
        return _bag_counts(p)
    except CaptureError:
        raise
    except Exception as e:  # noqa: BLE001 - a file our small index readers do not understand
        log.debug("%s: cannot count the stored frames (%s)", p, e)
        return None


def _db3_counts(p: Path) -> dict[str, int]:
    con = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
    try:
        try:
            check = [r[0] for r in con.execute("PRAGMA quick_check").fetchall()]
        except sqlite3.DatabaseError as e:
            raise CaptureError(f"corrupt recording: SQLite cannot read it ({e})", p) from None
        if check != ["ok"]:
            first = " ".join(str(check[0]).split())[:120]
            raise CaptureError(f"corrupt recording: SQLite finds it damaged ({first})", p)
        rows = con.execute("SELECT t.name, COUNT(*) FROM messages m JOIN topics t ON m.topic_id = t.id GROUP BY t.name")
        out: dict[str, int] = {}
        for topic, n in rows:
            name = _stream_of_topic(topic)
            if name is not None:
                out[name] = out.get(name, 0) + int(n)
        return out
    finally:
        con.close()


def _bag_counts(p: Path) -> dict[str, int]:
    """Message counts per image stream from a ROS1 bag v2.0 index (connection + chunk-info records)."""
    with open(p, "rb") as f:
        if f.read(13) != b"#ROSBAG V2.0\n":
            raise ValueError("not a ROS bag v2.0")

        def record(pos: int | None = None) -> tuple[dict[str, bytes], bytes]:
            if pos is not None:
                f.seek(pos)
            (hl,) = struct.unpack("<I", f.read(4))
            h, i, fields = f.read(hl), 0, {}
            while i < len(h):
                (n,) = struct.unpack_from("<I", h, i)
                key, _, value = h[i + 4: i + 4 + n].partition(b"=")
                fields[key.decode()] = value
                i += 4 + n
            (dl,) = struct.unpack("<I", f.read(4))
            return fields, f.read(dl)

        head, _ = record()
        (index_pos,) = struct.unpack("<Q", head["index_pos"])
        (conns,) = struct.unpack("<I", head["conn_count"])
        (chunks,) = struct.unpack("<I", head["chunk_count"])
        topics: dict[int, str] = {}
        f.seek(index_pos)
        for _ in range(conns):
            h, _ = record()
            topics[struct.unpack("<I", h["conn"])[0]] = h["topic"].decode()
        out: dict[str, int] = {}
        for _ in range(chunks):
            h, data = record()
            for k in range(struct.unpack("<I", h["count"])[0]):
                conn, n = struct.unpack_from("<II", data, 8 * k)
                name = _stream_of_topic(topics.get(conn, ""))
                if name is not None:
                    out[name] = out.get(name, 0) + n
        return out
