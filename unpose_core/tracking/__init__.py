"""Pose estimation of an object against its model: registration, refinement and tracking."""

from unpose_core.tracking.errors import TrackingError
from unpose_core.tracking.observation import ObjectObservation, observe
from unpose_core.tracking.refine import IcpRefiner, PoseRefiner, RenderRefineConfig, RenderRefiner
from unpose_core.tracking.registration import Registrar, Registration, RegistrationConfig
from unpose_core.tracking.tracker import Tracker
from unpose_core.tracking.tracker_config import TrackerConfig
from unpose_core.tracking.types import ObjectModel, TrackingState, TrackResult

__all__ = ["IcpRefiner", "ObjectModel", "ObjectObservation", "PoseRefiner", "Registrar", "Registration",
           "RegistrationConfig", "RenderRefineConfig", "RenderRefiner", "TrackResult", "Tracker", "TrackerConfig",
           "TrackingError", "TrackingState", "observe"]
