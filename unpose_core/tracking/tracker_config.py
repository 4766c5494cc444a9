"""The tracker's thresholds, its refinement chain and how it treats an independent guess."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from unpose_core.tracking.guided import GuidedFitConfig
from unpose_core.tracking.icp import IcpConfig
from unpose_core.tracking.refine import RenderRefineConfig  # noqa: TC001 - --set resolves the field's type at run time
from unpose_core.tracking.registration import RegistrationConfig

if TYPE_CHECKING:
    from unpose_core.gaussians.field import GaussianField
    from unpose_core.tracking.tracker import Tracker
    from unpose_core.tracking.types import ObjectModel


@dataclass(frozen=True)
class TrackerConfig:
    """Tracking thresholds and the refinement chain."""

    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    icp: IcpConfig = field(default_factory=lambda: IcpConfig(distances=(0.05, 0.02), iterations=(10, 10),
                                                             max_points=1500))
    """Frame-to-frame ICP (the motion since the last frame is small). 1500 of the 3000 observed points: 800
    drifted on the mug's near-symmetric body (bench-tracking 56 % of frames within 5 mm / 5 deg, 90 % here)."""
    render_refine: RenderRefineConfig | None = None
    """Render-and-compare refinement after ICP (needs the field); None = ICP only."""
    min_inlier_ratio: float = 0.45
    """Health (a): below this share of explained object pixels the track is lost."""
    max_discrepancy_fraction: float = 0.03
    """Health (b): median observed-to-model distance above this fraction of the diameter = lost."""
    min_registration_score: float = 0.3
    """A registration scoring less is not trusted (state LOST)."""
    min_pixels: int = 50
    """Fewer masked pixels with depth: no estimate this frame."""
    max_observed_points: int = 3000
    """Observed cloud budget."""
    guided: GuidedFitConfig | None = field(default_factory=GuidedFitConfig)
    """An independent guess (odometry, forward kinematics) that ICP cannot refine to a healthy pose is fitted
    with its rotation as a prior (:mod:`unpose_core.tracking.guided`) before global registration; None = not."""
    guided_from_both: bool = False
    """The guided fit also starts from the guess's own translation, the better score wins. Off: on LM-O
    (ape, N = 16, estimated, 3 seeds) it placed seed 0's references 1-3 mm off instead of 10-27 mm
    (ADD AUC 92.9 against 79.6) but let seed 2's late references stop 30 mm off where the guess was
    55-85 mm off (62.2 against 92.1): a start near a far guess converged to a wrong fit that a bent
    model scored higher."""
    guess_cone_deg: float = 10.0
    """ICP from an independent guess that turns it more than this is not accepted (the guided fit is next):
    on a box seen 50 deg round it slid 90 deg onto a geometrically equivalent face."""
    guess_rotation_sigma_scale: float = 1.0
    """The prior that holds a pose near its guess (:meth:`Tracker.track`) is this many times as wide as the
    guess's stated rotation error. LM-O (estimated, per-frame, seeds 0-2) ADD AUC at N = 8 / 16: 1 gives
    79.6 / 88.4, 1.5 80.5 / 84.1, 2 82.0 / 78.1; not holding, 85.7 / 82.8."""
    max_held_guess_sigma_deg: float = float("inf")
    """A guess whose stated rotation error exceeds this is not held. 2 deg (about a young model's ICP error)
    gave 84.7 / 82.8 at N = 8 / 16 on LM-O: the later references' hold is what fixes the model's turn."""
    min_guess_rotation_sigma_deg: float = 0.5
    """Floor of :meth:`Tracker.track`'s ``guess_rotation_sigma_deg`` (the benchmark's odometry model gives
    references a few frames from the first 0.3-0.5 deg; measured with this floor)."""
    min_guided_inlier_ratio: float = 0.3
    """Health (a) of a guided fit: the guess vouches for the rotation, so a young model that explains only
    part of a new side still places it (LM-O references at their true pose: 0.31-0.62; the backend's
    verification is the gate before fusion)."""
    retrack_frames: int = 15
    """After a loss, frames in which ICP from the last healthy pose is tried before a global registration
    (0 = never): a brief occlusion or a bad depth frame ends without a 0.2-0.5 s registration, and a
    provisional model gets its object back without a registration."""
    second_chance_icp: bool = True
    """After a failed check, registration's longer ICP from the same prediction before a registration
    (:meth:`Tracker._second_chance`): a registration's few ms instead of 0.2-0.5 s where it lands (the
    demo's mug, a model without its prior, 300 frames in lockstep: 52 registrations instead of 60)."""
    recall_views: int = 12
    """Distinct healthy views remembered (:mod:`unpose_core.tracking.view_memory`) and tried with ICP before
    a registration (0 = never): the camera back at a view it tracked before."""
    recall_distinct_deg: float = 20.0
    """Views closer than this in rotation ..."""
    recall_distinct_m: float = 0.05
    """... and this in translation count as one."""
    recall_cone_deg: float = 30.0
    """A recalled fit may lie this far from the nearest remembered view, whichever view it started from (views
    are 20 deg apart, so the camera's view is often 10-20 deg from the nearest; a demo bag's start is 14 deg
    from the first view its second pass remembered)."""
    velocity_damping: float = 0.7
    """Share of the last inter-frame motion the prediction repeats (1 = constant velocity)."""
    seed: int = 0

    def setup(self, model: ObjectModel, gaussian_field: GaussianField | None = None) -> Tracker:
        """Build a tracker for ``model`` (and its field, for render-and-compare)."""
        from unpose_core.tracking.tracker import Tracker  # noqa: PLC0415 - the tracker imports this module

        return Tracker(self, model, gaussian_field)
