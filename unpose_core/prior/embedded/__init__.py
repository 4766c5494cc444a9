"""The embedded default prior: weight-free geometric completion of the observed part, on the CPU.

Usage: ``prior = EmbeddedPriorConfig().setup(); result = prior.generate(PriorInput(...))``.
"""

from __future__ import annotations

from unpose_core.prior.embedded.config import (
    EmbeddedPriorConfig,
    HypothesisConfig,
    ObservationConfig,
    ScoringConfig,
    SplatConfig,
    VarianceConfig,
)
from unpose_core.prior.embedded.prior import Completion, EmbeddedPrior

__all__ = [
    "Completion",
    "EmbeddedPrior",
    "EmbeddedPriorConfig",
    "HypothesisConfig",
    "ObservationConfig",
    "ScoringConfig",
    "SplatConfig",
    "VarianceConfig",
]
