"""The backend of one object, behind one class.

Keyframe decision, keyframe insertion with odometry, loop and geometric (ICP) edges, pose-graph
optimisation and relocalization.

Typical use from a tracking session::

    backend = BackendConfig().setup()
    backend.add_virtual_keyframes(alignment.keyframes)          # fixed prior views
    decision = backend.should_add(View.from_rgbd(frame, mask), T_object_camera_estimate)
    if decision.add:
        update = backend.add_keyframe(keyframe, decision, keyframe_id=mapper_id)
        result = backend.optimize()
        mapper.update_keyframe_poses(result.poses)
    ...
    reloc = backend.relocalize(View.from_rgbd(frame, mask))     # on tracking failure
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.backend.errors import BackendError
from unpose_core.backend.icp_edges import MODEL_NODE, IcpEdgeConfig, KeyframeCloud, icp_edge, keyframe_cloud, model_edge
from unpose_core.backend.keyframes import KeyframeConfig, KeyframeDatabase, KeyframeDecision
from unpose_core.backend.matching import Matcher, SiftConfig, SiftMatcher, VerifyConfig
from unpose_core.backend.pose_graph import Edge, PoseGraph, PoseGraphConfig, PoseGraphResult, PosePrior
from unpose_core.backend.relocalization import RelocalizationConfig, RelocalizationResult, relocalize
from unpose_core.backend.retrieval import RetrievalConfig
from unpose_core.backend.rigid import pose_error

if TYPE_CHECKING:
    from collections.abc import Iterable, Sequence

    from unpose_core.backend.views import KeyframeLike, View
    from unpose_core.interfaces import FloatArray

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopConfig:
    """Loop closure by retrieval and geometric verification."""

    top_k: int = 3
    """Retrieved candidates verified per new keyframe."""
    exclude_recent: int = 3
    """Never close a loop to the last few real keyframes (they are odometry neighbours)."""
    min_inliers: int = 20
    """Verified matches needed for a loop edge."""
    min_score: float = 0.0
    """Retrieval score below which a candidate is not verified."""
    max_rotation_deg: float = 45.0
    """Reject a loop whose relative rotation disagrees with the current estimate by more (gross
    outliers from repeated texture; drift over one object orbit stays well below)."""
    max_translation_m: float = 0.15
    """Same for the relative translation."""
    settled_deg: float = 0.5
    """In a large graph a loop edge is first solved in the new keyframe's window (its loop partners are
    in it); only where the window's poses still disagree with the loop's measured relative pose by
    more than this rotation ...; a loop that only placed the new keyframe costs no full solve."""
    settled_m: float = 0.003
    """... or this translation does the whole graph move (a closed loop with drift to spread)."""


@dataclass(frozen=True)
class GuessPriorConfig:
    """A keyframe's independent pose guess as a pose-graph prior factor.

    The guess is odometry, or on an arm forward kinematics through TF; it is also where tracking starts.
    """

    enabled: bool = False
    """Off by default: with the geometric edges it gained 1.0 ADD AUC on LM-O at N = 16 (setting
    "estimated", per-frame, 6 seeds; within their spread) and lost 2.8 at N = 8 (README, "Geometric
    pose-graph edges"); the benchmark's odometry drifts about 1 deg and 1 cm per 10 frames."""
    rotation_sigma_deg: float = 2.0
    translation_sigma_m: float = 0.01


@dataclass(frozen=True)
class BackendConfig:
    """Everything the backend of one object needs."""

    sift: SiftConfig = field(default_factory=SiftConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    loops: LoopConfig = field(default_factory=LoopConfig)
    graph: PoseGraphConfig = field(default_factory=PoseGraphConfig)
    icp: IcpEdgeConfig = field(default_factory=IcpEdgeConfig)
    guess_prior: GuessPriorConfig = field(default_factory=GuessPriorConfig)
    relocalization: RelocalizationConfig = field(default_factory=RelocalizationConfig)
    neighbours: int = 2
    """Odometry edges of a new keyframe: to this many keyframes closest in viewing direction."""
    fix_first_real: bool = True
    """Hold the first real keyframe fixed (it defines the object frame); prior views are always fixed."""
    window_after: int = 40
    """Above this many keyframes (prior views included), the solve after a new keyframe refines only
    its neighbourhood (``window_hops``) and holds the rest: the cost of a full re-solve grows with the
    graph (0.57 s at 100 keyframes) while a new view moves little beyond its neighbours. A loop the
    window cannot settle (:attr:`LoopConfig.settled_deg`) gets a full solve. 0: always full."""
    window_hops: int = 2
    """Edges from the new keyframe to the edge of its window."""

    def setup(self, matcher: Matcher | None = None) -> Backend:
        """Build the backend (default matcher: SIFT with ``sift``)."""
        return Backend(self, matcher)


@dataclass(frozen=True)
class KeyframeUpdate:
    """What :meth:`Backend.add_keyframe` did."""

    keyframe_id: int
    edges: tuple[Edge, ...]
    """Odometry edges added (new keyframe = ``i``)."""
    loops: tuple[Edge, ...]
    """Loop edges added."""
    seconds: float
    icp: tuple[Edge, ...] = ()
    """Geometric edges added (the other keyframe = ``i``, the new one = ``j``)."""


class Backend:
    """Keyframe database + pose graph of one object."""

    def __init__(self, config: BackendConfig | None = None, matcher: Matcher | None = None) -> None:
        """Empty backend."""
        self.config = config or BackendConfig()
        c = self.config
        self.db = KeyframeDatabase(matcher or SiftMatcher(c.sift), c.keyframes, c.verify, c.retrieval)
        self.graph = PoseGraph(c.graph)
        self._real_order: list[int] = []
        self._clouds: dict[int, KeyframeCloud | None] = {}
        self._last_added: int | None = None
        self._open_loops: list[tuple[int, int, FloatArray]] = []
        """Loop edges not yet settled by a solve: (new keyframe, partner, measured ``T_new_partner``)."""

    @property
    def poses(self) -> dict[int, FloatArray]:
        """Current keyframe poses ``T_object_camera`` by id."""
        return {k: v.copy() for k, v in self.graph.poses.items()}

    def add_virtual_keyframes(self, views: Iterable[KeyframeLike], keyframe_ids: Sequence[int] | None = None,
                              ) -> list[int]:
        """Insert the prior's views as fixed keyframes.

        Ids come from ``keyframe_ids`` (e.g. the mapper's), else from the views' ``keyframe_id``
        when they have one, else the database assigns them.
        """
        ids = []
        views = list(views)
        if keyframe_ids is not None and len(keyframe_ids) != len(views):
            msg = f"{len(views)} views but {len(keyframe_ids)} keyframe ids"
            raise BackendError(msg)
        for k, v in enumerate(views):
            if not v.is_virtual:
                msg = "add_virtual_keyframes got a real keyframe; use add_keyframe"
                raise BackendError(msg)
            kid = self.db.add(v, keyframe_ids[k] if keyframe_ids is not None else getattr(v, "keyframe_id", None))
            self.graph.add_node(kid, v.T_object_camera, fixed=True)
            ids.append(kid)
        return ids

    def should_add(self, frame: View | KeyframeLike, T_object_camera_estimate: FloatArray) -> KeyframeDecision:
        """Keyframe decision for a tracked frame (see :meth:`KeyframeDatabase.should_add`)."""
        return self.db.should_add(frame, T_object_camera_estimate)

    def add_keyframe(self, keyframe: KeyframeLike, decision: KeyframeDecision | None = None,
                     keyframe_id: int | None = None, *, detect_loops: bool = True,
                     odometry_to: Sequence[int] | None = None) -> KeyframeUpdate:
        """Insert a real keyframe at its ``T_object_camera`` estimate; add odometry and loop edges.

        ``decision`` (from :meth:`should_add` on the same frame) saves extracting and matching again.
        Odometry edges go to the decision's keyframe and the keyframes closest in viewing direction
        (``neighbours`` in all), or only to ``odometry_to`` when given.
        """
        t0 = time.perf_counter()
        if keyframe.is_virtual:
            msg = "add_keyframe got a virtual keyframe; use add_virtual_keyframes"
            raise BackendError(msg)
        feats = decision.features if decision is not None else None
        kid = self.db.add(keyframe, keyframe_id, feats)
        first_real = not self._real_order
        self.graph.add_node(kid, keyframe.T_object_camera, fixed=first_real and self.config.fix_first_real)
        self._real_order.append(kid)
        if not self.graph.fixed:  # no prior and first keyframe not fixed by config: something must anchor
            self.graph.fixed.add(kid)
        edges = self._odometry_edges(kid, decision, odometry_to)
        loops = self.detect_loops(kid) if detect_loops else []
        icp = self.icp_edges(kid) if self.config.icp.enabled else []
        self._last_added = kid
        return KeyframeUpdate(kid, tuple(edges), tuple(loops), time.perf_counter() - t0, tuple(icp))

    def _cloud(self, kid: int) -> KeyframeCloud | None:
        if kid not in self._clouds:
            self._clouds[kid] = keyframe_cloud(self.db[kid].keyframe, self.config.icp)
        return self._clouds[kid]

    def add_pose_guess(self, keyframe_id: int, T_object_camera_guess: FloatArray) -> None:
        """An independent guess of a keyframe's pose as a prior factor (``guess_prior`` sets its weight)."""
        c = self.config.guess_prior
        self.graph.add_prior(keyframe_id, PosePrior(np.asarray(T_object_camera_guess, np.float64),
                                                    float(np.deg2rad(c.rotation_sigma_deg)), c.translation_sigma_m))

    def add_model_edge(self, keyframe_id: int, points: FloatArray, normals: FloatArray,
                       weights: FloatArray | None = None) -> Edge | None:
        """Join a real keyframe to the current model (object frame, fixed) at its present pose."""
        cloud = self._cloud(keyframe_id)
        if cloud is None:
            return None
        edge = model_edge(keyframe_id, cloud, self.db[keyframe_id].T_object_camera, points, normals, weights,
                          self.config.icp)
        if edge is not None:
            if MODEL_NODE not in self.graph.poses:
                self.graph.add_node(MODEL_NODE, np.eye(4), fixed=True)
            self.graph.add_edge(edge)
        return edge

    def icp_edges(self, keyframe_id: int) -> list[Edge]:
        """Add ICP edges from the keyframes (real or prior) closest in viewing direction to ``keyframe_id``."""
        cfg = self.config.icp
        entry = self.db[keyframe_id]
        cloud = self._cloud(keyframe_id)
        if cloud is None:
            return []
        edges = []
        prior = {e.keyframe_id for e in self.db if e.is_virtual} if not cfg.to_prior_views else set()
        exclude = {keyframe_id} | prior
        for other, angle in self.db.closest(entry.T_object_camera, cfg.neighbours, exclude=exclude):
            if angle > cfg.max_angle_deg:
                break
            other_cloud = self._cloud(other)
            if other_cloud is None:
                continue
            fit = icp_edge(other, other_cloud, self.db[other].T_object_camera, keyframe_id, cloud,
                           entry.T_object_camera, cfg)
            log.debug("ICP edge %d-%d (%.0f deg apart): %s", other, keyframe_id, angle, fit.reason)
            if fit.edge is not None:
                self.graph.add_edge(fit.edge)
                edges.append(fit.edge)
        return edges

    def _odometry_edges(self, kid: int, decision: KeyframeDecision | None,
                        odometry_to: Sequence[int] | None) -> list[Edge]:
        edges = self._edges_to(kid, odometry_to) if odometry_to is not None else self._nearby_edges(kid, decision)
        for e in edges:
            self.graph.add_edge(e)
        return edges

    def _edges_to(self, kid: int, others: Sequence[int]) -> list[Edge]:
        """Verified edges from ``kid`` to each of ``others`` (the caller's odometry)."""
        entry = self.db[kid]
        edges = []
        for other in others:
            c = self.db.match(entry.features, other)
            if c.ok:
                edges.append(Edge.from_correspondences(kid, other, c))
        return edges

    def _nearby_edges(self, kid: int, decision: KeyframeDecision | None) -> list[Edge]:
        """Verified edges from ``kid`` to its decision's keyframe and the closest ones by viewing direction."""
        entry = self.db[kid]
        done: set[int] = set()
        edges = []
        if decision is not None and decision.matches is not None and decision.closest_id is not None:
            done.add(decision.closest_id)
            if decision.matches.ok:
                edges.append(Edge.from_correspondences(kid, decision.closest_id, decision.matches))
        for other, _angle in self.db.closest(entry.T_object_camera, self.config.neighbours, exclude={kid}):
            if other in done or len(done) >= self.config.neighbours:
                continue
            done.add(other)
            c = self.db.match(entry.features, other)
            if c.ok:
                edges.append(Edge.from_correspondences(kid, other, c))
        return edges

    def detect_loops(self, keyframe_id: int) -> list[Edge]:
        """Retrieve, verify and add loop edges from ``keyframe_id`` to non-neighbouring keyframes."""
        cfg = self.config.loops
        entry = self.db[keyframe_id]
        recent = set(self._real_order[-(cfg.exclude_recent + 1):])
        exclude = {keyframe_id} | self.graph.neighbours(keyframe_id) | recent
        loops = []
        for other, score in self.db.retrieve(entry.features, cfg.top_k, exclude):
            if score < cfg.min_score:
                continue
            c = self.db.match(entry.features, other)
            if not c.ok or c.num_inliers < cfg.min_inliers:
                continue
            T_est = np.linalg.inv(entry.T_object_camera) @ self.db[other].T_object_camera
            dt, dr = pose_error(c.T_a_b, T_est)
            if dr > cfg.max_rotation_deg or dt > cfg.max_translation_m:
                log.debug("loop %d-%d rejected: %.1f deg / %.3f m off the estimate", keyframe_id, other, dr, dt)
                continue
            e = Edge.from_correspondences(keyframe_id, other, c, kind="loop")
            self.graph.add_edge(e)
            loops.append(e)
            self._open_loops.append((keyframe_id, other, c.T_a_b))
        return loops

    def optimize(self, *, full: bool = False) -> PoseGraphResult:
        """Optimise the pose graph; the database takes the refined poses. Give ``result.poses`` to mapping.

        In a large graph (``window_after``) only the last keyframe's neighbourhood is refined; a full
        solve follows when a loop closed since the last one is not settled by that window (drift to
        spread over the loop: :attr:`LoopConfig.settled_deg`), or when ``full`` asks for one.
        """
        c = self.config
        result = None
        if not full and self._last_added is not None and 0 < c.window_after < len(self.graph.poses):
            result = self.graph.optimize(only=self.graph.within(self._last_added, c.window_hops))
            if self._unsettled_loops(result.poses):
                result = None
        if result is None:
            result = self.graph.optimize()
        self._open_loops = []
        self.db.update_poses(result.poses)
        return result

    def _unsettled_loops(self, poses: dict[int, FloatArray]) -> bool:
        cfg = self.config.loops
        for i, j, T_measured in self._open_loops:
            if i in poses and j in poses:
                dt, dr = pose_error(T_measured, np.linalg.inv(poses[i]) @ poses[j])
                if dr > cfg.settled_deg or dt > cfg.settled_m:
                    log.debug("loop %d-%d unsettled by the window (%.2f deg / %.1f mm): full solve", i, j, dr,
                              1000 * dt)
                    return True
        return False

    def relocalize(self, frame: View | KeyframeLike) -> RelocalizationResult | None:
        """The object's pose in ``frame`` from the database alone, or None (see :mod:`.relocalization`)."""
        return relocalize(self.db, self.db.extract(frame), self.config.relocalization)
