"""Local mapping: the keyframe pose graph and the thread that refines the recent keyframes.

:class:`MapGraph` is the back end's one source of truth for keyframe poses: a thread-safe SE(3)
pose graph (:class:`~directfusion.slam.posegraph.PoseGraph` nodes and edges) that

* the tracking thread extends with every new keyframe (node placed after its parent keyframe by
  the tracker's relative pose, plus that odometry edge),
* local mapping and loop closing extend with constraints and optimise (one optimisation at a
  time; nodes added meanwhile move with their parent's correction, as ORB-SLAM corrects keyframes
  created during a loop correction),
* the tracker, the dense map and the output read (versioned: ``changed_since(version)`` lists
  the nodes an optimisation moved).

:class:`LocalMapper` handles one new keyframe at a time (``process``): it aligns it by direct
photometric + geometric Gauss-Newton (:func:`directfusion.slam.align.align`, the tracker's engine)
against up to ``neighbours`` recent keyframes seen from nearby (rotation below
``max_rotation_deg``, translation below ``max_translation`` of the scene depth), adds each
alignment that converges as a relative-pose edge, and optimises a window of the most recent
keyframes with the older ones they reach held fixed (:func:`~directfusion.slam.optimize.optimize_pose_graph`).
Direct alignment is used only between nearby views: across wide baselines it is biased (tracker
notes), which is why loop closures are verified with ORB + PnP first (:mod:`directfusion.slam.loop`).

With ``orb_neighbours`` > 0 each new keyframe also gets ORB + PnP constraints
(:func:`directfusion.slam.orbpnp.pnp_constraint`: matching guided by the graph's estimate,
Levenberg-Marquardt on the inliers, information from the inliers' reprojection errors times
``orb_information_scale``) to its ``orb_neighbours`` nearest recent keyframes, parent included.
A keyframe's ORB features are made once, as :class:`FeaturesConfig` says (one setting for local
mapping and loop closing); on a rolling-shutter camera (``readout_s`` > 0) they are first moved
to the centre row's time with the keyframe's angular velocity
(:func:`~directfusion.slam.orbpnp.unroll_features`).

Why both kinds of constraint, and why the camera decides between them: the direct pair
constraints between keyframes are biased on a rolling-shutter camera (the shutter skews each
image by the motion during readout; on TUM fr1/rpy they disagree with the ground truth by a mean
rotation about x), while PnP on unrolled features is not, so there ORB + PnP constraints carry
the window. On a global shutter the direct constraints are exact and ORB ones only add noise.
``MappingConfig.strategy`` names the choice (:data:`STRATEGIES`; ``auto`` picks by the rig's
readout time, 25 ms in the ``tum-*`` presets, 0 for rigs that do not say). The rolling-shutter
counts and the presets' readout were chosen on TUM fr1/rpy frames 0-199, i.e. fitted there;
``bench/reconstruct.py`` measures them (bench/RESULTS.md).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import cv2
import numpy as np

from directfusion.config import ConfigError, option, validate, validated
from directfusion.errors import TrackingError
from directfusion.geometry import inv_T, make_T, nearest_rotation, pose_delta
from directfusion.slam.align import AlignOptions, align
from directfusion.slam.keyframe import KeyframeLevel
from directfusion.slam.optimize import optimize_pose_graph
from directfusion.slam.posegraph import Edge, PoseGraph
from directfusion.slam.orbpnp import pnp_constraint, unroll_features
from directfusion.slam.pyramid import ImagePyramid
from directfusion.slam.relocalise import orb_features

log = logging.getLogger(__name__)

__all__ = ["MappingConfig", "ConstraintNoise", "ConstraintGate", "FeaturesConfig", "KeyframeFeatures", "STRATEGIES", "KeyframeRecord",
           "MapGraph", "LocalMapper", "information"]


#: what each back-end strategy sets for the options left at ``None`` (:meth:`MappingConfig.resolved`):
#: on a rolling-shutter camera the direct pair constraints are biased (the shutter skews the
#: image), so ORB + PnP constraints on features moved to the centre row's time carry the window
#: and fewer direct ones are tried; on a global shutter the direct constraints are exact, ORB ones
#: only add noise. The rolling-shutter counts were chosen on TUM fr1/rpy frames 0-199 (fitted
#: there), the global-shutter ones on the synthetic scenes of tests/slam/test_system.py.
STRATEGIES = {
    "rolling-shutter": {"orb_neighbours": 4, "neighbours": 4, "optimise_iterations": 3},
    "global-shutter": {"orb_neighbours": 0, "neighbours": 8, "optimise_iterations": 5},
}


@dataclass
@validated
class ConstraintNoise:
    """The noise model of one relative-pose constraint (local mapping's and loop closing's edges).

    ``sigma_translation`` (m) / ``sigma_rotation_deg``: standard deviations, information
    ``diag(1/σ²)``; ``robust_scale``: the robust kernel's scale, in those standard deviations, in
    the optimisations that weigh these edges.
    """

    sigma_translation: float = option(0.01, gt=0)
    sigma_rotation_deg: float = option(0.5, gt=0)
    robust_scale: float = option(3.0, gt=0)

    def information(self, weight: float = 1.0) -> np.ndarray:
        return information(self.sigma_translation, self.sigma_rotation_deg, weight)


@dataclass
@validated
class ConstraintGate:
    """When a relative pose found from an estimate of it is kept (local mapping's constraints, loop
    closing's direct refinement of a PnP pose): the alignment converged with an inlier share of at
    least ``min_inlier_share`` (:meth:`converged`) and moved the estimate by at most
    ``max_correction_m`` / ``max_correction_deg`` (:meth:`admits`). A larger move means it settled
    on another pose than the one it was started near, which the estimate (the graph's poses, or a
    PnP pose from other evidence) says is unlikely."""

    min_inlier_share: float = option(0.5, ge=0, le=1)
    max_correction_m: float = option(0.1, gt=0)
    max_correction_deg: float = option(5.0, gt=0)

    def converged(self, res) -> bool:
        """Whether the :class:`~directfusion.slam.align.AlignResult` ``res`` is finite with enough inliers."""
        return res.finite and res.inlier_share >= self.min_inlier_share

    def admits(self, moved_m: float, moved_deg: float) -> bool:
        """Whether a correction of the estimate by ``moved_m`` metres and ``moved_deg`` degrees is within the gate."""
        return not (moved_m > self.max_correction_m or moved_deg > self.max_correction_deg)


@dataclass
@validated
class FeaturesConfig:
    """A keyframe's ORB features, made once per keyframe for both back-end threads (local mapping's
    ORB + PnP constraints and loop closing's verification see the same features).

    ``orb_features``: features per keyframe. ``readout_s``: the colour camera's rolling-shutter
    readout time, top to bottom row (0: a global shutter); with it the features are moved to the
    centre row's time (:func:`~directfusion.slam.orbpnp.unroll_features`). ``None``: the rig's.
    """

    orb_features: int = option(1000, ge=1)
    readout_s: float | None = option(None, ge=0, none=True)


@dataclass(frozen=True)
class KeyframeFeatures:
    """How a keyframe's ORB features are made: fixed when the keyframe record is made, so that they
    do not depend on which back-end thread asks first (:meth:`KeyframeRecord.ensure_orb`)."""

    intrinsics: Any
    n_features: int = 1000
    readout_s: float = 0.0


@dataclass
class MappingConfig:
    """Local mapping (see the module docstring).

    ``window``: recent keyframes that keep their reference data (pixels, Jacobians, image pyramid)
    for constraints; ``optimise_window``: the most recent keyframes an optimisation moves.
    ``noise``: the constraints' noise model (:class:`ConstraintNoise`); odometry edges of
    relocalised keyframes get ``relocalised_weight`` of that information. Alignment:
    ``geometric_weight`` (stronger than the tracker's: keyframe pairs are farther apart, where the
    depth term resolves the rotation-translation ambiguity better), ``iterations`` per level; a
    pair is accepted when it passes ``gate`` (:class:`ConstraintGate`: converged with enough
    inliers, and it moved the graph's estimate of the pair by little enough).

    ORB + PnP constraints (module docstring): ``orb_neighbours`` per keyframe (0: none), accepted
    with ``orb_min_inliers`` inliers and the same gate's correction bounds, information scaled by
    ``orb_information_scale`` (neighbouring keypoints' errors are not independent).

    ``strategy``: ``rolling-shutter`` or ``global-shutter`` (:data:`STRATEGIES`) sets
    ``orb_neighbours``, ``neighbours`` and ``optimise_iterations`` where they are ``None``;
    ``auto`` (the default) picks by the camera's readout time (rolling when it is above 0), and
    :meth:`resolved` writes the choice into the config a run records.
    """

    enabled: bool = True
    strategy: str = option("auto", choices=("auto", *STRATEGIES))
    window: int = option(25, ge=2)
    neighbours: int | None = option(None, ge=0, none=True)
    max_rotation_deg: float = option(10.0, gt=0)
    max_translation: float = option(0.15, gt=0)  # fraction of the keyframe's median depth
    geometric_weight: float = option(10.0, ge=0)
    iterations: tuple[int, ...] = (3, 3, 4)
    gate: ConstraintGate = field(default_factory=ConstraintGate)
    noise: ConstraintNoise = field(default_factory=ConstraintNoise)
    relocalised_weight: float = option(0.01, gt=0)
    optimise_window: int = option(15, ge=1)
    optimise_iterations: int | None = option(None, ge=1, none=True)
    orb_neighbours: int | None = option(None, ge=0, none=True)
    orb_min_inliers: int = option(30, ge=6)
    orb_information_scale: float = option(0.1, gt=0)

    #: options of earlier config.yaml files that live in a sub-config now (read there, with a warning)
    MOVED_KEYS: ClassVar[dict[str, str]] = {k: f"gate.{k}" for k in ("min_inlier_share", "max_correction_m",
                                                                     "max_correction_deg")}

    def resolved(self, readout_s: float = 0.0) -> "MappingConfig":
        """A copy with the strategy chosen (``auto``: by the camera's ``readout_s``) and every
        ``None`` set by it; a resolved config resolves to itself."""
        strategy = self.strategy
        if strategy == "auto":
            strategy = "rolling-shutter" if readout_s > 0 else "global-shutter"
        picked = {k: v if getattr(self, k) is None else getattr(self, k) for k, v in STRATEGIES[strategy].items()}
        return replace(self, strategy=strategy, **picked)

    def __post_init__(self):
        validate(self)
        self.iterations = tuple(int(v) for v in self.iterations)
        if not self.iterations or min(self.iterations) < 0:
            raise ConfigError(f"iterations: expected iterations >= 0 per level, got {list(self.iterations)}",
                              field="iterations", problem=f"expected iterations >= 0 per level, got {list(self.iterations)}")

    def information(self, weight: float = 1.0) -> np.ndarray:
        return self.noise.information(weight)


def _rigid(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation block replaced by the nearest rotation (a repair of rounding, never
    an error: the graph composes and corrects poses thousands of times over a long run). A block
    orthonormal to rounding (1e-12) is kept bit for bit."""
    T = np.asarray(T, np.float64)
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() < 1e-12:
        return T.copy()
    return make_T(nearest_rotation(R), T[:3, 3])


def information(sigma_t: float, sigma_r_deg: float, weight: float = 1.0) -> np.ndarray:
    """``(6, 6)`` diagonal information of a relative pose with these standard deviations."""
    return np.diag([1.0 / sigma_t**2] * 3 + [1.0 / math.radians(sigma_r_deg) ** 2] * 3) * float(weight)


@dataclass
class KeyframeRecord:
    """What the back end keeps of a keyframe (the tracker's :class:`~directfusion.slam.keyframe.Keyframe`
    may be evicted or dropped meanwhile).

    ``levels`` (the reference data) and ``pyramid`` (its own image pyramid, to be aligned against
    older keyframes) live while the keyframe is in the local window; ``loop_level`` (the coarsest
    level) and ``orb``/``descriptor`` (place recognition) until the keyframe is culled; ``gray8``
    and ``depth`` until the loop closer has computed its features.
    """

    id: int
    frame_index: int
    timestamp: float
    parent: int
    T_parent_kf: np.ndarray
    relocalised: bool = False
    levels: list[KeyframeLevel] | None = None
    pyramid: ImagePyramid | None = None
    loop_level: KeyframeLevel | None = None
    gray8: np.ndarray | None = None
    depth: np.ndarray | None = None
    orb: Any = None
    descriptor: np.ndarray | None = None
    median_depth: float = 1.0
    culled: bool = False
    angular_velocity: np.ndarray | None = None  # rad/s, body frame, at the keyframe (rolling shutter)
    features: KeyframeFeatures | None = None  # how its ORB features are made (None: it has none)
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def image(self) -> np.ndarray | None:
        """The keyframe's uint8 intensity image (made on first use), or None once released."""
        with self.lock:
            if callable(self.gray8):
                self.gray8 = self.gray8()
            return self.gray8

    def ensure_orb(self):
        """The keyframe's ORB features as :attr:`features` says (computed once, by the first
        back-end thread that needs them; the same whichever it is), moved to the centre row's time
        when the keyframe knows its angular velocity and the camera's ``readout_s`` is not 0
        (:func:`~directfusion.slam.orbpnp.unroll_features`). None without :attr:`features` or image."""
        spec = self.features
        gray = self.image() if spec is not None else None
        with self.lock:
            if self.orb is None and gray is not None:
                f = orb_features(gray, self.depth, spec.intrinsics, spec.n_features, cv2.ORB_create(nfeatures=spec.n_features))
                if spec.readout_s and self.angular_velocity is not None:
                    f = unroll_features(f, self.angular_velocity, spec.readout_s, spec.intrinsics, gray.shape[0])
                self.orb = f
            return self.orb

    def drop_reference(self) -> None:
        """Leave the local window: only the coarsest level (``loop_level``) stays, for loop verification."""
        self.levels = None
        self.pyramid = None


class MapGraph:
    """Thread-safe keyframe pose graph (see the module docstring)."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._opt_lock = threading.Lock()
        self._graph = PoseGraph()
        self._parent: dict[int, int] = {}
        self._changed: dict[int, int] = {}
        self.version = 0
        self.loop_version = 0  # version of the last loop-closure optimisation
        self.log: list[dict] = []  # one entry per optimisation

    # -- building ----------------------------------------------------------------------------
    def add_keyframe(self, kf_id: int, parent: int, T_parent_kf: np.ndarray, T_world_kf: np.ndarray,
                     information: np.ndarray | None) -> np.ndarray:
        """Insert keyframe ``kf_id``: after ``parent`` by ``T_parent_kf`` when the parent is known,
        else at ``T_world_kf`` (the tracker's pose); with the odometry edge when ``information``
        is given. Returns the pose inserted."""
        with self._lock:
            if kf_id in self._graph.nodes:
                raise TrackingError(f"keyframe {kf_id} is already in the map")
            if parent in self._graph.nodes:
                T = _rigid(self._graph.nodes[parent] @ np.asarray(T_parent_kf, np.float64))
            else:
                T = _rigid(T_world_kf)
            self._graph.add_node(kf_id, T)
            self._parent[kf_id] = parent
            self._changed[kf_id] = self.version
            if parent in self._graph.nodes and information is not None:
                self._graph.add_edge(parent, kf_id, T_parent_kf, information, "odometry")
            return T.copy()

    def add_edge(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray, kind: str, robust: bool = False) -> None:
        with self._lock:
            self._graph.add_edge(i, j, T_i_j, information, kind, robust)

    # -- reading -----------------------------------------------------------------------------
    def __contains__(self, kf_id: int) -> bool:
        with self._lock:
            return kf_id in self._graph.nodes

    def __len__(self) -> int:
        with self._lock:
            return len(self._graph.nodes)

    def pose(self, kf_id: int) -> np.ndarray:
        with self._lock:
            return self._graph.nodes[kf_id].copy()

    def poses(self, ids=None) -> dict[int, np.ndarray]:
        with self._lock:
            keys = self._graph.nodes.keys() if ids is None else [i for i in ids if i in self._graph.nodes]
            return {k: self._graph.nodes[k].copy() for k in keys}

    def nodes_after(self, count: int) -> tuple[dict[int, np.ndarray], int]:
        """Poses of the nodes added after the first ``count`` (in insertion order) and the node count."""
        with self._lock:
            keys = list(self._graph.nodes)[count:]
            return {k: self._graph.nodes[k].copy() for k in keys}, len(self._graph.nodes)

    def changed_since(self, version: int) -> tuple[dict[int, np.ndarray], int]:
        """Poses of the nodes changed after ``version`` (new nodes included) and the current version."""
        with self._lock:
            moved = {k: self._graph.nodes[k].copy() for k, v in self._changed.items() if v > version}
            return moved, self.version

    def edges(self, kind: str | None = None) -> list[Edge]:
        with self._lock:
            return [e for e in self._graph.edges if kind is None or e.kind == kind]

    def edge_counts(self) -> dict[str, int]:
        with self._lock:
            out: dict[str, int] = {}
            for e in self._graph.edges:
                out[e.kind] = out.get(e.kind, 0) + 1
            return out

    def measurement_error(self, i: int, j: int, T_i_j: np.ndarray) -> tuple[float, float]:
        """``(m, deg)`` by which a measurement of ``T_i_j`` disagrees with the current poses."""
        with self._lock:
            Ti, Tj = self._graph.nodes[i], self._graph.nodes[j]
        return pose_delta(inv_T(T_i_j) @ inv_T(Ti) @ Tj)

    # -- optimising --------------------------------------------------------------------------
    def optimize(self, free=None, fixed=None, kind: str = "local", iterations: int = 10,
                 loop_scale: float = 3.0) -> dict:
        """Optimise a snapshot of the graph (``free`` nodes, or all but ``fixed``/the first one) and
        apply the result; nodes inserted meanwhile move with their parent's correction. Returns
        this optimisation's entry of :attr:`log` (kind, nodes moved, cost, time, largest correction).

        Every pose stored is rigid: the solver's poses and the corrected inserted nodes are
        re-orthonormalised here, where they are made, so that rounding never accumulates into a
        matrix that is no longer a rotation over a long run."""
        with self._opt_lock:
            t0 = time.perf_counter()
            with self._lock:
                # the graph's pose arrays are never changed in place (an update stores a new array,
                # and optimize_pose_graph replaces the free nodes' entries), so the snapshot shares
                # them: a node the solver did not move is still the very array of ``before``
                snap = PoseGraph()
                snap.nodes = dict(self._graph.nodes)
                snap.edges = list(self._graph.edges)
                before = dict(snap.nodes)
            first = min(snap.nodes) if snap.nodes else None
            if free is not None:
                free = [k for k in free if k != first]  # the gauge: the first keyframe never moves
            elif fixed is None:
                fixed = [first] if first is not None else []
            res = optimize_pose_graph(snap, fixed=fixed, free=free, iterations=iterations, loop_scale=loop_scale,
                                      edge_errors=False)
            with self._lock:
                self.version += 1
                if kind == "loop":
                    self.loop_version = self.version
                corr: dict[int, np.ndarray] = {}
                moved = 0
                for k in sorted(res.poses):
                    if k in before and res.poses[k] is not before[k] and not np.array_equal(res.poses[k], before[k]):
                        T = _rigid(res.poses[k])
                        corr[k] = T @ inv_T(before[k])
                        self._graph.nodes[k] = T
                        self._changed[k] = self.version
                        moved += 1
                for k in sorted(set(self._graph.nodes) - set(before)):  # inserted during the optimisation
                    C = corr.get(self._parent.get(k, -1))
                    if C is not None:
                        self._graph.nodes[k] = _rigid(C @ self._graph.nodes[k])
                        corr[k] = C
                        self._changed[k] = self.version
                biggest = max((pose_delta(C) for C in corr.values()), default=(0.0, 0.0), key=lambda d: d[0])
                self.log.append({"kind": kind, "version": self.version, "nodes": len(before), "moved": moved,
                                 "edges": len(snap.edges), "solves": res.iterations,
                                 "cost": [res.initial_cost, res.final_cost], "ms": (time.perf_counter() - t0) * 1e3,
                                 "max_correction_m": biggest[0], "max_correction_deg": biggest[1]})
                return self.log[-1]


class LocalMapper:
    """Extra constraints for each new keyframe and a windowed optimisation (module docstring)."""

    def __init__(self, graph: MapGraph, config: MappingConfig, align_options: AlignOptions, intrinsics=None):
        self.graph = graph
        config = config.resolved()  # a no-op when resolved for the camera (auto: global shutter)
        self.config = config
        self.intrinsics = intrinsics
        self._features: dict[int, Any] = {}  # ORB features of the window's keyframes
        if config.orb_neighbours and intrinsics is None:
            raise TrackingError("local mapping: ORB constraints (orb_neighbours > 0) need the camera intrinsics")
        opts = AlignOptions(**{k: getattr(align_options, k) for k in align_options.__dataclass_fields__})
        opts.geometric_weight = config.geometric_weight
        opts.iterations = config.iterations
        self.options = opts
        self.window: list[KeyframeRecord] = []
        self.stats: list[dict] = []

    def process(self, rec: KeyframeRecord) -> dict:
        """Constrain ``rec`` against nearby recent keyframes, optimise the window; returns stats."""
        t0 = time.perf_counter()
        c = self.config
        added, tried = 0, 0
        t_orb = 0.0
        if c.orb_neighbours and rec.id in self.graph:
            a, t = self._orb_constraints(rec)
            added, tried = added + a, tried + t
            t_orb = time.perf_counter() - t0
        if rec.pyramid is not None and rec.id in self.graph:
            P = self.graph.poses([r.id for r in self.window] + [rec.id])
            Pj = P[rec.id]
            Pj_inv = inv_T(Pj)
            cands = []
            for r in self.window:
                if r.id == rec.parent or r.levels is None or r.id not in P:
                    continue
                dt, dr = pose_delta(Pj_inv @ P[r.id])
                if dr < c.max_rotation_deg and dt < c.max_translation * max(r.median_depth, 0.3):
                    cands.append((dr, r))
            cands.sort(key=lambda x: x[0])
            for _, r in cands[: c.neighbours]:
                tried += 1
                T_init = Pj_inv @ P[r.id]
                res = align(r.levels, rec.pyramid.gray, T_init, (1.0, 0.0), self.options, rec.pyramid.depth)
                if not c.gate.converged(res) or not c.gate.admits(*pose_delta(res.T_cur_ref @ inv_T(T_init))):
                    continue
                self.graph.add_edge(r.id, rec.id, inv_T(res.T_cur_ref), c.information(), "local", robust=True)
                added += 1
        t_align = time.perf_counter() - t0
        self.window.append(rec)
        while len(self.window) > c.window:
            old = self.window.pop(0)
            old.drop_reference()
            self._features.pop(old.id, None)
        opt_ms = 0.0
        if added:
            t1 = time.perf_counter()
            free = [r.id for r in self.window[-c.optimise_window:]]
            self.graph.optimize(free=free, kind="local", iterations=c.optimise_iterations, loop_scale=c.noise.robust_scale)
            opt_ms = (time.perf_counter() - t1) * 1e3
        st = {"keyframe": rec.id, "tried": tried, "constraints": added, "orb_ms": t_orb * 1e3,
              "align_ms": (t_align - t_orb) * 1e3, "optimise_ms": opt_ms,
              "ms": (time.perf_counter() - t0) * 1e3}
        self.stats.append(st)
        return st

    def _orb_constraints(self, rec: KeyframeRecord) -> tuple[int, int]:
        """ORB + PnP edges between ``rec`` and its nearest recent keyframes (parent included)."""
        c = self.config
        f = rec.ensure_orb()
        if f is None:
            return 0, 0
        self._features[rec.id] = f
        P = self.graph.poses([r.id for r in self.window] + [rec.id])
        Pj = P[rec.id]
        Pj_inv = inv_T(Pj)
        cands = []
        for r in self.window:
            g = self._features.get(r.id)  # kept while in the window (the loop closer may cull r.orb)
            if r.id not in P or g is None:
                continue
            dt, dr = pose_delta(Pj_inv @ P[r.id])
            if dr < 2 * c.max_rotation_deg and dt < 2 * c.max_translation * max(r.median_depth, 0.3):
                cands.append((dr + math.degrees(dt / max(r.median_depth, 0.3)), r, g))
        cands.sort(key=lambda x: x[0])
        added = tried = 0
        for _, r, g in cands[: c.orb_neighbours]:
            tried += 1
            pc = pnp_constraint(g, f, self.intrinsics, Pj_inv @ P[r.id], min_inliers=c.orb_min_inliers)
            if pc is None:
                continue
            if not c.gate.admits(*pose_delta(inv_T(P[r.id] @ pc.T_ref_cur) @ Pj)):
                continue
            self.graph.add_edge(r.id, rec.id, pc.T_ref_cur, pc.information * c.orb_information_scale, "orb", robust=True)
            added += 1
        return added, tried

    def finish(self) -> None:
        """Release the reference data of the window (end of the run)."""
        for r in self.window:
            r.drop_reference()
