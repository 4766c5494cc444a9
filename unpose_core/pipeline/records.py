"""The typed records that flow between the stages: what the node graph's topics carry.

In process, :class:`~unpose_core.pipeline.session.ObjectSession` hands them from stage to stage;
in the node graph, ``unpose_ros/nodes/messages.py`` converts each to and from its message.
Poses: ``T_a_b`` maps points from frame b to frame a (see :mod:`unpose_core.interfaces`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from unpose_core.gaussians.field import GaussianArrays
    from unpose_core.gaussians.keyframe import Keyframe
    from unpose_core.interfaces import Float32Array, FloatArray
    from unpose_core.prior.alignment import AlignmentResult
    from unpose_core.tracking import TrackResult

FIRST_KEYFRAME_ID = 0
"""The real first view of an object; its prior views are ids 1..k."""
CANDIDATE_ID_BIT = 1 << 31
"""Later real keyframes get ids with this bit set (see :func:`candidate_keyframe_id`)."""


def candidate_keyframe_id(stamp_ns: int) -> int:
    """Id of a real keyframe taken at ``stamp_ns``: high bit set, milliseconds below it.

    Candidates get ids from their stamp so that a restarted process never reuses one (unique for
    24 days of stamps) and both wirings give the same frame the same id.
    """
    return CANDIDATE_ID_BIT | ((stamp_ns // 1_000_000) % CANDIDATE_ID_BIT)


def is_real_keyframe(keyframe_id: int) -> bool:
    """Real keyframes are the first view (id 0) and the stamp-based candidate ids."""
    return keyframe_id == FIRST_KEYFRAME_ID or keyframe_id >= CANDIDATE_ID_BIT


@dataclass(frozen=True)
class InitialKeyframes:
    """What the prior stage makes of a first view: the real keyframe and the aligned prior views."""

    ok: bool
    """False when the view cannot start a model (too few valid pixels)."""
    reason: str
    """Why not ok, or why the prior was not used; empty otherwise."""
    real: Keyframe | None
    virtual: tuple[Keyframe, ...]
    """Aligned prior views (empty without a prior or when alignment failed); ids 1..k."""
    alignment: AlignmentResult | None
    T_camera_object: FloatArray
    """(4, 4) pose of the object frame in the first camera."""
    seconds_prior: float = 0.0
    seconds_alignment: float = 0.0


@dataclass(frozen=True)
class KeyframeCandidate:
    """A real view that tracking proposes to fuse, at the pose it tracked."""

    object_id: int
    keyframe_id: int
    stamp_ns: int
    keyframe: Keyframe
    """Images and ``T_object_camera`` (the tracked pose)."""
    registered: bool = False
    """The pose came from global registration (not frame-to-frame tracking)."""
    T_object_camera_guess: FloatArray | None = None
    """Independent guess of the pose (odometry, forward kinematics through TF), if any."""
    reason: str = ""
    """Why the policy asked for it (``new_side``, ``measured_share``, ``requested``)."""


@dataclass(frozen=True)
class Verdict:
    """The backend's answer to a candidate."""

    accepted: bool
    reason: str
    """``accepted`` or why not: ``too_few_points``, ``geometry``, ``colour``, ``guess_deviation``,
    ``keyframe_limit``, ``duplicate``, ``no_model``."""
    explained_share: float = float("nan")
    colour_agreement: float = float("nan")


@dataclass(frozen=True)
class ModelRecord:
    """A versioned Gaussian field of one object, with how much each Gaussian is trusted."""

    object_id: int
    version: int
    arrays: GaussianArrays
    trust: Float32Array | None
    """(N,) per Gaussian: 1 = measured by a real keyframe, ``prior_point_weight`` = only guessed;
    None = 1 everywhere (a model restored without its keyframes)."""
    stamp_ns: int = 0
    keyframe_ids: tuple[int, ...] = ()
    """Every keyframe fused into the field (real and virtual)."""


@dataclass(frozen=True)
class KeyframePosesRecord:
    """One object's keyframe poses after the pose graph (fixed = prior views and the first view)."""

    object_id: int
    graph_version: int
    poses: dict[int, FloatArray]
    """keyframe id -> T_object_camera."""
    fixed: frozenset[int] = frozenset()
    stamp_ns: int = 0
    """Stamp of the object's first view (the object frame is the first camera's there)."""

    @property
    def real(self) -> dict[int, FloatArray]:
        """Poses of the real keyframes only."""
        return {k: T for k, T in self.poses.items() if is_real_keyframe(k)}


@dataclass(frozen=True)
class RelocalizationRequest:
    """A frame in which tracking lost the object: the backend looks it up in its keyframes."""

    object_id: int
    stamp_ns: int
    keyframe: Keyframe
    """The frame's images (``T_object_camera`` is the failed estimate, not used)."""


@dataclass(frozen=True)
class RelocalizationAnswer:
    """The backend's pose hint for the frame of a request (same ``stamp_ns``)."""

    object_id: int
    stamp_ns: int
    T_camera_object: FloatArray


@dataclass(frozen=True)
class TrackOutcome:
    """What the tracking stage makes of one frame for one object."""

    result: TrackResult
    candidate: KeyframeCandidate | None = None
    """Set when the keyframe policy proposes this frame."""
    request: RelocalizationRequest | None = None
    """Set when the object is lost and a relocalization is due."""
    measured_share: float = float("nan")
    notes: tuple[str, ...] = field(default_factory=tuple)
    verdict: Verdict | None = None
    """In process: the backend's verdict on :attr:`candidate` (the graph reports it on ``~/stats``)."""
