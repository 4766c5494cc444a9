"""The completed model's symmetries, and the published pose kept on one of its equivalent solutions.

A symmetric object has several poses that explain every view equally (an eggbox turned 180 deg), so
per-frame registration lands on any of them and a grasp planner sees the pose jump. Detection is a
self-registration test: a rigid motion S is a symmetry when the model moved by S lies on the model
(``min_agreement`` of its points within ``tolerance_fraction`` of the diameter). Candidates are turns
about the model's principal axes through its centroid (a symmetry axis of a body is a principal axis
of its point distribution): n-fold for each order in ``orders``, continuous when several unrelated
angles all agree. A symmetry under which the colours agree too is an *appearance* symmetry: only those
may change the published pose, because a texture that tells the sides apart means the registration's
choice is not arbitrary.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from unpose_core.geometry.pointcloud import rotation_angle_deg

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.interfaces import FloatArray
    from unpose_core.tracking.types import ObjectModel


@dataclass(frozen=True)
class SymmetryConfig:
    """What counts as a symmetry of a (noisy, completed) model."""

    tolerance_fraction: float = 0.03
    """A moved point agrees when the model has a point this close (fraction of the diameter) ..."""
    min_agreement: float = 0.85
    """... and a symmetry needs this share of agreeing points (a completed model is a few millimetres off)."""
    colour_tolerance: float = 0.2
    """Colour (RGB 0-1, L-inf) within which a moved point matches its neighbour, for appearance symmetry."""
    orders: tuple[int, ...] = (2, 3, 4, 6)
    """n-fold turns tested about each principal axis."""
    continuous_angles_deg: tuple[float, ...] = (23.0, 71.0, 137.0)
    """Turns that all agree about one axis make it a continuous symmetry (no finite order explains all three)."""
    max_points: int = 2000


@dataclass(frozen=True)
class SymmetryElement:
    """One symmetry ``T_s`` (object frame): the model moved by it lies on itself."""

    T: FloatArray
    """(4, 4) rigid motion of the object frame."""
    agreement: float
    """Share of moved points on the model."""
    appearance: bool
    """True when colours agree as well (the sides cannot be told apart)."""


@dataclass(frozen=True)
class Symmetry:
    """A model's detected symmetries."""

    discrete: tuple[SymmetryElement, ...] = ()
    """Every non-identity element of the detected finite group (products of the detected turns included)."""
    continuous_axes: tuple[tuple[FloatArray, FloatArray], ...] = ()
    """(unit axis, point on it), object frame: any turn about it is a symmetry."""
    continuous_appearance: tuple[bool, ...] = field(default_factory=tuple)
    """Per continuous axis, whether colours agree under its turns."""

    @property
    def kind(self) -> str:
        """``none``, ``discrete`` or ``continuous``."""
        return "continuous" if self.continuous_axes else "discrete" if self.discrete else "none"


def _turn(axis: FloatArray, centre: FloatArray, angle_rad: float) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(angle_rad * axis).as_matrix()
    T[:3, 3] = centre - T[:3, :3] @ centre
    return T


def _agreement(model: ObjectModel, idx: npt.NDArray[np.intp], T: FloatArray,
               cfg: SymmetryConfig) -> tuple[float, float]:
    """(geometric, colour) agreement of the model points ``idx`` moved by ``T``."""
    pts = model.points[idx] @ T[:3, :3].T + T[:3, 3]
    _, j = model.closest_points(40).query(pts, cfg.tolerance_fraction * model.diameter)
    on = j >= 0
    if not on.any():
        return 0.0, 0.0
    cols = model.colors.astype(np.float64) / 255.0
    same = np.max(np.abs(cols[idx][on] - cols[j[on]]), axis=1) < cfg.colour_tolerance
    return float(on.mean()), float(same.mean())


def _close_group(elements: list[FloatArray], limit: int = 24) -> list[FloatArray]:
    """The finite group the detected turns generate (a box's three 180 deg turns give four elements)."""
    group = [np.eye(4)]
    frontier = list(elements)
    while frontier and len(group) < limit:
        T = frontier.pop()
        if any(rotation_angle_deg(T[:3, :3], G[:3, :3]) < 1.0 for G in group):
            continue
        group.append(T)
        frontier += [T @ G for G in group] + [G @ T for G in group]
    return group[1:]


def detect_symmetry(model: ObjectModel, cfg: SymmetryConfig | None = None) -> Symmetry:
    """Self-registration test of the module docstring on ``model``."""
    cfg = cfg or SymmetryConfig()
    if len(model.points) < 50 or model.diameter <= 0:
        return Symmetry()
    idx = np.arange(0, len(model.points), max(1, len(model.points) // cfg.max_points))
    centre = model.points.mean(axis=0)
    _, axes = np.linalg.eigh(np.cov((model.points - centre).T))
    continuous, cont_appearance, turns = [], [], []
    for axis in axes.T:
        cont = [_agreement(model, idx, _turn(axis, centre, np.deg2rad(a)), cfg) for a in cfg.continuous_angles_deg]
        if min(g for g, _ in cont) >= cfg.min_agreement:
            continuous.append((axis.copy(), centre.copy()))
            cont_appearance.append(min(c for _, c in cont) >= cfg.min_agreement)
            continue
        for n in sorted(cfg.orders, reverse=True):  # the highest order found implies its divisors
            T = _turn(axis, centre, 2.0 * np.pi / n)
            if _agreement(model, idx, T, cfg)[0] >= cfg.min_agreement:
                turns.append(T)
                break
    elements = []
    for T in _close_group(turns):
        g, c = _agreement(model, idx, T, cfg)
        if g >= cfg.min_agreement:
            elements.append(SymmetryElement(T, g, c >= cfg.min_agreement))
    return Symmetry(tuple(elements), tuple(continuous), tuple(cont_appearance))


def closest_equivalent(T_camera_object: FloatArray, T_previous: FloatArray, symmetry: Symmetry) -> FloatArray:
    """Among the appearance-equivalent poses of ``T_camera_object``, the one nearest ``T_previous`` in rotation.

    ``T @ S`` shows the same object as ``T`` for every symmetry ``S``; a published pose that keeps to
    the branch of the last one never jumps between them.
    """
    T = np.asarray(T_camera_object, np.float64)
    options = [T] + [T @ e.T for e in symmetry.discrete if e.appearance]
    for (axis, centre), same in zip(symmetry.continuous_axes, symmetry.continuous_appearance, strict=True):
        if same:  # every turn about the axis, after each discrete option (a can's flip, then its spin)
            turns = [_turn(axis, centre, np.deg2rad(a)) for a in range(1, 360)]
            options += [option @ S for option in list(options) for S in turns]
    R_prev = np.asarray(T_previous, np.float64)[:3, :3]
    angles = [rotation_angle_deg(option[:3, :3], R_prev) for option in options]
    return options[int(np.argmin(angles))]
