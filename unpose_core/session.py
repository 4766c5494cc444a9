"""One object's whole pipeline: prior -> alignment -> field -> mapping, then tracking and new keyframes.

Usage::

    session = SessionConfig().setup()
    report = session.initialize(frame, mask)          # first view: model from the prior + observation
    result = session.track(next_frame, next_mask)     # pose; new views become keyframes

It only ever sees the frames handed to it, in order, so the offline benchmark and the ROS nodes run
the same code. The node graph splits the same steps across processes: ``build_initial_keyframes``
is the prior node's part, the mapper the mapping node's, the tracker the tracking node's.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from unpose_core.errors import UnposeError
from unpose_core.gaussians.field import GaussianField
from unpose_core.gaussians.mapping import Keyframe, MappingConfig, Mapper
from unpose_core.geometry.pointcloud import backproject
from unpose_core.prior.alignment import AlignmentConfig, AlignmentResult, align_prior
from unpose_core.prior.interface import PriorInput
from unpose_core.tracking import ObjectModel, TrackerConfig, TrackingState, TrackResult
from unpose_core.tracking.observation import clean_depth

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.interfaces import FloatArray, RgbdFrame
    from unpose_core.prior.interface import MultiViewPrior
    from unpose_core.tracking import Tracker

log = logging.getLogger(__name__)

SESSION_FILE_VERSION = 1


class SessionError(UnposeError):
    """The session cannot do what was asked (not initialised, unusable first view, bad files)."""


@dataclass(frozen=True)
class SessionConfig:
    """Everything one object's pipeline needs; the defaults run on a CPU."""

    prior: Literal["embedded", "none"] = "embedded"
    """Multi-view prior: the embedded geometric completion, or none (observation only). A custom
    :class:`~unpose_core.prior.interface.MultiViewPrior` (e.g. Wonder3D) goes to :meth:`setup`."""
    use_uncertainty: bool = True
    """Weight the prior's pixels by their certainty C; False = C = 1 (the paper's ablation)."""
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    mapping: MappingConfig = field(default_factory=lambda: MappingConfig(init_budget=12_000, densify_budget=4_000))
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    init_iterations: int = 40
    """Mapping steps after the first view and its prior views."""
    keyframe_iterations: int = 20
    """Mapping steps after each new real keyframe."""
    keyframe_window: int | None = None
    """Keyframes the steps after a new keyframe cycle over (None = all)."""
    auto_keyframes: bool = True
    """``track`` adds a well-tracked frame as a keyframe when it shows a new side of the object."""
    keyframe_min_angle_deg: float = 30.0
    """A new side: its viewing direction is this far from every real keyframe's."""
    keyframe_min_score: float = 0.5
    """Only frames tracked at least this well become keyframes."""
    model_min_opacity: float = 0.5
    """Gaussians at least this opaque make the tracking model's points."""
    model_max_points: int = 6000
    seed: int = 0

    def setup(self, prior: MultiViewPrior | None = None) -> ObjectSession:
        """Build a session; ``prior`` overrides ``self.prior``."""
        return ObjectSession(self, prior)


@dataclass(frozen=True)
class InitialKeyframes:
    """What the first view yields before mapping: the real keyframe and the aligned prior views."""

    ok: bool
    """False when the view cannot start a model (too few valid pixels)."""
    reason: str
    """Why not ok, or why the prior was not used; empty otherwise."""
    real: Keyframe | None
    virtual: tuple[Keyframe, ...]
    """Aligned prior views (empty without a prior or when alignment failed)."""
    alignment: AlignmentResult | None
    T_camera_object: FloatArray
    """(4, 4) pose of the object frame in the first camera."""
    seconds_prior: float = 0.0
    seconds_alignment: float = 0.0


def _default_object_frame(points: FloatArray) -> FloatArray:
    """T_object_camera with the camera's axes at the observed cloud's centre."""
    T = np.eye(4)
    T[:3, 3] = -np.median(points, axis=0)
    return T


def make_prior(cfg: SessionConfig) -> MultiViewPrior | None:
    """The configured prior backend (None = observation only)."""
    if cfg.prior == "none":
        return None
    from unpose_core.prior.embedded import EmbeddedPriorConfig  # noqa: PLC0415

    return EmbeddedPriorConfig(seed=cfg.seed).setup()


def build_initial_keyframes(frame: RgbdFrame, mask: npt.NDArray[np.generic], cfg: SessionConfig,  # noqa: PLR0913
                            prior: MultiViewPrior | None = None, *, T_object_camera: FloatArray | None = None,
                            min_pixels: int = 100) -> InitialKeyframes:
    """Run the prior on the first view and align it; the prior node's job.

    ``T_object_camera`` fixes the object frame (a benchmark uses the ground-truth model frame);
    by default it is the first camera's axes at the object's centre.
    """
    depth = clean_depth(frame.depth)
    m = np.asarray(mask).astype(bool)
    if m.shape != depth.shape:
        return InitialKeyframes(False, f"mask {m.shape} and depth {depth.shape} sizes disagree", None, (), None,
                                np.eye(4))
    points, _ = backproject(depth, frame.intrinsics, m)
    if len(points) < min_pixels:
        return InitialKeyframes(False, f"only {len(points)} masked pixels with depth (< {min_pixels})", None, (),
                                None, np.eye(4))
    alignment, reason, t_prior, t_align = None, "", 0.0, 0.0
    if prior is not None:
        t0 = time.perf_counter()
        views = prior.generate(PriorInput(frame.color, depth, m, frame.intrinsics))
        t_prior = time.perf_counter() - t0
        alignment = align_prior(views, points, cfg.alignment, first_keyframe_id=1)
        t_align = alignment.seconds
        if not alignment.ok:
            reason = f"prior not used: {alignment.reason}"
            log.warning("%s; the model starts from the observation alone", reason)
    if T_object_camera is None:
        T_object_camera = (np.linalg.inv(alignment.T_input_object) if alignment is not None and alignment.ok
                           else _default_object_frame(points))
    T_oc = np.asarray(T_object_camera, dtype=np.float64)
    real = Keyframe(frame.color, depth, m, frame.intrinsics, T_oc)
    virtual: tuple[Keyframe, ...] = ()
    if alignment is not None and alignment.ok:
        virtual = tuple(
            Keyframe(vk.color, vk.depth, vk.mask, vk.intrinsics, T_oc @ vk.T_input_view,
                     certainty=vk.certainty if cfg.use_uncertainty else None, is_virtual=True, orthographic=True)
            for vk in alignment.keyframes)
    return InitialKeyframes(True, reason, real, virtual, alignment, np.linalg.inv(T_oc), t_prior, t_align)


@dataclass(frozen=True)
class InitReport:
    """Outcome of :meth:`ObjectSession.initialize`."""

    ok: bool
    reason: str
    T_camera_object: FloatArray
    num_virtual: int
    num_gaussians: int
    seconds_prior: float
    seconds_alignment: float
    seconds_mapping: float

    @property
    def seconds(self) -> float:
        """Total initialisation time."""
        return self.seconds_prior + self.seconds_alignment + self.seconds_mapping


def viewing_direction(T_object_camera: FloatArray) -> FloatArray:
    """Unit direction from the object's origin to the camera centre, object frame."""
    c = np.asarray(T_object_camera)[:3, 3]
    n = np.linalg.norm(c)
    return c / n if n > 0 else np.array([0.0, 0.0, -1.0])


class ObjectSession:
    """One object's model and pose state."""

    def __init__(self, cfg: SessionConfig, prior: MultiViewPrior | None = None) -> None:
        """Empty session; call :meth:`initialize` with the first view."""
        self.cfg = cfg
        self.prior = prior if prior is not None else make_prior(cfg)
        self.mapper: Mapper | None = None
        self.tracker: Tracker | None = None
        self.version = 0
        self._model: ObjectModel | None = None
        self._model_version = -1
        self.real_keyframes: dict[int, FloatArray] = {}
        """Mapper keyframe id -> T_object_camera of the real keyframes."""

    # --- model -----------------------------------------------------------------------------------
    @property
    def initialized(self) -> bool:
        """True once a model exists."""
        return self.mapper is not None and self.mapper.field.num > 0

    @property
    def field(self) -> GaussianField:
        """The object's Gaussian field."""
        if self.mapper is None:
            msg = "session not initialised"
            raise SessionError(msg)
        return self.mapper.field

    @property
    def model(self) -> ObjectModel:
        """Surface points of the current field (rebuilt after mapping)."""
        if self._model is None or self._model_version != self.version:
            self._model = ObjectModel.from_field(self.field, version=self.version,
                                                 min_opacity=self.cfg.model_min_opacity,
                                                 max_points=self.cfg.model_max_points)
            self._model_version = self.version
        return self._model

    def _refresh_tracker(self) -> None:
        if self.tracker is None:
            self.tracker = self.cfg.tracker.setup(self.model, self.field)
        else:
            self.tracker.set_model(self.model, self.field)

    # --- pipeline --------------------------------------------------------------------------------
    def initialize(self, frame: RgbdFrame, mask: npt.NDArray[np.generic],
                   T_object_camera: FloatArray | None = None) -> InitReport:
        """Build the model from the first view (and the prior); the object's pose there is known."""
        init = build_initial_keyframes(frame, mask, self.cfg, self.prior, T_object_camera=T_object_camera)
        if not init.ok or init.real is None:
            return InitReport(False, init.reason, np.eye(4), 0, 0, init.seconds_prior, init.seconds_alignment, 0.0)
        return self.initialize_from_keyframes(init)

    def initialize_from_keyframes(self, init: InitialKeyframes) -> InitReport:
        """Map the first view's keyframes (from :func:`build_initial_keyframes`) and start tracking."""
        if init.real is None:
            msg = "no real keyframe to start from"
            raise SessionError(msg)
        t0 = time.perf_counter()
        self.mapper = replace(self.cfg.mapping, seed=self.cfg.seed).setup()
        kf_id = self.mapper.add_keyframe(init.real)
        self.real_keyframes = {kf_id: init.real.T_object_camera}
        for vk in init.virtual:
            self.mapper.add_keyframe(vk)
        self.mapper.optimize(self.cfg.init_iterations)
        self.version += 1
        if self.model.points.shape[0] < 10:
            return InitReport(False, "the first view left an empty model", init.T_camera_object, len(init.virtual),
                              self.field.num, init.seconds_prior, init.seconds_alignment, time.perf_counter() - t0)
        self._refresh_tracker()
        assert self.tracker is not None
        self.tracker.reset(init.T_camera_object)
        return InitReport(True, init.reason, init.T_camera_object, len(init.virtual), self.field.num,
                          init.seconds_prior, init.seconds_alignment, time.perf_counter() - t0)

    def needs_keyframe(self, T_camera_object: FloatArray) -> bool:
        """True when the camera sees the object from a side no real keyframe has."""
        d = viewing_direction(np.linalg.inv(T_camera_object))
        cos_min = np.cos(np.radians(self.cfg.keyframe_min_angle_deg))
        return all(float(d @ viewing_direction(T)) < cos_min for T in self.real_keyframes.values())

    def add_keyframe(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], T_camera_object: FloatArray,
                     *, iterations: int | None = None) -> int:
        """Fuse a real view at a known (or tracked) pose into the model; returns its keyframe id."""
        if self.mapper is None:
            msg = "initialize() must run before add_keyframe()"
            raise SessionError(msg)
        T_oc = np.linalg.inv(np.asarray(T_camera_object, dtype=np.float64))
        kf = Keyframe(frame.color, clean_depth(frame.depth), np.asarray(mask).astype(bool), frame.intrinsics, T_oc)
        kf_id = self.mapper.add_keyframe(kf)
        self.real_keyframes[kf_id] = T_oc
        self.mapper.optimize(self.cfg.keyframe_iterations if iterations is None else iterations,
                             self.cfg.keyframe_window)
        self.version += 1
        self._refresh_tracker()
        return kf_id

    def optimize(self, iterations: int) -> None:
        """Extra mapping steps over all keyframes (e.g. when the robot pauses)."""
        if self.mapper is None:
            msg = "session not initialised"
            raise SessionError(msg)
        self.mapper.optimize(iterations)
        self.version += 1
        self._refresh_tracker()

    def update_keyframe_poses(self, poses: dict[int, FloatArray]) -> None:
        """Take refined real-keyframe poses (from the pose graph) into mapping."""
        if self.mapper is None:
            return
        self.mapper.update_keyframe_poses(poses)
        self.real_keyframes.update({k: np.asarray(v, np.float64) for k, v in poses.items() if k in self.real_keyframes})

    def track(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], *, add_keyframes: bool | None = None,
              ) -> TrackResult:
        """Pose of the object in ``frame``; a good view of a new side also becomes a keyframe."""
        if self.tracker is None:
            msg = "initialize() must run before track()"
            raise SessionError(msg)
        result = self.tracker.track(frame, mask)
        auto = self.cfg.auto_keyframes if add_keyframes is None else add_keyframes
        if (auto and result.state == TrackingState.OK and result.T_camera_object is not None
                and result.score >= self.cfg.keyframe_min_score and self.needs_keyframe(result.T_camera_object)):
            self.add_keyframe(frame, mask, result.T_camera_object)
        return result

    # --- persistence -----------------------------------------------------------------------------
    def save(self, directory: Path | str) -> None:
        """Write the field and the pose state so a restarted process resumes tracking."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.field.save(d / "field.npz")
        meta = {"format_version": SESSION_FILE_VERSION, "version": self.version,
                "real_keyframes": {str(k): np.asarray(v).tolist() for k, v in self.real_keyframes.items()},
                "T_camera_object": None if self.tracker is None or self.tracker.T_camera_object is None
                else self.tracker.T_camera_object.tolist()}
        tmp = d / "session.json.tmp"
        tmp.write_text(json.dumps(meta))
        tmp.replace(d / "session.json")

    @classmethod
    def load(cls, directory: Path | str, cfg: SessionConfig | None = None) -> ObjectSession:
        """Resume from :meth:`save`'s files (mapping restarts with no keyframe images)."""
        d = Path(directory)
        try:
            meta = json.loads((d / "session.json").read_text())
        except (OSError, ValueError) as err:
            msg = f"cannot read session state in {d}: {err}"
            raise SessionError(msg) from None
        if meta.get("format_version") != SESSION_FILE_VERSION:
            msg = f"{d}: unsupported session file version {meta.get('format_version')}"
            raise SessionError(msg)
        cfg = cfg or SessionConfig()
        session = cls(replace(cfg, prior="none"))
        session.prior = None
        session.mapper = cfg.mapping.setup(GaussianField.load(d / "field.npz", device=cfg.mapping.device))
        session.version = int(meta["version"])
        session.real_keyframes = {int(k): np.asarray(v) for k, v in meta["real_keyframes"].items()}
        session._refresh_tracker()  # noqa: SLF001
        assert session.tracker is not None
        T = meta.get("T_camera_object")
        session.tracker.reset(None if T is None else np.asarray(T))
        return session
