"""Global consistency of one object's keyframes.

Matching, keyframe policy, retrieval, pose graph (GTSAM), relocalization. Entry point:
:class:`BackendConfig` ``.setup()`` -> :class:`Backend`.
"""

from __future__ import annotations

from unpose_core.backend.errors import BackendError
from unpose_core.backend.icp_edges import IcpEdgeConfig
from unpose_core.backend.keyframes import KeyframeConfig, KeyframeDatabase, KeyframeDecision, KeyframeEntry
from unpose_core.backend.matching import (
    Correspondences,
    Features,
    Matcher,
    PixelMatches,
    SiftConfig,
    SiftMatcher,
    VerifyConfig,
    correspond,
)
from unpose_core.backend.pose_graph import Edge, PoseGraph, PoseGraphConfig, PoseGraphResult, PosePrior
from unpose_core.backend.relocalization import RelocalizationConfig, RelocalizationResult, relocalize
from unpose_core.backend.retrieval import BowIndex, RetrievalConfig, Vocabulary
from unpose_core.backend.system import Backend, BackendConfig, GuessPriorConfig, KeyframeUpdate, LoopConfig
from unpose_core.backend.views import KeyframeLike, View

__all__ = [
    "Backend",
    "BackendConfig",
    "BackendError",
    "BowIndex",
    "Correspondences",
    "Edge",
    "Features",
    "GuessPriorConfig",
    "IcpEdgeConfig",
    "KeyframeConfig",
    "KeyframeDatabase",
    "KeyframeDecision",
    "KeyframeEntry",
    "KeyframeLike",
    "KeyframeUpdate",
    "LoopConfig",
    "Matcher",
    "PixelMatches",
    "PoseGraph",
    "PoseGraphConfig",
    "PoseGraphResult",
    "PosePrior",
    "RelocalizationConfig",
    "RelocalizationResult",
    "RetrievalConfig",
    "SiftConfig",
    "SiftMatcher",
    "VerifyConfig",
    "View",
    "Vocabulary",
    "correspond",
    "relocalize",
]
