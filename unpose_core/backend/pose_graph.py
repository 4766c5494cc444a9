"""Geometric pose graph over keyframe poses ``T_object_camera``, optimised with GTSAM.

Edge (i, j) holds verified 3D matches ``X_i <-> X_j`` (camera frames i and j). Its cost is the
point residual ``r = T_i X_i - T_j X_j`` (object frame; same norm as ``X_i - T_ij X_j`` of the paper)
of every match, whitened by the per-match variance ``w(q, C, sigma) = sigma^2 / (q C)`` and Huber-robust:
``E = sum_m rho(||r_m|| sqrt(q_m C_m) / sigma)``. Matches with ``q < q_min`` or ``C < c_min`` are
dropped; ``C`` is the product of the prior's certainty at the two pixels (1 on real frames), so
uncertain prior pixels count less.

Why ``gtsam.CustomFactor`` with point residuals rather than ``BetweenFactorPose3``: a between factor
needs one relative pose and a Gaussian around it, which loses the per-match Huber (one bad match region
of an edge is down-weighted on its own here) and the per-match certainty weighting the design asks for.
One factor per edge keeps the Python callbacks few (residuals and analytic Jacobians are vectorised
over the edge's matches). The Huber loss is solved by iteratively reweighted least squares: per round
the Huber weights are frozen from the current poses and GTSAM's Levenberg-Marquardt (or Gauss-Newton;
sparse multifrontal Cholesky) solves the weighted problem; a few rounds reach the M-estimator's fixed
point. Keeping the weights frozen inside one solve keeps GTSAM's error and linearisation consistent.

Geometric (ICP) edges carry the target's surface normals ``n_i`` (camera i) and use the
point-to-plane residual ``r = (R_i n_i) . (T_i X_i - T_j X_j)`` instead: one scalar per match, so a
pair of overlapping depth clouds constrains the poses without needing the matched points to be the
same surface point (ICP's nearest neighbours are not), only on the same surface.

A node may also carry a pose prior (``gtsam.PriorFactorPose3``): an independent guess of its pose,
such as an arm-mounted camera's forward kinematics through TF, weighted by its standard deviations.

Fixed nodes (the prior's virtual views and the first real keyframe) are constants, not variables, so
they cannot move at all; factors to them are unary.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import gtsam
import numpy as np

from unpose_core.backend.errors import BackendError
from unpose_core.backend.residuals import huber_rho, huber_weight, residuals, whitened

if TYPE_CHECKING:
    from collections.abc import Collection

    from unpose_core.backend.matching import Correspondences
    from unpose_core.interfaces import FloatArray

log = logging.getLogger(__name__)

EdgeKind = Literal["odometry", "loop", "prior", "manual", "icp"]


@dataclass(frozen=True)
class Edge:
    """Verified matches between keyframes ``i`` and ``j`` (inliers only)."""

    i: int
    j: int
    X_i: FloatArray
    """(M, 3) points in camera i."""
    X_j: FloatArray
    """(M, 3) the same points in camera j."""
    q: FloatArray
    """(M,) matcher confidence."""
    certainty: FloatArray
    """(M,) prior certainty of the match, ``C_i * C_j`` (1 between real frames)."""
    T_i_j: FloatArray
    """(4, 4) relative transform the matches were verified with (``X_i = T_i_j X_j``)."""
    kind: EdgeKind = "odometry"
    normals_i: FloatArray | None = None
    """(M, 3) unit surface normals at ``X_i`` (camera i): the edge's residuals are point-to-plane."""

    def __post_init__(self) -> None:
        """Reject edges whose arrays disagree (a mismatch would only show inside the solver)."""
        m = len(self.q)
        shapes = [np.shape(self.X_i), np.shape(self.X_j), np.shape(self.certainty)]
        if self.normals_i is not None:
            shapes.append(np.shape(self.normals_i))
        if any(sh[0] != m for sh in shapes) or np.shape(self.X_i)[1:] != (3,) or np.shape(self.X_j)[1:] != (3,):
            msg = f"edge ({self.i}, {self.j}) arrays disagree: {shapes} for {m} matches"
            raise BackendError(msg)

    @property
    def point_to_plane(self) -> bool:
        """Residuals along the normals (ICP edges) rather than full 3D (feature matches)."""
        return self.normals_i is not None

    @classmethod
    def from_correspondences(cls, i: int, j: int, c: Correspondences, kind: EdgeKind = "odometry") -> Edge:
        """The inliers of ``c`` (a = keyframe i, b = keyframe j)."""
        m = c.inliers
        return cls(i, j, c.X_a[m], c.X_b[m], c.q[m], c.certainty_a[m] * c.certainty_b[m], c.T_a_b, kind)

    def __len__(self) -> int:
        """Number of matches."""
        return len(self.q)


@dataclass(frozen=True)
class PoseGraphConfig:
    """Residual weighting and optimiser settings."""

    sigma_m: float = 0.004
    """Standard deviation of a match's 3D point residual at q = C = 1, metres."""
    q_min: float = 0.1
    """Drop matches less confident than this."""
    c_min: float = 0.2
    """Drop matches where the prior's certainty is below this."""
    huber_k: float = 2.0
    """Huber threshold on the whitened residual (in sigmas)."""
    irls_rounds: int = 4
    """Rounds of Huber reweighting (each one GTSAM solve)."""
    max_iterations: int = 30
    """Optimiser iterations per round."""
    relative_error_tol: float = 1e-7
    optimizer: Literal["levenberg_marquardt", "gauss_newton"] = "levenberg_marquardt"
    max_matches_per_edge: int = 300
    """Keep at most this many matches per edge (the most confident; bounds the cost per factor)."""
    min_matches_per_edge: int = 3
    """An edge with fewer usable matches is ignored."""


@dataclass(frozen=True)
class PoseGraphResult:
    """Refined poses and what the optimisation did."""

    poses: dict[int, FloatArray]
    """Keyframe id -> refined ``T_object_camera`` (every node, fixed ones unchanged)."""
    initial_error: float
    """Robust cost ``sum rho`` at the initial poses."""
    final_error: float
    """Robust cost at the refined poses."""
    initial_rmse_m: float
    """RMS point residual over all used matches before, metres."""
    final_rmse_m: float
    """RMS point residual after, metres."""
    iterations: int
    """Optimiser iterations, summed over the reweighting rounds."""
    seconds: float
    num_edges: int
    num_residuals: int
    fixed: tuple[int, ...]
    """Ids of the nodes held fixed."""
    skipped: tuple[int, ...] = ()
    """Free nodes left unchanged because no edge path ties them to a fixed node."""


@dataclass(frozen=True)
class PosePrior:
    """An independent guess of one node's pose and how far to trust it."""

    T_object_camera: FloatArray
    rotation_sigma_rad: float
    translation_sigma_m: float

    def factor(self, node_id: int) -> gtsam.PriorFactorPose3:
        """The GTSAM factor on node ``node_id`` (tangent order rotation, then translation)."""
        sigmas = np.array([self.rotation_sigma_rad] * 3 + [self.translation_sigma_m] * 3)
        return gtsam.PriorFactorPose3(gtsam.symbol("k", node_id), gtsam.Pose3(self.T_object_camera),
                                      gtsam.noiseModel.Diagonal.Sigmas(sigmas))


@dataclass
class _Prepared:
    edge: Edge
    X_i: FloatArray
    X_j: FloatArray
    base: FloatArray
    """(M,) sqrt(q C) / sigma: whitening before Huber."""
    n_i: FloatArray | None = None
    """(M, 3) normals in camera i (point-to-plane edges)."""


@dataclass
class PoseGraph:
    """Keyframe poses (nodes) and match edges; :meth:`optimize` refines the free nodes in place."""

    config: PoseGraphConfig = field(default_factory=PoseGraphConfig)
    poses: dict[int, FloatArray] = field(default_factory=dict)
    fixed: set[int] = field(default_factory=set)
    edges: list[Edge] = field(default_factory=list)
    priors: dict[int, PosePrior] = field(default_factory=dict)

    def add_prior(self, node_id: int, prior: PosePrior) -> None:
        """Give an existing node a pose prior (replacing any earlier one)."""
        if node_id not in self.poses:
            msg = f"prior on unknown node {node_id}"
            raise BackendError(msg)
        self.priors[node_id] = prior

    def add_node(self, node_id: int, T_object_camera: FloatArray, *, fixed: bool = False) -> None:
        """Add (or reset) a node."""
        T = np.asarray(T_object_camera, np.float64)
        if T.shape != (4, 4):
            msg = f"pose of node {node_id} must be 4x4, got {T.shape}"
            raise BackendError(msg)
        self.poses[node_id] = T.copy()
        if fixed:
            self.fixed.add(node_id)
        else:
            self.fixed.discard(node_id)

    def add_edge(self, edge: Edge) -> None:
        """Add an edge between two existing nodes."""
        for n in (edge.i, edge.j):
            if n not in self.poses:
                msg = f"edge ({edge.i}, {edge.j}) refers to unknown node {n}"
                raise BackendError(msg)
        if edge.i == edge.j:
            msg = f"self edge on node {edge.i}"
            raise BackendError(msg)
        self.edges.append(edge)

    def neighbours(self, node_id: int) -> set[int]:
        """Nodes sharing an edge with ``node_id``."""
        out = {e.j for e in self.edges if e.i == node_id} | {e.i for e in self.edges if e.j == node_id}
        out.discard(node_id)
        return out

    # --- optimisation -------------------------------------------------------------------------
    def _prepare(self) -> list[_Prepared]:
        cfg = self.config
        out = []
        for e in self.edges:
            if e.i in self.fixed and e.j in self.fixed:
                continue  # nothing to optimise between two constants
            keep = (e.q >= cfg.q_min) & (e.certainty >= cfg.c_min)
            idx = np.nonzero(keep)[0]
            if len(idx) > cfg.max_matches_per_edge:
                w = (e.q * e.certainty)[idx]
                idx = idx[np.argsort(-w, kind="stable")[: cfg.max_matches_per_edge]]
            if len(idx) < cfg.min_matches_per_edge:
                continue
            base = np.sqrt(e.q[idx] * e.certainty[idx]) / cfg.sigma_m
            out.append(_Prepared(e, e.X_i[idx], e.X_j[idx], base, None if e.normals_i is None else e.normals_i[idx]))
        return out

    def _anchored(self, prepared: list[_Prepared]) -> set[int]:
        """Free nodes connected (through used edges) to a fixed node or to a node with a prior."""
        adj: dict[int, set[int]] = {}
        for p in prepared:
            adj.setdefault(p.edge.i, set()).add(p.edge.j)
            adj.setdefault(p.edge.j, set()).add(p.edge.i)
        seen = set(self.fixed) | set(self.priors)  # a prior places a node on its own
        stack = list(seen)
        while stack:
            n = stack.pop()
            for m in adj.get(n, ()):
                if m not in seen:
                    seen.add(m)
                    stack.append(m)
        return seen - self.fixed

    @staticmethod
    def _residuals(p: _Prepared, poses: dict[int, FloatArray]) -> FloatArray:
        """(M, 3) point residuals, or (M, 1) point-to-plane ones."""
        return residuals(p.X_i, p.X_j, p.n_i, poses[p.edge.i], poses[p.edge.j])

    def _cost(self, prepared: list[_Prepared], poses: dict[int, FloatArray]) -> tuple[float, float, int]:
        """Robust cost, RMS residual (m) and residual count."""
        total, sq, n = 0.0, 0.0, 0
        for p in prepared:
            r = self._residuals(p, poses)
            d = np.linalg.norm(r, axis=1)
            total += float(huber_rho(d * p.base, self.config.huber_k).sum())
            sq += float((d * d).sum())
            n += len(d)
        return total, float(np.sqrt(sq / max(n, 1))), n

    def _factor(self, p: _Prepared, s: FloatArray, free: set[int], poses: dict[int, FloatArray]) -> gtsam.CustomFactor:
        """One CustomFactor with the whitened, Huber-weighted residuals of an edge (point or point-to-plane)."""
        i, j = p.edge.i, p.edge.j
        keys = [gtsam.symbol("k", n) for n in (i, j) if n in free]
        consts = {n: poses[n] for n in (i, j) if n not in free}

        def pose_of(n: int, values: gtsam.Values) -> FloatArray:
            return consts[n] if n in consts else values.atPose3(gtsam.symbol("k", n)).matrix()

        def error(_f: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
            r, Ji, Jj = whitened(p.X_i, p.X_j, p.n_i, pose_of(i, values), pose_of(j, values), s,
                                 jacobians=H is not None)
            if H is not None:
                slots = [J for n, J in ((i, Ji), (j, Jj)) if n in free and J is not None]
                for k, J in enumerate(slots):
                    H[k] = J
            return r

        dim = len(s) if p.n_i is not None else 3 * len(s)
        return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(dim), keys, error)

    def _solve(self, graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values) -> tuple[gtsam.Values, int]:
        cfg = self.config
        if cfg.optimizer == "gauss_newton":
            gn = gtsam.GaussNewtonParams()
            gn.setMaxIterations(cfg.max_iterations)
            gn.setRelativeErrorTol(cfg.relative_error_tol)
            opt: gtsam.NonlinearOptimizer = gtsam.GaussNewtonOptimizer(graph, initial, gn)
        else:
            lm = gtsam.LevenbergMarquardtParams()
            lm.setMaxIterations(cfg.max_iterations)
            lm.setRelativeErrorTol(cfg.relative_error_tol)
            opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, lm)
        result = opt.optimize()
        return result, int(opt.iterations())

    def within(self, node_id: int, hops: int) -> set[int]:
        """Nodes at most ``hops`` edges from ``node_id`` (itself included)."""
        adj: dict[int, set[int]] = {}
        for e in self.edges:
            adj.setdefault(e.i, set()).add(e.j)
            adj.setdefault(e.j, set()).add(e.i)
        seen, frontier = {node_id}, {node_id}
        for _ in range(max(hops, 0)):
            frontier = {m for n in frontier for m in adj.get(n, ())} - seen
            seen |= frontier
        return seen

    def optimize(self, only: Collection[int] | None = None) -> PoseGraphResult:
        """Refine every free node tied to a fixed one; updates :attr:`poses` and returns them.

        ``only``: refine just these nodes (a local window); every other node is held where it is,
        as a constant, so the solve costs what the window's edges cost.
        """
        t0 = time.perf_counter()
        if not self.fixed:
            msg = "the pose graph has no fixed node (add the prior views or fix the first real keyframe)"
            raise BackendError(msg)
        cfg = self.config
        prepared = self._prepare()
        anchored = self._anchored(prepared)
        free = anchored if only is None else anchored & set(only)
        skipped = tuple(sorted(set(self.poses) - self.fixed - anchored))
        if skipped:
            log.info("pose graph: nodes %s have no edge path to a fixed node; left unchanged", skipped)
        prepared = [p for p in prepared if (p.edge.i in free or p.edge.j in free)]
        e0, rmse0, n_res = self._cost(prepared, self.poses)
        poses = {k: v.copy() for k, v in self.poses.items()}
        iterations = 0
        priors = {n: pr for n, pr in self.priors.items() if n in free}
        if free and (prepared or priors):
            for _ in range(max(cfg.irls_rounds, 1)):
                graph = gtsam.NonlinearFactorGraph()
                for n, pr in priors.items():
                    graph.add(pr.factor(n))
                for p in prepared:
                    d = np.linalg.norm(self._residuals(p, poses), axis=1) * p.base
                    s = p.base * np.sqrt(huber_weight(d, cfg.huber_k))
                    graph.add(self._factor(p, s, free, poses))
                initial = gtsam.Values()
                for n in free:
                    initial.insert(gtsam.symbol("k", n), gtsam.Pose3(poses[n]))
                values, its = self._solve(graph, initial)
                iterations += its
                change = 0.0
                for n in free:
                    T = values.atPose3(gtsam.symbol("k", n)).matrix()
                    change = max(change, float(np.abs(T - poses[n]).max()))
                    poses[n] = T
                if change < 1e-7:  # the Huber weights no longer move the solution
                    break
        e1, rmse1, _ = self._cost(prepared, poses)
        self.poses = poses
        return PoseGraphResult({k: v.copy() for k, v in poses.items()}, e0, e1, rmse0, rmse1, iterations,
                               time.perf_counter() - t0, len(prepared), n_res, tuple(sorted(self.fixed)), skipped)
