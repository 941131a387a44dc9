"""Loop closing: place recognition over keyframes, ORB + PnP verification, loop constraints, global optimisation.

Each keyframe (:meth:`LoopCloser.process`):

1. gets its ORB features (keypoints with 3-D points from its depth,
   :func:`directfusion.slam.relocalise.orb_features`) and a compact global descriptor: its
   intensity image reduced to a ``thumbnail`` (area average), blurred, zero-mean and unit-norm
   (:func:`thumbnail_descriptor`). No vocabulary is trained or downloaded: the database is the
   descriptors of the keyframes seen so far (:class:`PlaceDatabase`, a matrix product per query);
2. candidates are old keyframes (older than ``min_age_keyframes`` keyframes and ``min_age_s``
   seconds, i.e. outside the local-mapping window) whose descriptor is similar (cosine at least
   ``min_similarity``, best ``candidates``), plus the old keyframe nearest to it in the current
   pose estimate when it is within ``pose_radius_m`` / ``pose_radius_deg`` (drift is small between
   loops, so this catches revisits seen from a slightly different angle);
2b. a candidate is a loop only on a *revisit* (:meth:`LoopCloser.revisit`): since the candidate, the
   camera must have lost sight of its place (a keyframe in between, at the graph's current poses,
   sees less than ``revisit_max_overlap`` of the candidate's 3-D keypoints inside its image), and no
   keyframe since then may already be tied to the candidate by a loop edge. A camera turning on the
   spot keeps its place in view, so its consecutive keyframes are not loops; a place that has been
   returned to is closed once per return, not once per keyframe of the return. (ORB-SLAM excludes
   the candidates covisible with the current keyframe for the same reason; the overlap is its
   covisibility measured from the poses, and ``revisit_max_overlap`` 0.5 says "half of the place
   went out of view", a definition, not a figure fitted to a sequence.);
3. each candidate is verified geometrically: ORB matches (ratio test + mutual check) between the
   keyframe and the candidate's 3-D keypoints, PnP RANSAC (:func:`~directfusion.slam.relocalise.pnp_pose`)
   with at least ``min_inliers`` inliers making up ``min_inlier_ratio`` of the matches, and the
   inliers' own 3-D points (the keyframe's depth) agreeing with the candidate's transformed points
   (``max_point_error_m``) for at least ``min_3d_agreement`` of them. The PnP pose is then
   refined by direct alignment against the candidate's coarsest pyramid level, and kept only when
   both agree (``refine_gate``, the :class:`~directfusion.slam.mapping.ConstraintGate` local
   mapping's constraints pass too, here with the PnP pose as the estimate): two independent
   methods (features, and photometry + depth) have to tell the same story;
4. the verified constraint enters the graph as a robust (Cauchy) ``loop`` edge; when it disagrees
   with the current poses by more than ``optimise_above_m`` / ``optimise_above_deg``, the whole
   graph is optimised (:meth:`~directfusion.slam.mapping.MapGraph.optimize`), which moves the
   tracker's keyframes and, through the anchors, the dense map.

Memory stays bounded on long runs: when a keyframe leaves the window and an older kept keyframe is
within ``cull_translation`` (of the scene depth) and ``cull_rotation_deg`` of it, its features,
descriptor and coarse level are dropped (its pose stays in the graph: frames and surfels are
anchored to it), so what the loop closer keeps grows with the places seen, not with time.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import ClassVar

import cv2
import numpy as np

from directfusion.camera import Intrinsics
from directfusion.config import ConfigError, option, validate
from directfusion.errors import TrackingError
from directfusion.geometry import inv_T, make_T, pose_delta, rotation_angle_deg
from directfusion.slam.align import AlignOptions, align
from directfusion.slam.keyframe import KeyframeLevel
from directfusion.slam.mapping import ConstraintGate, ConstraintNoise, KeyframeRecord, MapGraph
from directfusion.slam.relocalise import match_descriptors

log = logging.getLogger(__name__)

_VIEW_POINTS = 200  # keypoints per place for the revisit test: a share to 1/200, microseconds per pair

__all__ = ["LoopConfig", "LoopClosure", "PlaceDatabase", "LoopCloser", "thumbnail_descriptor"]


@dataclass
class LoopConfig:
    """Loop closing (see the module docstring); ``noise``: the loop constraints' noise model
    (:class:`~directfusion.slam.mapping.ConstraintNoise`, the type local mapping uses);
    ``refine_gate``: when the direct refinement of a PnP pose counts (its inlier share) and when it
    disagrees with it (the bounds on its correction), a
    :class:`~directfusion.slam.mapping.ConstraintGate` as local mapping's ``gate``."""

    enabled: bool = True
    min_age_keyframes: int = option(25, ge=0)
    min_age_s: float = option(2.0, ge=0)
    thumbnail: tuple[int, int] = (32, 24)
    min_similarity: float = option(0.75, ge=-1, le=1)
    candidates: int = option(3, ge=1)
    max_loops: int = option(1, ge=1)  # verified loop constraints added per keyframe (the best candidates first)
    pose_radius_m: float = option(0.5, ge=0)
    pose_radius_deg: float = option(25.0, ge=0)
    revisit_max_overlap: float = option(0.5, ge=0, le=1)  # share of a place's keypoints in view below which it was left
    ratio: float = option(0.8, gt=0, le=1)
    min_inliers: int = option(40, ge=6)  # PnP needs 6
    min_inlier_ratio: float = option(0.3, ge=0, le=1)
    reprojection_px: float = option(3.0, gt=0)
    ransac_iterations: int = option(100, ge=1)
    max_point_error_m: float = option(0.05, gt=0)
    min_3d_agreement: float = option(0.6, ge=0, le=1)
    refine: bool = True
    refine_gate: ConstraintGate = field(default_factory=lambda: ConstraintGate(max_correction_m=0.05, max_correction_deg=3.0))
    noise: ConstraintNoise = field(default_factory=ConstraintNoise)
    optimise_above_m: float = option(0.03, ge=0)
    optimise_above_deg: float = option(1.5, ge=0)
    iterations: int = option(20, ge=1)
    cull_translation: float = option(0.1, ge=0)  # fraction of the scene depth
    cull_rotation_deg: float = option(10.0, ge=0)

    #: options of earlier config.yaml files that live in a sub-config now (read there, with a warning)
    MOVED_KEYS: ClassVar[dict[str, str]] = {"min_refine_inliers": "refine_gate.min_inlier_share",
                                            "max_refine_disagreement_m": "refine_gate.max_correction_m",
                                            "max_refine_disagreement_deg": "refine_gate.max_correction_deg"}

    def __post_init__(self):
        validate(self)
        self.thumbnail = tuple(int(v) for v in self.thumbnail)
        if len(self.thumbnail) != 2 or min(self.thumbnail) < 4:
            raise ConfigError(f"thumbnail: expected two sizes >= 4, got {list(self.thumbnail)}", field="thumbnail",
                              problem=f"expected two sizes >= 4, got {list(self.thumbnail)}")


@dataclass
class LoopClosure:
    """One verified loop constraint (``stats.json``)."""

    keyframe: int
    candidate: int
    similarity: float
    matches: int
    inliers: int
    agreement_3d: float
    refined: bool
    error_m: float  # disagreement with the pose graph before it was added
    error_deg: float
    optimised: bool
    correction_m: float = 0.0  # largest keyframe correction of the optimisation
    correction_deg: float = 0.0
    ms: float = 0.0

    def to_dict(self) -> dict:
        def num(v):
            if isinstance(v, (float, np.floating)):
                return round(float(v), 6) if math.isfinite(v) else None
            return v.item() if isinstance(v, np.generic) else v

        return {k: num(v) for k, v in self.__dict__.items() if not k.startswith("_")}


def thumbnail_descriptor(gray8: np.ndarray, size: tuple[int, int] = (32, 24)) -> np.ndarray:
    """Global descriptor ``(w*h,)`` float32 of a ``(H, W)`` uint8 image: area-reduced to ``size``
    (width, height), blurred, zero mean, unit norm (cosine similarity = dot product)."""
    if gray8.ndim != 2:
        raise TrackingError(f"thumbnail_descriptor: expected an (H, W) image, got shape {gray8.shape}")
    t = cv2.resize(gray8, tuple(size), interpolation=cv2.INTER_AREA).astype(np.float32)
    t = cv2.GaussianBlur(t, (3, 3), 0.8)
    t -= t.mean()
    n = float(np.linalg.norm(t))
    return (t / n if n > 1e-6 else t).ravel()


class PlaceDatabase:
    """Descriptors of keyframes, queried by cosine similarity (one matrix-vector product)."""

    def __init__(self, dim: int):
        self.dim = dim
        self._D = np.zeros((64, dim), np.float32)
        self._ids = np.full(64, -1, np.int64)
        self._n = 0

    def __len__(self) -> int:
        return int(np.count_nonzero(self._ids[: self._n] >= 0))

    def add(self, kf_id: int, descriptor: np.ndarray) -> None:
        if self._n == len(self._ids):
            live = self._ids[: self._n] >= 0  # compact removed rows before growing
            D, ids = self._D[: self._n][live], self._ids[: self._n][live]
            cap = max(64, 2 * len(ids))
            self._D = np.zeros((cap, self.dim), np.float32)
            self._ids = np.full(cap, -1, np.int64)
            self._D[: len(ids)], self._ids[: len(ids)] = D, ids
            self._n = len(ids)
        self._D[self._n] = descriptor
        self._ids[self._n] = kf_id
        self._n += 1

    def remove(self, kf_id: int) -> None:
        self._ids[: self._n][self._ids[: self._n] == kf_id] = -1

    def query(self, descriptor: np.ndarray, max_id: int, k: int, min_similarity: float) -> list[tuple[int, float]]:
        """The ``k`` most similar keyframes with id ``<= max_id`` and similarity ``>= min_similarity``."""
        if self._n == 0:
            return []
        ids = self._ids[: self._n]
        sim = self._D[: self._n] @ descriptor
        ok = np.flatnonzero((ids >= 0) & (ids <= max_id) & (sim >= min_similarity))
        best = ok[np.argsort(-sim[ok])[:k]]
        return [(int(ids[b]), float(sim[b])) for b in best]


def _deltas(T_ref: np.ndarray, poses: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Translations (m) and rotations (deg) of ``poses`` relative to ``T_ref``, all at once: the
    candidate and cull tests compare a keyframe with every older one, once per keyframe."""
    D = inv_T(T_ref) @ np.stack(poses)
    return np.linalg.norm(D[:, :3, 3], axis=1), rotation_angle_deg(D[:, :3, :3])


def _coarse_levels(level: KeyframeLevel, n_levels: int) -> list[KeyframeLevel]:
    """A level list with only the coarsest level filled (the finer ones empty: skipped by align)."""
    empty = KeyframeLevel(level.intrinsics, np.zeros((0, 2), np.int64), np.zeros((4, 0), np.float32),
                          np.zeros(0, np.float32), np.zeros((8, 0), np.float32), np.zeros((3, 0), np.float32))
    return [empty] * (n_levels - 1) + [level]


class LoopCloser:
    """Detects and closes loops over the keyframes given to :meth:`process` (module docstring)."""

    def __init__(self, graph: MapGraph, config: LoopConfig, intrinsics: Intrinsics, align_options: AlignOptions):
        self.graph = graph
        self.config = config
        self.intrinsics = intrinsics
        opts = AlignOptions(**{k: getattr(align_options, k) for k in align_options.__dataclass_fields__})
        opts.iterations = tuple(max(4, int(i)) for i in opts.iterations)
        self.options = opts
        self.records: dict[int, KeyframeRecord] = {}
        self.order: list[int] = []
        self.db = PlaceDatabase(config.thumbnail[0] * config.thumbnail[1])
        self.closures: list[LoopClosure] = []
        self.rejected = 0
        self.not_revisits = 0
        self.culled = 0
        self._view: dict[int, np.ndarray] = {}  # up to _VIEW_POINTS keypoints (keyframe frame) per kept place
        self.stats: list[dict] = []

    # -- per keyframe ------------------------------------------------------------------------
    def process(self, rec: KeyframeRecord) -> LoopClosure | None:
        t0 = time.perf_counter()
        c = self.config
        gray = rec.image()  # made on first use (the tracker makes keyframe images lazily)
        if gray is not None:
            rec.ensure_orb()
            rec.descriptor = thumbnail_descriptor(gray, c.thumbnail)
        with rec.lock:
            rec.gray8 = rec.depth = None
        t_feat = time.perf_counter() - t0
        found: list[LoopClosure] = []
        tried = 0
        if rec.orb is not None and rec.id in self.graph:
            for cand, sim in self._candidates(rec):
                tried += 1
                lc = self._verify(rec, self.records[cand], sim)
                if lc is not None:
                    found.append(lc)
                    if len(found) >= max(1, c.max_loops):
                        break
        if found:
            self._close(found, rec)
        self.records[rec.id] = rec
        self.order.append(rec.id)
        if rec.orb is not None:
            pts = rec.orb.points[np.isfinite(rec.orb.points[:, 2])]
            self._view[rec.id] = pts[:: max(1, len(pts) // _VIEW_POINTS)][:_VIEW_POINTS].astype(np.float64)
        if rec.descriptor is not None:
            self.db.add(rec.id, rec.descriptor)
        self._cull()
        for lc in found:
            lc.ms = (time.perf_counter() - t0) * 1e3
        self.stats.append({"keyframe": rec.id, "candidates": tried, "loop": bool(found), "loops": len(found),
                           "features_ms": t_feat * 1e3, "ms": (time.perf_counter() - t0) * 1e3})
        return found[0] if found else None

    def _candidates(self, rec: KeyframeRecord) -> list[tuple[int, float]]:
        c = self.config
        old = [k for k in self.order[: max(0, len(self.order) - c.min_age_keyframes + 1)]
               if rec.timestamp - self.records[k].timestamp >= c.min_age_s and not self.records[k].culled]
        if not old:
            return []
        max_id = max(old)
        old_set = set(old)
        out = [(k, s) for k, s in self.db.query(rec.descriptor, max_id, c.candidates, c.min_similarity) if k in old_set]
        # the old keyframe nearest in the current estimate (all old keyframes at once)
        P = self.graph.poses(old + [rec.id])
        ks = [k for k in old if k in P]
        if rec.id in P and ks:
            dt, dr = _deltas(P[rec.id], [P[k] for k in ks])
            near = np.flatnonzero((dt < c.pose_radius_m) & (dr < c.pose_radius_deg))
            best = ks[int(near[np.argmin(dr[near] + 100 * dt[near])])] if len(near) else None
            if best is not None and best not in [k for k, _ in out]:
                d = self.records[best].descriptor
                out.append((best, float(d @ rec.descriptor) if d is not None else float("nan")))
        kept = [(k, s) for k, s in out if self.revisit(k, rec.id)]
        self.not_revisits += len(out) - len(kept)
        return kept

    def revisit(self, cand: int, kf: int) -> bool:
        """Whether keyframe ``kf`` returns to ``cand``'s place (module docstring, 2b): some keyframe
        between them saw less than ``revisit_max_overlap`` of it, and none since then is already
        tied to it by a loop edge."""
        pts = self._view.get(cand)
        if pts is None or not len(pts):
            return False
        between = [k for k in self.order if cand < k < kf]
        P = self.graph.poses([cand] + between)
        if cand not in P:
            return False
        between = [k for k in between if k in P]
        if not between:
            return False
        intr = self.intrinsics
        Pw = pts @ P[cand][:3, :3].T + P[cand][:3, 3]  # (N, 3) world
        T_k_w = inv_T(np.stack([P[k] for k in between]))  # (B, 4, 4)
        X = Pw @ np.swapaxes(T_k_w[:, :3, :3], 1, 2) + T_k_w[:, None, :3, 3]  # (B, N, 3), one batched product
        z = X[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = intr.fx * X[..., 0] / z + intr.cx
            v = intr.fy * X[..., 1] / z + intr.cy
        inside = (z > 1e-3) & (u >= -0.5) & (u < intr.width - 0.5) & (v >= -0.5) & (v < intr.height - 0.5)
        left = np.flatnonzero(inside.mean(axis=1) < self.config.revisit_max_overlap)
        if not len(left):
            return False  # the place never went out of view: the same visit
        since = set(between[int(left[-1]) + 1:])
        return not any((e.i == cand and e.j in since) or (e.j == cand and e.i in since) for e in self.graph.edges("loop"))

    def _verify(self, rec: KeyframeRecord, cand: KeyframeRecord, sim: float) -> LoopClosure | None:
        c = self.config
        f, g = rec.orb, cand.orb
        if f is None or g is None:
            return None
        has3d = np.flatnonzero(np.isfinite(g.points[:, 2]))
        if len(has3d) < c.min_inliers or len(f.descriptors) < c.min_inliers:
            self.rejected += 1
            return None
        pairs = match_descriptors(f.descriptors, g.descriptors[has3d], c.ratio)
        if len(pairs) < c.min_inliers:
            self.rejected += 1
            return None
        P_cand = g.points[has3d[pairs[:, 1]]]
        T_rec_cand, n_in = self._pnp(P_cand, f.keypoints[pairs[:, 0]])
        if T_rec_cand is None or n_in < c.min_inliers or n_in < c.min_inlier_ratio * len(pairs):
            self.rejected += 1
            return None
        # 3-D agreement: the keyframe's own depth at the matched keypoints
        Q = f.points[pairs[:, 0]]
        X = P_cand @ T_rec_cand[:3, :3].T + T_rec_cand[:3, 3]
        pix = (X[:, :2] / np.maximum(X[:, 2:3], 1e-6)) * [self.intrinsics.fx, self.intrinsics.fy] + [self.intrinsics.cx, self.intrinsics.cy]
        reproj = np.linalg.norm(pix - f.keypoints[pairs[:, 0]], axis=1) < c.reprojection_px
        with_depth = reproj & np.isfinite(Q[:, 2])
        agree = float(np.mean(np.linalg.norm(X[with_depth] - Q[with_depth], axis=1) < c.max_point_error_m)) if with_depth.sum() >= 10 else 0.0
        if agree < c.min_3d_agreement:
            self.rejected += 1
            return None
        refined = False
        T = T_rec_cand
        pyr, coarse = rec.pyramid, cand.loop_level  # read once: local mapping may drop them meanwhile
        if c.refine and coarse is not None and coarse.n >= 20 and pyr is not None:
            levels = _coarse_levels(coarse, pyr.levels)
            res = align(levels, pyr.gray, T_rec_cand, (1.0, 0.0), self.options, None)
            if c.refine_gate.converged(res):
                dt, dr = pose_delta(res.T_cur_ref @ inv_T(T_rec_cand))
                if not c.refine_gate.admits(dt, dr):
                    log.info("loop %d-%d: PnP and direct alignment disagree (%.3f m, %.2f deg); rejected",
                             cand.id, rec.id, dt, dr)
                    self.rejected += 1
                    return None
                T, refined = res.T_cur_ref, True
        T_cand_rec = inv_T(T)
        err_m, err_deg = self.graph.measurement_error(cand.id, rec.id, T_cand_rec)
        lc = LoopClosure(rec.id, cand.id, sim, int(len(pairs)), int(n_in), agree, refined, err_m, err_deg, False)
        lc._T = T_cand_rec  # type: ignore[attr-defined]
        return lc

    def _pnp(self, points: np.ndarray, pixels: np.ndarray) -> tuple[np.ndarray | None, int]:
        """``T_cam_points`` by EPnP RANSAC (``ransac_iterations``) and Levenberg-Marquardt on the inliers."""
        c = self.config
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            points.astype(np.float64), pixels.astype(np.float64), self.intrinsics.K, None,
            iterationsCount=c.ransac_iterations, reprojectionError=c.reprojection_px, confidence=0.999,
            flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < 6:
            return None, 0
        idx = inl[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(points[idx].astype(np.float64), pixels[idx].astype(np.float64),
                                          self.intrinsics.K, None, rvec, tvec)
        if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            return None, 0
        return make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3)), int(len(idx))

    def _close(self, found: list[LoopClosure], rec: KeyframeRecord) -> None:
        """Add the verified constraints of one keyframe; optimise the whole graph once when one of
        them disagrees with the current poses enough."""
        c = self.config
        for lc in found:
            T = lc.__dict__.pop("_T")
            self.graph.add_edge(lc.candidate, lc.keyframe, T, c.noise.information(),
                                "loop", robust=True)
        over = [l for l in found if l.error_m > c.optimise_above_m or l.error_deg > c.optimise_above_deg]
        if over:
            lc = max(over, key=lambda l: l.error_m + math.radians(l.error_deg))
            last = self.graph.optimize(kind="loop", iterations=c.iterations, loop_scale=c.noise.robust_scale)
            lc.optimised = True
            lc.correction_m, lc.correction_deg = last["max_correction_m"], last["max_correction_deg"]
        self.closures.extend(found)
        for lc in found:
            self._log(lc)

    def _log(self, lc: LoopClosure) -> None:
        log.info("loop closed: keyframe %d with %d (%d inliers, %.3f m / %.2f deg off%s)", lc.keyframe, lc.candidate,
                 lc.inliers, lc.error_m, lc.error_deg, ", graph optimised" if lc.optimised else "")

    def _cull(self) -> None:
        """Drop the place data of the keyframe that just aged out when an older kept one covers it."""
        c = self.config
        if len(self.order) <= c.min_age_keyframes:
            return
        k = self.order[-c.min_age_keyframes - 1]
        rec = self.records[k]
        if rec.culled:
            return
        older = [o for o in self.order[: -c.min_age_keyframes - 1] if not self.records[o].culled]
        if not older:
            return
        P = self.graph.poses(older + [k])
        if k not in P:
            return
        lim = c.cull_translation * max(rec.median_depth, 0.3)
        kept = [o for o in older if o in P]
        if not kept:
            return
        dt, dr = _deltas(P[k], [P[o] for o in kept])
        if ((dt < lim) & (dr < c.cull_rotation_deg)).any():
            rec.orb = rec.descriptor = rec.loop_level = None
            rec.culled = True
            self._view.pop(k, None)
            self.db.remove(k)
            self.culled += 1

    def summary(self) -> dict:
        return {
            "closures": len(self.closures),
            "optimised": sum(lc.optimised for lc in self.closures),
            "rejected_candidates": self.rejected,
            "not_revisits": self.not_revisits,
            "culled_keyframes": self.culled,
            "kept_keyframes": sum(1 for r in self.records.values() if not r.culled),
        }
