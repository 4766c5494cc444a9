"""What ``unpose bench`` measures, as frozen records; ``results.json`` is their ``to_json()``.

The schema, one level per record: :class:`BenchResults` (the run's configuration, ``runs``) ->
:class:`RunResult` (one scene, object, N, setting, estimation mode and seed) -> :class:`FrameResult`
(one test frame: its pose errors, flattened, and the estimate). Errors are in metres (ADD, ADD-S,
ADD(-S)), mm and degrees; a failed estimate scores ``inf`` (``Infinity`` in the JSON).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, cast

import numpy as np

from unpose_core.eval.metrics import ReconstructionScore

if TYPE_CHECKING:
    from unpose_core.eval.protocol import EstimationMode, Setting

Json = dict[str, object]
"""One JSON object as ``json.loads`` gives it."""


def _num(doc: Json, key: str) -> float:
    return float(cast("float", doc[key]))


def _int(doc: Json, key: str) -> int:
    return int(cast("int", doc[key]))


@dataclass(frozen=True)
class PoseErrors:
    """Errors of one estimate against the ground truth (``inf`` everywhere on failure)."""

    add: float
    """ADD, metres."""
    adds: float
    """ADD-S, metres."""
    add_s: float
    """ADD for asymmetric objects, ADD-S / symmetry-aware ADD for symmetric ones, metres."""
    trans_mm: float
    rot_deg: float

    @classmethod
    def failure(cls) -> PoseErrors:
        """The errors of a missing estimate."""
        inf = float("inf")
        return cls(inf, inf, inf, inf, inf)

    def to_json(self) -> Json:
        """Field name -> value."""
        return asdict(self)

    @classmethod
    def from_json(cls, doc: Json) -> PoseErrors:
        """Read back :meth:`to_json` (or any object holding these keys)."""
        return cls(*(_num(doc, f.name) for f in fields(cls)))


@dataclass(frozen=True)
class FrameResult:
    """One scored test frame."""

    im_id: int
    seconds: float
    """Wall time of the method's estimate()."""
    visib_fract: float
    errors: PoseErrors
    T_est: tuple[tuple[float, ...], ...] | None
    """Estimated T_camera_object (4x4 rows, metres), None when the method gave up."""
    score: float = 0.0
    """The method's own confidence in the estimate."""

    def to_json(self) -> Json:
        """Errors flattened beside the frame's fields (``{"im_id": .., "add": .., ..., "T_est": ..}``)."""
        return {"im_id": self.im_id, "seconds": self.seconds, "visib_fract": self.visib_fract, "score": self.score,
                "T_est": None if self.T_est is None else [list(r) for r in self.T_est], **self.errors.to_json()}

    @classmethod
    def from_json(cls, doc: Json) -> FrameResult:
        """Read back :meth:`to_json`."""
        T = doc.get("T_est")
        T_est = None if T is None else tuple(tuple(float(x) for x in row) for row in cast("list[list[float]]", T))
        return cls(_int(doc, "im_id"), _num(doc, "seconds"), _num(doc, "visib_fract"), PoseErrors.from_json(doc), T_est,
                   float(cast("float", doc.get("score", 0.0))))

    @property
    def T_camera_object(self) -> np.ndarray | None:  # noqa: N802
        """The estimate as a 4x4 array."""
        return None if self.T_est is None else np.asarray(self.T_est, np.float64)


@dataclass(frozen=True)
class ReferencePoseResult:
    """Error of a reference pose the method estimated (setting "estimated") or was given."""

    im_id: int
    errors: PoseErrors

    def to_json(self) -> Json:
        """``{"im_id": .., "add": .., ...}``."""
        return {"im_id": self.im_id, **self.errors.to_json()}

    @classmethod
    def from_json(cls, doc: Json) -> ReferencePoseResult:
        """Read back :meth:`to_json`."""
        return cls(_int(doc, "im_id"), PoseErrors.from_json(doc))


@dataclass(frozen=True)
class SymmetryReport:
    """The reconstruction's detected symmetry (:mod:`unpose_core.tracking.symmetry`) beside the GT model's."""

    detected: str
    """``none``, ``discrete`` or ``continuous``."""
    detected_count: int
    """Discrete elements, or continuous axes."""
    ground_truth: str
    ground_truth_count: int
    axis_error_deg: float
    """Largest angle from a ground-truth symmetry axis to the nearest detected one (nan if either has none)."""

    @classmethod
    def from_json(cls, doc: Json) -> SymmetryReport:
        """Read back ``asdict``."""
        return cls(str(doc["detected"]), _int(doc, "detected_count"), str(doc["ground_truth"]),
                   _int(doc, "ground_truth_count"), _num(doc, "axis_error_deg"))


@dataclass(frozen=True)
class RunSummary:
    """AUCs (0-100), recall (%) and timing of one run."""

    add_auc: float
    adds_auc: float
    recall_add_s_01d: float
    """ADD(-S) below 10 % of the diameter, %."""
    frames: int
    failures: int
    median_ms: float
    p95_ms: float

    def to_json(self) -> Json:
        """Field name -> value."""
        return asdict(self)

    @classmethod
    def from_json(cls, doc: Json) -> RunSummary:
        """Read back :meth:`to_json`."""
        return cls(_num(doc, "add_auc"), _num(doc, "adds_auc"), _num(doc, "recall_add_s_01d"), _int(doc, "frames"),
                   _int(doc, "failures"), _num(doc, "median_ms"), _num(doc, "p95_ms"))


@dataclass(frozen=True)
class RunResult:
    """One (scene, object, N, setting, estimation mode, seed) run."""

    scene: str
    object_id: int
    views: int
    setting: Setting
    estimation: EstimationMode
    seed: int
    references: tuple[int, ...]
    reference_pose_errors: tuple[ReferencePoseResult, ...]
    """Of the references the method kept (a vetoed reference is missing here)."""
    reconstruction: ReconstructionScore
    reconstruction_points: int
    reconstruction_seconds: float
    skipped_no_depth: int
    frames: tuple[FrameResult, ...]
    summary: RunSummary
    skipped_unreadable: tuple[int, ...] = ()
    """Test frames whose files could not be read (left out, the run went on)."""
    symmetry: SymmetryReport | None = None
    """The reconstruction's symmetry against the ground truth's (None in files written before it existed)."""

    def to_json(self) -> Json:
        """Nested JSON object (records become objects, tuples lists)."""
        return {"scene": self.scene, "object_id": self.object_id, "views": self.views, "setting": self.setting,
                "estimation": self.estimation, "seed": self.seed, "references": list(self.references),
                "reference_pose_errors": [r.to_json() for r in self.reference_pose_errors],
                "reconstruction": asdict(self.reconstruction), "reconstruction_points": self.reconstruction_points,
                "reconstruction_seconds": self.reconstruction_seconds, "skipped_no_depth": self.skipped_no_depth,
                "skipped_unreadable": list(self.skipped_unreadable),
                "frames": [f.to_json() for f in self.frames], "summary": self.summary.to_json(),
                "symmetry": None if self.symmetry is None else asdict(self.symmetry)}

    @classmethod
    def from_json(cls, doc: Json) -> RunResult:
        """Read back :meth:`to_json`; files written before estimation modes and seeds existed read as tracking, 0."""
        rec = cast("Json", doc["reconstruction"])
        return cls(
            str(doc["scene"]), _int(doc, "object_id"), _int(doc, "views"), cast("Setting", doc["setting"]),
            cast("EstimationMode", doc.get("estimation", "tracking")), int(cast("int", doc.get("seed", 0))),
            tuple(int(i) for i in cast("list[int]", doc["references"])),
            tuple(ReferencePoseResult.from_json(r) for r in cast("list[Json]", doc["reference_pose_errors"])),
            ReconstructionScore(*(_num(rec, f.name) for f in fields(ReconstructionScore))),
            _int(doc, "reconstruction_points"), _num(doc, "reconstruction_seconds"), _int(doc, "skipped_no_depth"),
            tuple(FrameResult.from_json(f) for f in cast("list[Json]", doc["frames"])),
            RunSummary.from_json(cast("Json", doc["summary"])),
            tuple(int(i) for i in cast("list[int]", doc.get("skipped_unreadable", []))),
            None if doc.get("symmetry") is None else SymmetryReport.from_json(cast("Json", doc["symmetry"])))


@dataclass(frozen=True)
class BenchResults:
    """The document ``unpose bench`` writes to ``results.json``."""

    method: str
    dataset: str
    estimation: EstimationMode
    seeds: tuple[int, ...]
    options: tuple[str, ...]
    """``--set`` overrides."""
    config: dict[str, str]
    """Every :class:`~unpose_core.eval.bench.BenchConfig` field, as text."""
    gt_surface_density_per_cm2: float
    fscore_threshold_mm: float
    wall_seconds: float
    runs: tuple[RunResult, ...]

    def to_json(self) -> Json:
        """Nested JSON object."""
        return {"method": self.method, "dataset": self.dataset, "estimation": self.estimation,
                "seeds": list(self.seeds), "options": list(self.options), "config": dict(self.config),
                "gt_surface_density_per_cm2": self.gt_surface_density_per_cm2,
                "fscore_threshold_mm": self.fscore_threshold_mm, "wall_seconds": self.wall_seconds,
                "runs": [r.to_json() for r in self.runs]}

    @classmethod
    def from_json(cls, doc: Json) -> BenchResults:
        """Read back :meth:`to_json` (``json.loads`` of a results.json)."""
        runs = tuple(RunResult.from_json(r) for r in cast("list[Json]", doc["runs"]))
        seeds = doc.get("seeds") or sorted({r.seed for r in runs})
        return cls(str(doc["method"]), str(doc["dataset"]),
                   cast("EstimationMode", doc.get("estimation", "tracking")),
                   tuple(int(s) for s in cast("list[int]", seeds)),
                   tuple(str(o) for o in cast("list[str]", doc.get("options") or [])),
                   {str(k): str(v) for k, v in cast("Json", doc.get("config") or {}).items()},
                   _num(doc, "gt_surface_density_per_cm2"), _num(doc, "fscore_threshold_mm"),
                   _num(doc, "wall_seconds"), runs)
