"""The one configuration of an object's pipeline: every stage reads its part of :class:`SessionConfig`.

The nodes declare these fields as parameters (``session.*``) and ``unpose bench --set`` overrides
them by the same dotted names, so the robot and the benchmark run the same settings.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from unpose_core.backend import BackendConfig
from unpose_core.gaussians.consistency import ConsistencyRule
from unpose_core.gaussians.mapping import MappingConfig
from unpose_core.pipeline.identity import IdentityConfig
from unpose_core.pipeline.masked_depth import MaskCleaningConfig
from unpose_core.prior.alignment import AlignmentConfig
from unpose_core.tracking import TrackerConfig
from unpose_core.tracking.symmetry import SymmetryConfig

if TYPE_CHECKING:
    from unpose_core.pipeline.session import ObjectSession
    from unpose_core.prior.interface import MultiViewPrior


@dataclass(frozen=True)
class Wonder3DSettings:
    """Where the Wonder3D prior's weights are and how it samples (``SessionConfig.prior = "wonder3d"``).

    Local paths only; nothing is downloaded. Other options keep
    :class:`~unpose_core.prior.wonder3d.config.Wonder3DConfig`'s defaults.
    """

    checkpoint: str = ""
    """Local checkpoint folder (``wonder3d-v1.0`` layout: unet/, vae/, image_encoder/, ...)."""
    laplace_path: str = ""
    """Fitted last-layer Laplace posterior (safetensors), e.g. from ``unpose wonder3d --fit-laplace``."""
    device: str = "auto"
    """``auto`` (CUDA when present) or a torch device string."""
    steps: int = 50
    """DDIM steps."""
    vggt_checkpoint: str = ""
    """Local VGGT checkpoint (``model.safetensors`` / ``model.pt`` or its folder) for the views' geometry;
    empty = geometry from the normal maps."""


@dataclass(frozen=True)
class VerificationConfig:
    """Checks a keyframe candidate must pass before it is fused (:mod:`unpose_core.pipeline.verification`)."""

    min_points: int = 200
    """Masked pixels with depth a candidate needs."""
    max_surface_distance_fraction: float = 0.1
    """An observed point within this fraction of the model's diameter of the posed model is explained ..."""
    min_explained_share: float = 0.5
    """... and at least this share of the candidate's points must be (a correct view of a side the prior
    guessed badly still explains more than half: LM-O known-pose references measured 0.56-1.0 at 10 %)."""
    colour_tolerance: float = 0.2
    """A measured model point agrees in colour when its RGB (0-1) is within this (L-inf) of a pixel at most
    ``colour_window_px`` from where it projects (millimetres of pose error shift fine texture by pixels) ..."""
    colour_window_px: int = 3
    min_colour_agreement: float = 0.5
    """... and at least this share of the measured points the candidate sees must agree (a flipped pose of a
    geometrically symmetric object whose sides differ fails here; sides that look alike pass whichever way
    round). Only where no independent guess vouches for the rotation: LM-O's eggbox at its ground-truth
    poses measured 0.27-0.49 in 5 of its 16 references (the other 11: 0.54-1.0). Fusing them moved its
    N = 16 ADD AUC within the seeds' spread (6 seeds: known 76.8 -> 78.9, estimated 65.2 -> 65.3)."""
    min_colour_points: int = 50
    """Fewer measured model points in view than this: the colour check abstains."""
    max_guess_deviation_m: float = 0.03
    """A candidate whose pose came from re-registration and lies this far from the odometry/TF guess ..."""
    max_guess_deviation_deg: float = 15.0
    """... or is rotated this much from it, is rejected (re-registration jumped to another solution)."""


@dataclass(frozen=True)
class SessionConfig:
    """Everything one object's pipeline needs; the defaults run on a CPU."""

    prior: Literal["embedded", "wonder3d", "none"] = "embedded"
    """Multi-view prior: the embedded geometric completion, Wonder3D (see :attr:`wonder3d`), or none
    (observation only). A custom :class:`~unpose_core.prior.interface.MultiViewPrior` goes to :meth:`setup`."""
    wonder3d: Wonder3DSettings = field(default_factory=Wonder3DSettings)
    """Weights and sampling of the Wonder3D prior (used when ``prior == "wonder3d"``)."""
    use_uncertainty: bool = True
    """Weight the prior's pixels by their certainty C; False = C = 1 (the paper's ablation)."""
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    mapping: MappingConfig = field(default_factory=lambda: MappingConfig(init_budget=12_000, densify_budget=4_000))
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    use_backend: bool = True
    """Pose graph over the keyframes (prior views fixed) and relocalization from keyframe matches;
    False = the paper's "without bundle adjustment" ablation."""
    backend: BackendConfig = field(default_factory=BackendConfig)
    feature_hypotheses: bool = False
    """Per-frame registration (:meth:`ObjectSession.register`) also tries the pose that keyframe feature
    matches give (the backend's relocalization: retrieval, SIFT, RANSAC over 3D-3D matches), scored with
    the icosphere hypotheses. Off: on LM-O it changed no score (objects 1 10 11, N = 8 and 16) and cost
    time, and the node graph's per-frame mode (the backend in another node) does not wire it."""
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    """Candidate keyframes are checked against the model before fusion."""
    observation: MaskCleaningConfig = field(default_factory=MaskCleaningConfig)
    """Robust masked depth: occluders, flying pixels and edges out of every mask the stages use."""
    identity: IdentityConfig = field(default_factory=IdentityConfig)
    """Which instance ids get a model (stable, not duplicates) and when their state is forgotten."""
    max_keyframes: int = 40
    """Real keyframes per object; later candidates are refused (counted)."""
    init_iterations: int = 40
    """Mapping steps after the first view and its prior views."""
    first_model_iterations: int = 5
    """Of those, the steps before the first model goes out (0 or >= init_iterations: all at once). The rest
    run when mapping is next idle, so tracking starts on a rough model seconds earlier, then takes the
    settled one."""
    keyframe_iterations: int = 20
    """Mapping steps after each new real keyframe."""
    keyframe_window: int | None = None
    """Keyframes the steps after a new keyframe cycle over (None = all)."""
    auto_keyframes: bool = True
    """Tracking proposes a well-tracked frame as a keyframe when the keyframe policy asks for one."""
    keyframe_min_angle_deg: float = 30.0
    """Keyframe policy: a new side, its viewing direction this far from every real keyframe's ..."""
    keyframe_measured_share: float = 0.7
    """... or less than this share of the observed surface lies on measured model points."""
    keyframe_min_score: float = 0.5
    """Only frames tracked at least this well become keyframes."""
    keyframe_min_interval_s: float = 0.0
    """At most one proposal per object per this much stamp time (the node graph's default is 0.5 s)."""
    carve_tolerance_m: float = 0.005
    """Gaussians this far in front of a real keyframe's depth are removed (0 = no carving)."""
    consistency: ConsistencyRule = field(default_factory=ConsistencyRule)
    """How real keyframes overrule the prior's geometry and remove floaters inside the object."""
    prior_point_weight: float = 0.05
    """Trust (ICP weight) of model surface no real keyframe measured (the prior's guesses)."""
    measured_tolerance_m: float = 0.005
    """A Gaussian within this of a real keyframe's depth counts as measured."""
    measured_share_reuse_deg: float = 2.0
    """The policy's measured share is recomputed only once the view turned this far (or the model changed):
    it depends on which side is seen, and costs a fifth of a tracked frame (0 = every frame)."""
    model_min_opacity: float = 0.5
    """Gaussians at least this opaque make the tracking model's points."""
    model_max_points: int = 6000
    symmetry: SymmetryConfig | None = field(default_factory=SymmetryConfig)
    """Symmetries of each model version (:mod:`unpose_core.tracking.symmetry`), published with the pose; a
    tracked pose is kept on the branch of the last one among the appearance-equivalent solutions. None = off."""
    seed: int = 0

    def setup(self, prior: MultiViewPrior | None = None) -> ObjectSession:
        """Build the in-process wiring of the stages; ``prior`` overrides ``self.prior``."""
        from unpose_core.pipeline.session import ObjectSession  # noqa: PLC0415

        return ObjectSession(self, prior)
