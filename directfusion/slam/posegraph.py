"""SE(3) pose-graph optimisation (local mapping windows and global optimisation after loop closure).

Nodes are keyframe poses ``T_world_kf``; an edge ``(i, j)`` measures the relative pose
``Z_ij ≈ T_i⁻¹ T_j`` (``T_kfi_kfj``) with a 6x6 information matrix over the tangent
``(v, ω)`` (translation first, CONVENTIONS.md). The cost is

    Σ_edges ρ( r_ijᵀ Λ_ij r_ij ),   r_ij = log( Z_ij⁻¹ T_i⁻¹ T_j )

minimised over right perturbations ``T_i ← T_i exp(δ_i)`` with scipy's sparse trust-region solver;
gauge freedom is removed by holding chosen nodes fixed (by default the first one).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from directfusion.geometry import inv_T, orthonormalise, se3_exp, se3_log

log = logging.getLogger(__name__)

__all__ = ["Edge", "PoseGraph", "PoseGraphResult"]


@dataclass
class Edge:
    i: int
    j: int
    T_i_j: np.ndarray  # measured relative pose, (4, 4)
    information: np.ndarray  # (6, 6), tangent order (v, w)
    kind: str = "odometry"  # odometry | local | loop
    robust: bool = False  # Cauchy loss on this edge (loop closures)

    # An edge is optimised in every window that reaches it (a keyframe's edges in up to
    # ``optimise_window`` local optimisations, then in each loop closure's), so what the solvers
    # derive from its measurement alone is derived once.
    @cached_property
    def T_j_i(self) -> np.ndarray:
        """The measurement's inverse ``Z⁻¹`` (the residual is ``log(Z⁻¹ T_i⁻¹ T_j)``)."""
        return inv_T(self.T_i_j)

    @cached_property
    def whitening(self) -> np.ndarray:
        """``Lᵀ`` of the information's Cholesky factor ``L Lᵀ``: ``Lᵀ r`` is the whitened residual."""
        return np.linalg.cholesky(self.information + 1e-12 * np.eye(6)).T


@dataclass
class PoseGraphResult:
    poses: dict[int, np.ndarray]
    initial_cost: float
    final_cost: float
    iterations: int
    edge_errors: list[tuple[int, int, str, float, float]] = field(default_factory=list)  # i, j, kind, trans m, rot deg


class PoseGraph:
    """A set of SE(3) nodes and relative-pose edges; see the module docstring."""

    def __init__(self) -> None:
        self.nodes: dict[int, np.ndarray] = {}
        self.edges: list[Edge] = []

    def add_node(self, node_id: int, T_world_node: np.ndarray) -> None:
        self.nodes[int(node_id)] = np.asarray(T_world_node, dtype=np.float64).copy()

    def add_edge(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray | float = 1.0,
                 kind: str = "odometry", robust: bool = False) -> None:
        if i not in self.nodes or j not in self.nodes:
            raise KeyError(f"edge ({i}, {j}) names an unknown node")
        info = np.asarray(information, dtype=np.float64)
        if info.ndim == 0:
            info = np.eye(6) * float(info)
        if info.shape != (6, 6):
            raise ValueError(f"information must be 6x6, got {info.shape}")
        self.edges.append(Edge(int(i), int(j), np.asarray(T_i_j, dtype=np.float64), info, kind, robust))

    # ------------------------------------------------------------------------------------------
    def residuals(self, poses: dict[int, np.ndarray] | None = None) -> np.ndarray:
        """Whitened residuals ``(E, 6)`` of every edge at ``poses`` (default: the current nodes)."""
        poses = self.nodes if poses is None else poses
        self._prepare()
        return self._whitened(
            np.stack([poses[e.i] for e in self.edges]), np.stack([poses[e.j] for e in self.edges])
        )

    def _prepare(self) -> None:
        self._Zinv = np.stack([e.T_j_i for e in self.edges])
        self._sqrt_info = np.stack([e.whitening for e in self.edges])

    def _whitened(self, Ti: np.ndarray, Tj: np.ndarray) -> np.ndarray:
        Zinv = self._Zinv
        err = se3_log(Zinv @ inv_T(Ti) @ Tj)  # (E, 6)
        return np.einsum("eab,eb->ea", self._sqrt_info, err)

    def optimize(self, fixed: list[int] | None = None, max_iterations: int = 50,
                 loop_scale: float = 1.0) -> PoseGraphResult:
        """Optimise all non-fixed nodes in place; returns the new poses and costs.

        ``fixed`` defaults to the smallest node id. Robust (loop) edges use a Cauchy loss whose
        scale is ``loop_scale`` in whitened units, so a wrong loop closure cannot drag the graph far.
        """
        if not self.edges:
            return PoseGraphResult(dict(self.nodes), 0.0, 0.0, 0)
        ids = sorted(self.nodes)
        fixed_set = set(fixed) if fixed is not None else {ids[0]}
        free = [n for n in ids if n not in fixed_set]
        col = {n: k for k, n in enumerate(free)}
        base = {n: self.nodes[n] for n in ids}
        E = len(self.edges)
        self._prepare()
        robust = np.array([e.robust for e in self.edges])
        ii = [e.i for e in self.edges]
        jj = [e.j for e in self.edges]

        def poses_of(x: np.ndarray) -> dict[int, np.ndarray]:
            out = dict(base)
            if free:
                d = se3_exp(x.reshape(-1, 6))
                for n, k in col.items():
                    out[n] = base[n] @ d[k]
            return out

        def fun(x: np.ndarray) -> np.ndarray:
            P = poses_of(x)
            r = self._whitened(np.stack([P[i] for i in ii]), np.stack([P[j] for j in jj]))
            if robust.any():
                # Cauchy: rho(s) = c² log(1 + s/c²); scale residual rows so that |r'|² = rho(|r|²)
                s = (r[robust] ** 2).sum(1)
                c2 = loop_scale**2
                w = np.sqrt(c2 * np.log1p(s / c2) / np.maximum(s, 1e-300))
                r[robust] *= w[:, None]
            return r.ravel()

        if not free:
            r0 = fun(np.zeros(0))
            c = 0.5 * float(r0 @ r0)
            return PoseGraphResult(dict(base), c, c, 0)
        from scipy.optimize import least_squares  # heavy (~0.6 s): the reference solver only
        from scipy.sparse import lil_matrix

        sparsity = lil_matrix((E * 6, len(free) * 6), dtype=np.int8)
        for k, e in enumerate(self.edges):
            for n in (e.i, e.j):
                if n in col:
                    sparsity[k * 6:(k + 1) * 6, col[n] * 6:(col[n] + 1) * 6] = 1
        x0 = np.zeros(len(free) * 6)
        r0 = fun(x0)
        sol = least_squares(fun, x0, jac_sparsity=sparsity, method="trf", x_scale="jac",
                            max_nfev=max_iterations, xtol=1e-10, ftol=1e-10, gtol=1e-10)
        new = poses_of(sol.x)
        for n in free:
            new[n] = orthonormalise(new[n])  # accumulated increments drift from a rotation
        self.nodes.update(new)
        errs = []
        raw = se3_log(self._Zinv @ inv_T(np.stack([new[i] for i in ii])) @ np.stack([new[j] for j in jj]))
        for k, e in enumerate(self.edges):
            errs.append((e.i, e.j, e.kind, float(np.linalg.norm(raw[k, :3])), float(np.degrees(np.linalg.norm(raw[k, 3:])))))
        res = PoseGraphResult(dict(new), 0.5 * float(r0 @ r0), float(sol.cost), int(sol.nfev), errs)
        log.debug("pose graph: %d nodes, %d edges, cost %.4g -> %.4g in %d evaluations",
                  len(ids), E, res.initial_cost, res.final_cost, res.iterations)
        return res
