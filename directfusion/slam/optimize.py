"""Fast SE(3) pose-graph optimisation: Gauss-Newton / Levenberg-Marquardt with analytic Jacobians.

Same problem as :meth:`directfusion.slam.posegraph.PoseGraph.optimize` (its cost, its residual
``r_ij = log(Z_ij⁻¹ T_i⁻¹ T_j)``, right perturbations ``T ← T exp(δ)``, Cauchy loss on robust
edges), solved the way a real-time back end needs it: the Jacobians are analytic, and each edge's
blocks of the normal equations are made in one compiled pass over the edges (:func:`_edge_blocks`),

    ∂r/∂δ_j = J_r⁻¹(r),    ∂r/∂δ_i = -J_r⁻¹(r) Ad(T_j⁻¹ T_i),    J_r⁻¹(r) ≈ I + ½ ad(r),

the normal equations are assembled block-sparse (solved dense up to ``_DENSE_MAX`` unknowns, a
local window or the whole graph of a short run; ``scipy.sparse`` beyond) and the Cauchy loss enters as iteratively re-weighted least squares
(``w = 1 / (1 + s / c²)``, ``s`` the whitened squared error). Analytic Jacobians and the sparse
normal equations are why this and not :meth:`PoseGraph.optimize` (scipy's trust region with
finite-difference Jacobians, two orders of magnitude slower on a local window) runs in the back
end; both reach the same optimum (tests/slam/test_mapping.py).

:func:`optimize_pose_graph` optimises the nodes ``free`` (default: all but ``fixed``) using every
edge that touches a free node; other nodes stay as they are (a local-mapping window is its
keyframes plus the fixed neighbours its edges reach).
"""

from __future__ import annotations

import logging
from typing import Iterable

import numpy as np

from directfusion.geometry import orthonormalise, se3_exp, se3_log
from directfusion.jit import kernel
from directfusion.slam.posegraph import Edge, PoseGraph, PoseGraphResult

log = logging.getLogger(__name__)

__all__ = ["optimize_pose_graph", "edge_residuals"]

# unknowns (100 free keyframes) up to which the normal equations are solved dense: on one BLAS
# thread (reconstruct runs on one, directfusion.blas) such a dense solve takes milliseconds, less
# than importing scipy.sparse for the first whole-graph optimisation of a run costs
_DENSE_MAX = 600


@kernel
def _edge_blocks(Ti, Tj, r, rw, L, w):
    """Each edge's blocks of the normal equations, ``w Jᵢᵀ Jᵢ``, ``w Jⱼᵀ Jⱼ``, ``w Jᵢᵀ Jⱼ`` ``(E, 6, 6)``
    and ``w Jᵢᵀ r̃``, ``w Jⱼᵀ r̃`` ``(E, 6)``, one pass over the edges: ``Jⱼ = L (I + ½ ad(r))`` (whitened
    first-order inverse right Jacobian of the residual ``r``), ``Jᵢ = -Jⱼ Ad(Tⱼ⁻¹ Tᵢ)`` (translation-first
    adjoint ``[[R, [t]ₓ R], [0, R]]``), ``r̃ = L r`` (``rw``), ``w`` the robust weight."""
    E = r.shape[0]
    Hii = np.empty((E, 6, 6))
    Hjj = np.empty((E, 6, 6))
    Hij = np.empty((E, 6, 6))
    gi = np.empty((E, 6))
    gj = np.empty((E, 6))
    Jr = np.empty((6, 6))
    Jj = np.empty((6, 6))
    Ad = np.zeros((6, 6))
    Ji = np.empty((6, 6))
    R = np.empty((3, 3))
    t = np.empty(3)
    for e in range(E):
        v0, v1, v2 = 0.5 * r[e, 0], 0.5 * r[e, 1], 0.5 * r[e, 2]
        w0, w1, w2 = 0.5 * r[e, 3], 0.5 * r[e, 4], 0.5 * r[e, 5]
        Jr[:] = 0.0
        for d in range(6):
            Jr[d, d] = 1.0
        for o in (0, 3):  # [w/2]x on both diagonal blocks
            Jr[o + 0, o + 1], Jr[o + 0, o + 2] = -w2, w1
            Jr[o + 1, o + 0], Jr[o + 1, o + 2] = w2, -w0
            Jr[o + 2, o + 0], Jr[o + 2, o + 1] = -w1, w0
        Jr[0, 4], Jr[0, 5] = -v2, v1  # [v/2]x top right
        Jr[1, 3], Jr[1, 5] = v2, -v0
        Jr[2, 3], Jr[2, 4] = -v1, v0
        for a in range(6):
            for b in range(6):
                s = 0.0
                for k in range(6):
                    s += L[e, a, k] * Jr[k, b]
                Jj[a, b] = s
        # Tj^-1 Ti: R = Rjᵀ Ri, t = Rjᵀ (ti - tj)
        for a in range(3):
            t[a] = Tj[e, 0, a] * (Ti[e, 0, 3] - Tj[e, 0, 3]) + Tj[e, 1, a] * (Ti[e, 1, 3] - Tj[e, 1, 3]) \
                + Tj[e, 2, a] * (Ti[e, 2, 3] - Tj[e, 2, 3])
            for b in range(3):
                R[a, b] = Tj[e, 0, a] * Ti[e, 0, b] + Tj[e, 1, a] * Ti[e, 1, b] + Tj[e, 2, a] * Ti[e, 2, b]
        for a in range(3):
            for b in range(3):
                Ad[a, b] = R[a, b]
                Ad[3 + a, 3 + b] = R[a, b]
        for b in range(3):  # [t]x R
            Ad[0, 3 + b] = -t[2] * R[1, b] + t[1] * R[2, b]
            Ad[1, 3 + b] = t[2] * R[0, b] - t[0] * R[2, b]
            Ad[2, 3 + b] = -t[1] * R[0, b] + t[0] * R[1, b]
        for a in range(6):
            for b in range(6):
                s = 0.0
                for k in range(6):
                    s += Jj[a, k] * Ad[k, b]
                Ji[a, b] = -s
        we = w[e]
        for a in range(6):
            si = 0.0
            sj = 0.0
            for k in range(6):
                si += Ji[k, a] * rw[e, k]
                sj += Jj[k, a] * rw[e, k]
            gi[e, a] = we * si
            gj[e, a] = we * sj
            for b in range(6):
                sii = 0.0
                sjj = 0.0
                sij = 0.0
                for k in range(6):
                    sii += Ji[k, a] * Ji[k, b]
                    sjj += Jj[k, a] * Jj[k, b]
                    sij += Ji[k, a] * Jj[k, b]
                Hii[e, a, b] = we * sii
                Hjj[e, a, b] = we * sjj
                Hij[e, a, b] = we * sij
    return Hii, Hjj, Hij, gi, gj


def _relative(Ti: np.ndarray, Tj: np.ndarray) -> np.ndarray:
    """``T_i⁻¹ T_j`` of poses ``(E, 4, 4)`` from the blocks (``Rᵢᵀ Rⱼ``, ``Rᵢᵀ (tⱼ - tᵢ)``): one product
    of rotations instead of an inverse and a 4x4 product."""
    Rit = Ti[:, :3, :3].transpose(0, 2, 1)
    out = np.zeros_like(Ti)
    out[:, :3, :3] = Rit @ Tj[:, :3, :3]
    out[:, :3, 3] = (Rit @ (Tj[:, :3, 3] - Ti[:, :3, 3])[:, :, None])[:, :, 0]
    out[:, 3, 3] = 1.0
    return out


def edge_residuals(Ti: np.ndarray, Tj: np.ndarray, Zinv: np.ndarray) -> np.ndarray:
    """Unwhitened residuals ``(E, 6)`` ``log(Z⁻¹ T_i⁻¹ T_j)`` of edges (poses ``(E, 4, 4)``)."""
    return se3_log(Zinv @ _relative(Ti, Tj))


def optimize_pose_graph(
    graph: PoseGraph,
    fixed: Iterable[int] | None = None,
    free: Iterable[int] | None = None,
    iterations: int = 20,
    loop_scale: float = 1.0,
    tolerance: float = 1e-9,
    edge_errors: bool = True,
) -> PoseGraphResult:
    """Optimise ``graph``'s free nodes in place (see the module docstring); returns the result.

    Args:
        graph: nodes ``{id: T_world_node}`` and edges.
        fixed: nodes held fixed (default: the smallest id, when ``free`` is not given).
        free: nodes to optimise (default: every node not in ``fixed``); only edges touching a
            free node enter the cost.
        iterations: Levenberg-Marquardt iterations at most.
        loop_scale: Cauchy scale (whitened units) of robust edges.
        tolerance: stop when the largest step component falls below it.
        edge_errors: list every edge used with its error at the result (``PoseGraphResult.edge_errors``);
            a caller that does not read them (local mapping, after every keyframe) saves the
            residuals' last evaluation.

    ``PoseGraphResult.iterations`` counts the linear solves.
    """
    ids = sorted(graph.nodes)
    fixed_set = set(int(i) for i in fixed) if fixed is not None else set()
    if free is None:
        if fixed is None and ids:
            fixed_set = {ids[0]}
        free_ids = [n for n in ids if n not in fixed_set]
    else:
        free_ids = sorted(int(n) for n in free if int(n) in graph.nodes and int(n) not in fixed_set)
    col = {n: k for k, n in enumerate(free_ids)}
    edges: list[Edge] = [e for e in graph.edges if e.i in col or e.j in col]
    if not edges or not free_ids:
        return PoseGraphResult(dict(graph.nodes), 0.0, 0.0, 0)
    E, F = len(edges), len(free_ids)
    ii = np.array([e.i for e in edges])
    jj = np.array([e.j for e in edges])
    ci = np.array([col.get(e.i, -1) for e in edges])
    cj = np.array([col.get(e.j, -1) for e in edges])
    Zinv = np.stack([e.T_j_i for e in edges])
    L = np.stack([e.whitening for e in edges])
    robust = np.array([e.robust for e in edges])
    any_robust = bool(robust.any())
    c2 = float(loop_scale) ** 2
    # the poses involved as one (N, 4, 4) array: the free nodes first (in column order), then the
    # fixed ones the edges reach; edges index it
    others = sorted((set(ii.tolist()) | set(jj.tolist())) - set(free_ids))
    order = free_ids + others
    at = {n: k for k, n in enumerate(order)}
    poses = np.stack([np.asarray(graph.nodes[n], dtype=np.float64) for n in order])
    pi = np.array([at[i] for i in ii.tolist()])
    pj = np.array([at[j] for j in jj.tolist()])
    n = 6 * F
    # where each edge's blocks go: the normal equations are assembled by one bincount over flat
    # indices (blocks of a node pair summed in edge order), not a scatter per block kind
    mi, mj = ci >= 0, cj >= 0
    both = mi & mj
    ar = np.arange(6)
    dense = n <= _DENSE_MAX

    def flat_blocks(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rr = (a[:, None, None] * 6 + ar[None, :, None]) + np.zeros((1, 1, 6), np.int64)
        cc = (b[:, None, None] * 6 + ar[None, None, :]) + np.zeros((1, 6, 1), np.int64)
        return rr.ravel(), cc.ravel()

    blocks = [flat_blocks(ci[mi], ci[mi]), flat_blocks(cj[mj], cj[mj]), flat_blocks(ci[both], cj[both]),
              flat_blocks(cj[both], ci[both])]
    rows = np.concatenate([b[0] for b in blocks])
    cols = np.concatenate([b[1] for b in blocks])
    flat = rows * n + cols
    grows = np.concatenate([(ci[mi, None] * 6 + ar).ravel(), (cj[mj, None] * 6 + ar).ravel()])

    def stack(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return P[pi], P[pj]

    def cost_of(P: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        Ti, Tj = stack(P)
        r = edge_residuals(Ti, Tj, Zinv)
        rw = (L @ r[:, :, None])[:, :, 0]
        s = (rw * rw).sum(1)
        rho = s.copy()
        if any_robust:
            rho[robust] = c2 * np.log1p(s[robust] / c2)
        return 0.5 * float(rho.sum()), r, rw, s, (Ti, Tj)

    cost0, r, rw, s, (Ti, Tj) = cost_of(poses)
    cost = cost0
    lam = 1e-4
    solves = 0
    for _ in range(int(iterations)):
        w = np.ones(E)
        if any_robust:
            w[robust] = 1.0 / (1.0 + s[robust] / c2)
        Hii, Hjj, Hij, gi, gj = _edge_blocks(Ti, Tj, r, np.ascontiguousarray(rw), L, w)
        vals = np.concatenate([Hii[mi].ravel(), Hjj[mj].ravel(), Hij[both].ravel(),
                               Hij[both].transpose(0, 2, 1).ravel()])
        g = np.bincount(grows, weights=np.concatenate([gi[mi].ravel(), gj[mj].ravel()]), minlength=n)
        if dense:
            Hd = np.bincount(flat, weights=vals, minlength=n * n).reshape(n, n)
        else:
            import scipy.sparse as sp  # heavy (~0.5 s): only graphs too large for the dense solve
            from scipy.sparse.linalg import spsolve

            Hs = sp.csc_matrix((vals, (rows, cols)), shape=(n, n))
        improved = converged = False
        for _attempt in range(6):
            if dense:
                A = Hd + lam * np.diag(np.diag(Hd) + 1e-9)
                try:
                    delta = -np.linalg.solve(A, g)
                except np.linalg.LinAlgError:
                    delta = -np.linalg.lstsq(A, g, rcond=None)[0]
            else:
                dg = Hs.diagonal()
                A = Hs + sp.diags(lam * (dg + 1e-9))
                delta = -spsolve(A.tocsc(), g)
            solves += 1
            if not np.all(np.isfinite(delta)):
                lam *= 10
                continue
            D = se3_exp(delta.reshape(F, 6))
            trial = poses.copy()
            trial[:F] = poses[:F] @ D
            c_new, r_new, rw_new, s_new, T_new = cost_of(trial)
            if c_new <= cost:
                converged = cost - c_new <= 1e-6 * max(cost, 1e-30)
                poses, cost, r, rw, s, (Ti, Tj) = trial, c_new, r_new, rw_new, s_new, T_new
                lam = max(lam * 0.1, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or converged or float(np.abs(delta).max()) < tolerance:
            break
    poses[:F] = orthonormalise(poses[:F])  # the free rotations drift from accumulated increments
    graph.nodes.update({node: poses[k].copy() for k, node in enumerate(free_ids)})
    errs = []
    if edge_errors:
        Ti, Tj = stack(poses)
        raw = edge_residuals(Ti, Tj, Zinv)
        et = np.linalg.norm(raw[:, :3], axis=1).tolist()
        er = np.degrees(np.linalg.norm(raw[:, 3:], axis=1)).tolist()
        errs = [(e.i, e.j, e.kind, et[k], er[k]) for k, e in enumerate(edges)]
    log.debug("pose graph: %d free nodes, %d edges, cost %.4g -> %.4g in %d solves", F, E, cost0, cost, solves)
    return PoseGraphResult(dict(graph.nodes), cost0, cost, solves, errs)
