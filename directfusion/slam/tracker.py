"""The direct RGB-D tracker: photometric (+ geometric) Gauss-Newton tracking (paper eqs. 15-17).

``Tracker.track(frame)`` reads like the method:

1. prepare the frame once: grey, pyramid, metric depth, the lens for sampling level 0 and depth
   without undistorting the whole frame (:mod:`.prepare`); its exposure time from the colour
   stream's frame clock (:mod:`.clock`);
2. predict its pose with the constant-velocity motion prior;
3. align it to the reference coarse to fine (:func:`.align.align`);
4. judge the result OK / weak / lost from inlier share, residual, Hessian conditioning and the
   size of the correction; when lost, relocalise against earlier keyframes (:mod:`.relocalise`),
   refine directly, and otherwise hold the last pose (never a NaN or an exploding pose);
5. make the frame a keyframe when overlap, inliers or motion cross their thresholds; prepare it
   as the next reference;
6. report the pose at the frame's timestamp: the aligned pose is the camera's at the image's
   exposure, moved to the timestamp by the tracked velocity (``T(t_stamp) = T(t_exp)
   exp((t_stamp - t_exp) v)``).

Timing (step 1 and 6). A Kinect's images are exposed on a regular 30 Hz clock, but TUM's
timestamps are arrival times with +-4 ms of jitter (a 32 / 32 / 36 ms pattern of intervals); at
60 deg/s that is 0.24 deg between a pose and its stamp. ``frame_clock="regular"`` (default)
recovers the exposure clock from the stamps alone (a line through them, no free offset: on
average the exposure times equal the stamps). The geometric term may also model that the depth
image is taken at its own time (``depth_time="constant_velocity"``: it then constrains the pose
``exp(-v dt_cur) T exp(v dt_ref)``); on synthetic frames with depth taken 0-13 ms after colour
this removes most of the error (tests/slam/test_clock.py), but on TUM fr1 the depth stream's
stamps do not tell its exposure (regularised, the depth - colour offset drifts from 0.5 to 10 ms
over 200 frames), and modelling them costs 0.006 deg, so it is off by default.

By default (``reference="keyframe"``) frames are aligned to the last keyframe, as in DVO-SLAM, and
a frame becomes a keyframe when the rotation (3 deg) or translation (10 % of the scene depth)
from that keyframe, or the overlap or inlier share, crosses a threshold; only keyframes pay for
building reference data (selected pixels, points, Jacobians). ``reference="previous"`` aligns every
frame to the previous one instead (reference data built for every frame; keyframes are still
selected, for relocalisation and a back end). The 3 degrees trade drift (fewer keyframes, fewer
re-anchorings) against how different a frame may look from its keyframe: distant views differ
more in motion blur and rolling shutter. They, the frame clock and the depth-time model were
compared on TUM fr1/rpy frames 0-199 (chosen there); ``bench/track.py`` measures accuracy and
time (bench/RESULTS.md).

Poses: ``T_world_cam`` of the colour camera, world = the first keyframe's camera (CONVENTIONS.md).
A back end can move keyframes (:meth:`Tracker.set_keyframe_poses`); tracking continues from the
corrected map. Keyframe poses (``Keyframe.T_world_kf``) are exposure poses; ``keyframes.tum``
reports them at their stamps, as ``trajectory.tum`` does; ``TrackResult.T_world_depth`` is the
pose at the depth image's exposure (what fusion should use).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

import cv2
import numpy as np

from directfusion.camera import Intrinsics
from directfusion.config import ConfigError, option, validate
from directfusion.errors import TrackingError
from directfusion.frame import Capture, Frame
from directfusion.geometry import as_rigid, as_rigid_many, exp6, inv_T, log6, orthonormalise, pose_delta
from directfusion.io.outputs import write_outputs
from directfusion.io.trajectory import Trajectory
from directfusion.rig import Rig
from directfusion.slam.align import AlignOptions, AlignResult, align
from directfusion.slam.clock import FrameClock
from directfusion.slam.keyframe import Keyframe, build_levels
from directfusion.slam.prepare import FramePreparer, PreparedFrame
from directfusion.slam.pyramid import PYRAMID_METHODS
from directfusion.slam.relocalise import Relocaliser
from directfusion.viz import NULL_VIEWER, Viewer

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

__all__ = ["TrackerConfig", "TrackResult", "TrackOutput", "Tracker", "track_capture", "STATES", "OK", "WEAK", "LOST"]

OK, WEAK, LOST = "ok", "weak", "lost"
STATES = (OK, WEAK, LOST)


@dataclass
class TrackerConfig:
    """Everything the tracker does, as one typed configuration (written to ``config.yaml``).

    Levels are numbered from 0 (full resolution); per-level tuples list level 0 first.
    """

    # pyramid and pixel selection
    levels: int = option(3, ge=1)
    finest_level: int = option(0, ge=0)
    pyramid: str = option("opencv", choices=PYRAMID_METHODS)
    points_per_level: tuple[int, ...] = (1500, 1500, 800)
    min_gradient: float = option(0.01, ge=0)
    min_depth: float = option(0.1, ge=0)
    max_depth: float = option(8.0, gt=0)
    # Gauss-Newton
    iterations: tuple[int, ...] = (2, 3, 4)
    robust: str = option("student_t", choices=("student_t", "huber", "none"))
    student_t_nu: float = option(5.0, gt=0)
    huber_k: float = option(1.345, gt=0)
    brightness: bool = True
    geometric_weight: float = option(3.0, ge=0)
    geometric_levels: int = option(2, ge=0)
    motion_prior: str = option("constant_velocity", choices=("constant_velocity", "none"))
    # timing (module docstring): "regular" estimates each stream's exposure clock from its
    # timestamps (clock.py); "constant_velocity" makes the geometric term constrain the pose at
    # the depth image's time
    frame_clock: str = option("regular", choices=("regular", "none"))
    depth_time: str = option("none", choices=("constant_velocity", "none"))
    # reference and keyframes
    reference: str = option("keyframe", choices=("previous", "keyframe"))
    keyframe_min_overlap: float = option(0.7, ge=0, le=1)
    keyframe_min_inliers: float = option(0.6, ge=0, le=1)
    keyframe_max_translation: float = option(0.1, gt=0)
    keyframe_max_rotation_deg: float = option(3.0, gt=0)
    keyframe_images: int = option(100, ge=1)  # the most recent keyframes keeping images and all levels
    # tracking quality
    inlier_threshold: float = option(0.1, gt=0)
    ok_inlier_share: float = option(0.5, ge=0, le=1)
    lost_inlier_share: float = option(0.25, ge=0, le=1)
    max_condition: float = option(1e6, gt=0)
    max_correction_m: float = option(0.3, gt=0)
    max_correction_deg: float = option(30.0, gt=0)
    max_gain_change: float = option(1.5, gt=0)
    max_bias_change: float = option(0.25, ge=0)
    # relocalisation
    relocalise: bool = True
    relocalise_candidates: int = option(30, ge=1)
    orb_features: int = option(1000, ge=1)  # of the frame relocalised (the keyframes' own: reconstruct's features)
    relocalise_min_inliers: int = option(25, ge=6)
    # runtime
    threads: int = option(1, ge=1)

    def __post_init__(self):
        validate(self)
        if self.finest_level >= self.levels:
            raise ConfigError(f"finest_level ({self.finest_level}) must be below levels ({self.levels})")
        self.points_per_level = tuple(int(v) for v in self.points_per_level)
        self.iterations = tuple(int(v) for v in self.iterations)
        if not self.points_per_level or not self.iterations:
            raise ConfigError("points_per_level and iterations need at least one value")
        if min(self.points_per_level + self.iterations) < 0:
            raise ConfigError("points_per_level and iterations must be >= 0")
        if not any(p > 0 and n > 0 for p, n in zip(self.points_per_level, self.iterations)):
            # every frame would be "lost" without a single step taken
            raise ConfigError(f"no pyramid level to align on (points_per_level {list(self.points_per_level)}, "
                              f"iterations {list(self.iterations)}): give some level points and iterations")

    def align_options(self) -> AlignOptions:
        return AlignOptions(
            iterations=self.iterations, finest_level=self.finest_level, robust=self.robust,
            student_t_nu=self.student_t_nu, huber_k=self.huber_k, brightness=self.brightness,
            inlier_threshold=self.inlier_threshold, geometric_weight=self.geometric_weight,
            geometric_levels=self.geometric_levels,
        )


@dataclass
class TrackResult:
    """What :meth:`Tracker.track` reports for one frame.

    ``keyframe_id`` is the keyframe the pose is anchored to (the reference keyframe, or the last
    keyframe when tracking frame to frame); ``relocalised`` marks a frame whose direct tracking
    was lost and whose pose comes from relocalisation against that keyframe. ``T_world_cam`` is
    the pose at ``timestamp``; ``exposure_time`` is the colour image's exposure time from the frame
    clock (the timestamp itself without one) and ``T_world_depth`` the pose at the depth image's
    exposure (the colour exposure pose unless ``depth_time`` models the offset).
    """

    index: int
    timestamp: float
    T_world_cam: np.ndarray
    state: str
    is_keyframe: bool
    keyframe_id: int
    iterations: list[int]
    rms: float
    inlier_share: float
    valid_share: float
    condition: float
    brightness: tuple[float, float]
    time_ms: float
    relocalised: bool = False
    depth_valid_share: float = 0.0
    exposure_time: float = math.nan
    T_world_depth: np.ndarray | None = field(default=None, repr=False)

    def stats(self) -> dict[str, Any]:
        """JSON-ready per-frame record (``stats.json``)."""

        def num(x: float) -> float | None:
            return None if not math.isfinite(x) else round(float(x), 6)

        return {
            "index": self.index,
            "timestamp": self.timestamp,
            "time_ms": round(self.time_ms, 4),
            "iterations": list(self.iterations),
            "rms": num(self.rms),
            "inlier_share": num(self.inlier_share),
            "valid_share": num(self.valid_share),
            "condition": num(self.condition),
            "brightness": [num(self.brightness[0]), num(self.brightness[1])],
            "keyframe": self.is_keyframe,
            "keyframe_id": self.keyframe_id,
            "state": self.state,
            "relocalised": self.relocalised,
            "depth_valid_share": num(self.depth_valid_share),
            "exposure_offset_ms": num((self.exposure_time - self.timestamp) * 1e3),
        }


@dataclass
class TrackOutput:
    """Result of :func:`track_capture`."""

    trajectory: Trajectory
    keyframes: Trajectory
    stats: list[dict[str, Any]]
    results: list[TrackResult] = field(default_factory=list, repr=False)
    tracker: "Tracker | None" = field(default=None, repr=False)

    def write(self, out_dir, source: str = "") -> dict[str, Path]:
        """Write ``keyframes.tum``, ``stats.json`` and, last, ``trajectory.tum`` into ``out_dir``.

        Every file is written atomically; ``trajectory.tum`` comes last, so its presence marks a
        complete run. ``stats.json`` has the one layout (:mod:`directfusion.io.stats`).
        Returns the paths by name (``trajectory``, ``keyframes``, ``stats``).
        """
        header = "directfusion track: T_world_cam of the colour camera" + (f"\nsource: {source}" if source else "")
        return write_outputs(out_dir, summary=self.summary(), frames=self.stats, trajectory=self.trajectory,
                             keyframes=self.keyframes, header=header)

    def _period_ms(self) -> float | None:
        clock = self.tracker.color_clock if self.tracker is not None else None
        return None if clock is None or clock.period is None else clock.period * 1e3

    def summary(self) -> dict[str, Any]:
        t = np.array([r.time_ms for r in self.results]) if self.results else np.zeros(1)
        states = [r.state for r in self.results]
        return {
            "frames": len(self.results),
            "keyframes": len(self.keyframes),
            "ok": states.count(OK),
            "weak": states.count(WEAK),
            "lost": states.count(LOST),
            "relocalised": sum(r.relocalised for r in self.results),
            "frame_period_ms": self._period_ms(),
            "max_exposure_offset_ms": float(max((abs(r.exposure_time - r.timestamp) * 1e3 for r in self.results
                                                 if math.isfinite(r.exposure_time)), default=0.0)),
            "median_ms": float(np.median(t)),
            "p95_ms": float(np.percentile(t, 95)),
            "max_ms": float(t.max()),
        }


def _repaired(T: np.ndarray, what: str) -> np.ndarray:
    """A pose handed in by a back end, its rotation block re-orthonormalised: numerical drift is
    repaired, never fatal; only a degenerate or non-finite matrix is refused."""
    return as_rigid(T, what, tol=math.inf)


def _repaired_keyframe_poses(poses: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """:func:`_repaired` of every ``{kf_id: T_world_kf}`` at once: a back end hands over every
    keyframe an optimisation moved (dozens, after each keyframe), and one batched SVD
    (:func:`~directfusion.geometry.as_rigid_many`) costs about what one pose costs alone."""
    ids = list(poses)
    Ts = as_rigid_many([poses[k] for k in ids], lambda i: f"T_world_kf of keyframe {ids[i]}", tol=math.inf)
    return dict(zip(ids, Ts))


class Tracker:
    """Direct RGB-D tracker (see the module docstring).

    Args:
        camera: the colour camera (:class:`Intrinsics`, distortion allowed) or a registered
            :class:`Rig` (its colour camera).
        config: :class:`TrackerConfig`. ``config.threads > 0`` sets OpenCV's thread count for the
            process (and torch's, once :meth:`residuals` imports it). One thread is the default: the per-point work is small, and on
            a shared two-core machine a second OpenCV thread for the image-wide operations gains
            nothing measurable (``bench/track.py``) while it competes with the other stages.
    """

    def __init__(self, camera: Intrinsics | Rig, config: TrackerConfig | None = None):
        if isinstance(camera, Rig):
            camera.require_registered()
            camera = camera.color
        self.config = config or TrackerConfig()
        c = self.config
        if c.threads > 0:
            cv2.setNumThreads(c.threads)
        self.prepare = FramePreparer(camera, c.levels, c.pyramid, c.min_depth, c.max_depth)
        self.intrinsics = self.prepare.intrinsics
        self.options = c.align_options()
        self.relocaliser = Relocaliser(self.intrinsics, c.orb_features, min_inliers=c.relocalise_min_inliers)
        self.keyframes: list[Keyframe] = []  # a back end may drop old entries (ids come from a counter)
        self._next_keyframe_id = 0
        self.reference: Keyframe | None = None  # what the next frame is aligned to
        self._T_wc: np.ndarray | None = None  # last good pose
        self._T_wc_prev: np.ndarray | None = None  # the good pose before it (velocity)
        self._t_wc = self._t_wc_prev = 0.0  # their exposure times
        self._v: np.ndarray | None = None  # body-frame velocity between them (twist per second)
        regular = self.config.frame_clock == "regular"
        self.color_clock = FrameClock() if regular else None
        self.depth_clock = FrameClock() if regular else None
        self._T_out: np.ndarray | None = None  # last reported pose (at its frame's timestamp)
        self._t_exp = 0.0  # exposure time of the frame being tracked (s)
        self._depth_offset = 0.0  # its depth image's exposure time - colour exposure time (s)
        self._brightness = (1.0, 0.0)
        self._lost_run = 0

    # -- public API --------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self.reference is not None

    @property
    def last_keyframe(self) -> Keyframe | None:
        return self.keyframes[-1] if self.keyframes else None

    def track(self, frame: Frame) -> TrackResult:
        """Track one frame; returns its pose, state and statistics. Never raises on bad images."""
        t0 = time.perf_counter()
        prepared = self.prepare(frame.color, frame.depth, frame.depth_scale)
        result = self._track_prepared(prepared, frame.index, frame.timestamp, frame.depth_timestamp)
        result.time_ms = (time.perf_counter() - t0) * 1e3
        return result

    def track_prepared(self, prepared: PreparedFrame, index: int, timestamp: float,
                       depth_timestamp: float | None = None) -> TrackResult:
        """:meth:`track` for a frame already prepared (``tracker.prepare(color, depth, scale)``)."""
        t0 = time.perf_counter()
        result = self._track_prepared(prepared, index, timestamp, depth_timestamp)
        result.time_ms = (time.perf_counter() - t0) * 1e3
        return result

    def keyframe(self, kf_id: int) -> Keyframe | None:
        """The tracker's keyframe ``kf_id``, or None once it was forgotten."""
        for kf in reversed(self.keyframes):
            if kf.id == kf_id:
                return kf
        return None

    def forget_keyframes(self, keep: int) -> None:
        """Keep only the ``keep`` newest keyframes (older ones live on in a back end's graph):
        bounds the tracker's memory on long runs."""
        excess = len(self.keyframes) - int(keep)
        if excess > 0:
            del self.keyframes[:excess]

    def set_keyframe_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Replace keyframe poses ``{kf_id: T_world_kf}`` (e.g. after pose-graph optimisation).

        The tracker's current pose, velocity and reference move rigidly with the correction of the
        keyframe they are anchored to (the reference keyframe, or the last keyframe when tracking
        frame to frame), so that tracking continues from the corrected map.
        """
        by_id = {kf.id: kf for kf in self.keyframes}
        for kf_id in poses:
            if kf_id not in by_id:
                raise TrackingError(f"set_keyframe_poses: no keyframe with id {kf_id}")
        anchor = self.reference if (self.reference is not None and self.reference.id in by_id) else self.last_keyframe
        poses = _repaired_keyframe_poses(poses)
        C = None
        if anchor is not None and anchor.id in poses:
            C = poses[anchor.id] @ inv_T(anchor.T_world_kf)  # world correction of the anchor
        for kf_id, T in poses.items():
            by_id[kf_id].T_world_kf = T
        if C is not None:
            if self._T_wc is not None:
                self._T_wc = orthonormalise(C @ self._T_wc)
            if self._T_wc_prev is not None:
                self._T_wc_prev = orthonormalise(C @ self._T_wc_prev)
            if self._T_out is not None:
                self._T_out = orthonormalise(C @ self._T_out)
            if self.reference is not None and self.reference.id not in by_id:
                self.reference.T_world_kf = orthonormalise(C @ self.reference.T_world_kf)

    def residuals(self, prepared: PreparedFrame, T_cur_ref: np.ndarray, level: int = 0,
                  xi: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Photometric residuals of the reference against a prepared frame, and ``d r / d xi``.

        Returns ``r (N,)``, ``valid (N,)`` and the analytic Jacobian ``(N, 6)`` with respect to a
        left increment of ``T_cur_ref`` (translation first) at ``xi = 0``, in float64; pass ``xi``
        (``(1, 6)`` float64, requires_grad) to differentiate ``r`` with autograd instead.
        """
        import torch  # heavy (~3 s): the differentiable residuals only, never the frame path

        from directfusion.slam.photometric import photometric_jacobian, photometric_residuals  # torch, as above

        if self.config.threads > 0:
            torch.set_num_threads(self.config.threads)
        if self.reference is None:
            raise TrackingError("residuals: the tracker has no reference frame yet")
        lv = self.reference.levels[level]
        P = lv.points_tensor().double()
        I = torch.from_numpy(lv.intensity)[None].double()
        img = torch.from_numpy(prepared.pyramid.gray[level])[None, None].double()
        K = torch.from_numpy(lv.intrinsics.K)[None]
        T = torch.from_numpy(np.asarray(T_cur_ref, dtype=np.float64))[None]
        r, valid = photometric_residuals(xi, T, P, I, img, K)
        J = photometric_jacobian(T, P, img, K)
        return r[0], valid[0], J[0]

    # -- the method --------------------------------------------------------------------------
    def _track_prepared(self, f: PreparedFrame, index: int, timestamp: float,
                        depth_timestamp: float | None = None) -> TrackResult:
        self._t_exp, self._depth_offset = self._exposure_times(timestamp, depth_timestamp)
        if self.reference is None:
            return self._initialise(f, index, timestamp)
        ref = self.reference
        T_init = inv_T(self._predict()) @ ref.T_world_kf
        res = self._align(ref, f, T_init)
        state = self._judge(res, T_init)
        if state == LOST and self._T_wc_prev is not None:
            # a sudden stop breaks the constant-velocity prior: retry from the last pose
            T0 = inv_T(self._T_wc) @ ref.T_world_kf
            res0 = self._align(ref, f, T0)
            if self._judge(res0, T0) != LOST:
                res, T_init = res0, T0
                state = self._judge(res, T_init)
        relocalised = False
        if state == LOST and self.config.relocalise and self.keyframes:
            got = self._relocalise(f)
            if got is not None:
                ref, res, state = got
                relocalised = True
        if state == LOST:
            return self._lost(f, index, timestamp, res)
        self._lost_run = 0
        T_wc = orthonormalise(ref.T_world_kf @ inv_T(res.T_cur_ref))  # the pose the tracker keeps
        self._set_pose(T_wc, self._t_exp, keep_velocity=not relocalised)
        self._brightness = res.brightness
        # a relocalised frame becomes a reference only when its refinement is a confident fit; a
        # weak one would pass its error on to every later frame
        has_depth = f.depth_valid_share >= 0.05 and not (relocalised and state == WEAK)
        # weak frames may become references too: waiting for an ok one while the view moves away
        # from the reference would only lose tracking
        is_kf = has_depth and self._needs_keyframe(res, T_wc)
        if is_kf:
            self._make_reference(f, index, timestamp, T_wc, keyframe=True)
        elif self.config.reference == "previous" and has_depth:
            self._make_reference(f, index, timestamp, T_wc, keyframe=False)
        elif relocalised:
            self.reference = ref  # continue from the keyframe we relocalised against
        anchor = self.last_keyframe.id if self.config.reference == "previous" else self.reference.id
        return self._result(index, timestamp, T_wc, state, is_kf, anchor, res, relocalised, f.depth_valid_share)

    def _result(self, index, timestamp, T_wc, state, is_kf, anchor, res, relocalised, depth_share) -> TrackResult:
        """The frame's result: its pose moved from the exposure time to its timestamp."""
        # products of two rigid transforms (rigid to 1e-15): reported, not chained
        T_stamp = T_wc @ self._motion(timestamp - self._t_exp)
        T_depth = T_wc @ self._color_depth(self._depth_offset)
        self._T_out = T_stamp
        return TrackResult(index, timestamp, T_stamp, state, is_kf, anchor, res.iterations, res.rms, res.inlier_share,
                           res.valid_share, res.condition, res.brightness, 0.0, relocalised, depth_share,
                           self._t_exp, T_depth)

    def _exposure_times(self, timestamp: float, depth_timestamp: float | None) -> tuple[float, float]:
        """``(colour exposure time, depth - colour exposure offset)`` of a frame (:mod:`.clock`)."""
        t = float(timestamp)
        if self.color_clock is not None:
            t = self.color_clock(t)
        if depth_timestamp is None or not math.isfinite(float(depth_timestamp)):
            return t, 0.0
        td = float(depth_timestamp)
        if self.depth_clock is not None:
            td = self.depth_clock(td)
        offset = td - t
        return t, (offset if abs(offset) < 0.1 else 0.0)  # beyond 0.1 s the pairing is not a pair

    def _predict(self) -> np.ndarray:
        T = self._T_wc
        if self.config.motion_prior == "constant_velocity":
            if self._v is None and self._T_wc_prev is not None:
                # timestamps that give no velocity (not seconds, a long gap): the last frame's motion
                return orthonormalise(T @ (inv_T(self._T_wc_prev) @ T))
            return T @ self._motion(self._t_exp - self._t_wc)
        return T

    def _set_pose(self, T_wc: np.ndarray, t: float, keep_velocity: bool) -> None:
        """Make ``T_wc`` (exposure time ``t``) the last good pose; the velocity follows from the one before."""
        self._T_wc_prev, self._t_wc_prev = (self._T_wc, self._t_wc) if keep_velocity else (None, 0.0)
        self._T_wc, self._t_wc = T_wc, t
        self._v = None
        if self._T_wc_prev is not None and 1e-4 < t - self._t_wc_prev < 1.0:
            self._v = log6(inv_T(self._T_wc_prev) @ T_wc) / (t - self._t_wc_prev)

    def _velocity(self) -> np.ndarray | None:
        """Body-frame twist per second of the last good motion (``T(t + s) = T(t) exp(s v)``), or None.

        A back end's correction (:meth:`set_keyframe_poses`) moves both poses by the same
        world transform, which leaves this body-frame velocity unchanged.
        """
        return self._v

    def _motion(self, dt: float) -> np.ndarray:
        """``T(t) ^-1 T(t + dt)`` of the last good pose under constant velocity (identity without one)."""
        v = self._velocity() if dt else None
        return np.eye(4) if v is None else exp6(v * dt)

    def _color_depth(self, offset: float) -> np.ndarray:
        """``T_color_depth`` of a frame whose depth was taken ``offset`` s after its colour image."""
        return self._motion(offset) if self.config.depth_time == "constant_velocity" else np.eye(4)

    def _align(self, ref: Keyframe, f: PreparedFrame, T_init: np.ndarray, moving: bool = True) -> AlignResult:
        depth = f.depth if self.options.geometric_weight > 0 else None
        geo_pose = None
        if self.config.depth_time != "none":
            A = self._color_depth(self._depth_offset) if moving else np.eye(4)
            geo_pose = (inv_T(A), ref.T_color_depth)
        return align(ref.levels, f.images, T_init, self._brightness, self.options, depth, geo_pose)

    def _judge(self, res: AlignResult, T_init: np.ndarray) -> str:
        c = self.config
        if not res.finite or not np.all(np.isfinite(res.T_cur_ref)):
            return LOST
        dt, dr = pose_delta(res.T_cur_ref @ inv_T(T_init))
        if dt > c.max_correction_m or dr > c.max_correction_deg:
            return LOST
        if res.inlier_share < c.lost_inlier_share or res.condition > c.max_condition:
            return LOST
        g, b = res.brightness
        if not (c.max_gain_change ** -1 <= g <= c.max_gain_change) or abs(b) > c.max_bias_change:
            return LOST  # only a brightness change no camera makes explains the image: not the same scene
        if res.inlier_share < c.ok_inlier_share or res.condition > c.max_condition * 0.1:
            return WEAK
        return OK

    def _relocalise(self, f: PreparedFrame):
        c = self.config
        cands = [kf for kf in self.keyframes[::-1] if not kf.evicted or "orb" in kf.features][: c.relocalise_candidates]
        if not cands:
            return None
        found = self.relocaliser.relocalise(f.gray8(), cands)
        if found is None:
            return None
        kf = found.keyframe
        saved = self._brightness
        self._brightness = (1.0, 0.0)
        res = self._align(kf, f, found.T_cur_kf, moving=False)
        self._brightness = saved
        state = self._judge(res, found.T_cur_kf)
        if state == LOST:
            log.info("relocalisation against keyframe %d not confirmed by direct alignment", kf.id)
            return None
        return kf, res, state

    def _lost(self, f: PreparedFrame, index: int, timestamp: float, res: AlignResult) -> TrackResult:
        self._lost_run += 1
        self._T_wc_prev, self._v = None, None  # no velocity across a loss
        self._brightness = (1.0, 0.0)
        if self.config.reference == "previous" and self.last_keyframe is not None:
            self.reference = self.last_keyframe  # the last frame may be the one that went wrong
        # the pose is held where it was last reported (the frame's own pose is unknown)
        T = self._T_out.copy() if self._T_out is not None else np.eye(4)
        anchor = self.last_keyframe.id if self.last_keyframe is not None else -1
        return TrackResult(index, timestamp, T, LOST, False, anchor, res.iterations, res.rms, res.inlier_share,
                           res.valid_share, res.condition, res.brightness, 0.0, False, f.depth_valid_share,
                           self._t_exp, T.copy())

    def _initialise(self, f: PreparedFrame, index: int, timestamp: float) -> TrackResult:
        T = self._T_wc if self._T_wc is not None else np.eye(4)
        kf = self._make_reference(f, index, timestamp, T, keyframe=True, check=True)
        n_levels = self.config.levels
        if kf is None:
            self._lost_run += 1
            return TrackResult(index, timestamp, T.copy(), LOST, False, -1, [0] * n_levels, math.inf, 0.0, 0.0,
                               math.inf, (1.0, 0.0), 0.0, False, f.depth_valid_share, self._t_exp, T.copy())
        self._T_wc = None
        self._set_pose(T, self._t_exp, keep_velocity=False)
        self._T_out = T.copy()
        self._lost_run = 0
        return TrackResult(index, timestamp, T.copy(), OK, True, kf.id, [0] * n_levels, 0.0, 1.0, 1.0, 1.0,
                           (1.0, 0.0), 0.0, False, f.depth_valid_share, self._t_exp, T.copy())

    def _needs_keyframe(self, res: AlignResult, T_wc: np.ndarray) -> bool:
        c = self.config
        last = self.last_keyframe
        if last is None:
            return True
        if c.reference == "keyframe" and (res.valid_share < c.keyframe_min_overlap or res.inlier_share < c.keyframe_min_inliers):
            return True
        dt, dr = pose_delta(inv_T(last.T_world_kf) @ T_wc)
        lvl = min(1, len(last.levels) - 1)
        zmed = last.levels[lvl].median_depth
        if dt > c.keyframe_max_translation * zmed or dr > c.keyframe_max_rotation_deg:
            return True
        if c.reference == "previous":
            # overlap with the last keyframe, from its points' projections (cheap: one level)
            return self._overlap(last, T_wc) < c.keyframe_min_overlap
        return False

    def _overlap(self, kf: Keyframe, T_wc: np.ndarray) -> float:
        lv = kf.levels[-1]
        if lv.n == 0:
            return 0.0
        T = inv_T(T_wc) @ kf.T_world_kf
        K = lv.intrinsics
        X = T[:3, :3] @ lv.points[:3] + T[:3, 3:4]
        z = X[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K.fx * X[0] / z + K.cx
            v = K.fy * X[1] / z + K.cy
        inside = (z > 0) & (u >= 0) & (u <= K.width - 1) & (v >= 0) & (v <= K.height - 1)
        return float(inside.mean())

    def _make_reference(self, f: PreparedFrame, index: int, timestamp: float, T_wc: np.ndarray, keyframe: bool,
                        check: bool = False) -> Keyframe | None:
        c = self.config
        normal_levels = c.finest_level + c.geometric_levels if c.geometric_weight > 0 else 0
        pyr = f.keyframe_pyramid()
        levels = build_levels(pyr, c.points_per_level, c.min_gradient, c.min_depth, c.max_depth, normal_levels,
                              first_level=c.finest_level)
        if check:
            # a usable first keyframe has points on every level it is tracked on
            need = [max(20, c.points_per_level[min(l, len(c.points_per_level) - 1)] // 10) for l in range(c.levels)]
            if any(levels[l].n < need[l] for l in range(c.finest_level, c.levels)):
                return None
        kf_id = -1
        if keyframe:
            kf_id, self._next_keyframe_id = self._next_keyframe_id, self._next_keyframe_id + 1
        ref = Keyframe(kf_id, index, timestamp, T_wc.copy(), levels,
                       f.gray8_loader() if keyframe else None, pyr.depth if keyframe else None,
                       self.intrinsics,
                       T_color_depth=self._color_depth(self._depth_offset),
                       T_exposure_stamp=self._motion(timestamp - self._t_exp))
        self.reference = ref
        if keyframe:
            self.keyframes.append(ref)
            if c.keyframe_images > 0 and len(self.keyframes) > c.keyframe_images:
                old = self.keyframes[-c.keyframe_images - 1]
                if not old.evicted:
                    old.evict(self.relocaliser)
        return ref


def report_lost(lost: Sequence[int], total: int, where: str | Path | None) -> None:
    """Lost frames get no pose in a trajectory: the pose a lost frame holds is the last one
    reported, not a measurement, and written out it would be a pose invented for a frame nobody
    tracked. They are reported here (and in ``stats.json``); a run that tracked no frame at all is
    an error, not an empty success."""
    if not lost:
        return
    shown = ", ".join(map(str, lost[:8])) + (", ..." if len(lost) > 8 else "")
    if len(lost) == total:
        raise TrackingError(f"no frame could be tracked: all {total} frames were lost (frames with too little valid "
                            "depth or texture to align); no pose is written for a frame that was not tracked", where)
    log.warning("%s: %d of %d frames lost, no pose written for them (frames %s)", where, len(lost), total, shown)


def track_capture(capture: Capture, config: TrackerConfig | None = None,
                  progress: Callable[[TrackResult], None] | None = None, tracker: Tracker | None = None,
                  viewer: Viewer = NULL_VIEWER) -> TrackOutput:
    """Track every frame of a registered capture; ``progress(result)`` is called after each frame,
    ``viewer`` is shown each frame with its pose (:mod:`directfusion.viz`)."""
    rig = capture.rig
    rig.require_registered(capture.path)
    tracker = tracker or Tracker(rig, config)
    viewer.camera(rig)
    results: list[TrackResult] = []
    for frame in capture:
        r = tracker.track(frame)
        results.append(r)
        viewer.frame(frame, r.T_world_cam, r.keyframe_id if r.is_keyframe else None)
        if progress is not None:
            progress(r)
    if not results:
        raise TrackingError("the capture holds no frames", capture.path)
    report_lost([r.index for r in results if r.state == LOST], len(results), capture.path)
    tracked = [r for r in results if r.state != LOST]
    traj = Trajectory.from_poses([r.timestamp for r in tracked], [r.T_world_cam for r in tracked])
    kfs = tracker.keyframes
    kf_traj = Trajectory.from_poses([k.timestamp for k in kfs], [orthonormalise(k.T_world_kf @ k.T_exposure_stamp) for k in kfs])
    return TrackOutput(traj, kf_traj, [r.stats() for r in results], results, tracker)
