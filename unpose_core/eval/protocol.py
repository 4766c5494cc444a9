"""The reference-view protocol of the UnPose paper (and FoundationPose's model-free setup).

An object is reconstructed from N reference frames that surround it, then its pose is estimated in
every other frame where it is visible enough:

1. N = 1: the first frame in which the object is > 30 % visible. N > 1: that frame, then
   farthest-point sampling of viewing directions (camera centre in the object frame, normalised)
   among the frames > 30 % visible. References are handed to a method in time order.
2. The object frame is the GT model frame, fixed by the first reference's ground-truth pose, so
   reconstructions and poses compare directly with the GT model.
3. Setting "known": every reference's pose is given (from the ground truth). Setting "estimated":
   only the first is; the method estimates the others itself, optionally helped by noisy camera
   odometry (a seeded random walk, about 1 cm and 1 deg per 10 frames) standing in for a SLAM system,
   with its expected rotation error, as a SLAM system's covariance would give it.
4. Test frames: all non-reference frames where the object is > 10 % visible, in time order; each is
   estimated without its ground truth. Estimation "per-frame" (the headline, as BOP, FoundationPose
   and the UnPose paper report): each frame from the model alone, no earlier pose carried over.
   Estimation "tracking": the method may use its own earlier test estimates, starting from nothing
   but the model (never from a reference's or any ground-truth pose).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from unpose_core.geometry.pointcloud import invert
from unpose_core.interfaces import FloatArray, RgbdFrame, UInt8Array
from unpose_core.io.errors import DatasetError

if TYPE_CHECKING:
    from collections.abc import Collection, Sequence

    from unpose_core.io.bop import BopScene, GtInstance

Setting = Literal["known", "estimated"]
EstimationMode = Literal["per-frame", "tracking"]
"""How test frames are estimated (module docstring, step 4)."""
REFERENCE_MIN_VISIB = 0.3
TEST_MIN_VISIB = 0.1


@dataclass(frozen=True)
class Observation:
    """What a method sees of one frame: the RGB-D frame and the object's (visible) mask."""

    im_id: int
    frame: RgbdFrame
    mask: UInt8Array
    """HxW, 1 = object (from the segmenter; here the dataset's visible mask)."""


@dataclass(frozen=True)
class ReferenceView:
    """A reference frame as given to a method."""

    observation: Observation
    T_object_camera: FloatArray | None
    """Pose of the camera in the object frame; None where the method must estimate it."""
    odometry_T_ref0_camera: FloatArray | None = None  # noqa: N815
    """Noisy camera motion from the first reference (setting 'estimated' with odometry), else None."""
    odometry_rotation_sigma_deg: float | None = None
    """The expected rotation error of ``odometry_T_ref0_camera`` (:meth:`OdometryNoise.rotation_sigma_deg`)."""


@dataclass(frozen=True)
class OdometryNoise:
    """The drift of :func:`noisy_odometry`: a random walk whose spread grows as sqrt(frames)."""

    trans_m_per_10: float = 0.01
    """Translation error after 10 frames (RMS over the three axes together)."""
    rot_deg_per_10: float = 1.0
    """Rotation error after 10 frames (RMS angle)."""

    def rotation_sigma_deg(self, frames: int) -> float:
        """RMS rotation angle of the drift over ``frames`` frames."""
        return float(self.rot_deg_per_10 * np.sqrt(max(frames, 0) / 10))


class ObjectSequence:
    """The frames of one object in one BOP scene, with ground truth for scoring only."""

    def __init__(self, scene: BopScene, object_id: int) -> None:
        """Collect the frames annotating ``object_id``; DatasetError lists the ids present otherwise."""
        if object_id not in scene.object_ids:
            msg = f"object {object_id} is not annotated in {scene.dir}; present: {scene.object_ids}"
            raise DatasetError(msg)
        self.scene = scene
        self.object_id = object_id
        self.gt: dict[int, GtInstance] = {}
        self.no_depth: list[int] = []
        for im_id in scene.image_ids:
            inst = next((g for g in scene.ground_truth(im_id) if g.object_id == object_id), None)
            if inst is None:
                continue
            if not scene.has_depth(im_id):
                self.no_depth.append(im_id)
                continue
            self.gt[im_id] = inst

    @cached_property
    def image_ids(self) -> list[int]:
        """Frames with this object and depth, in time order."""
        return sorted(self.gt)

    def observe(self, im_id: int) -> Observation:
        """Load the frame and the object's visible mask."""
        s = self.scene
        frame = RgbdFrame(stamp_ns=im_id, frame_id="camera", color=s.rgb(im_id), depth=s.depth(im_id),
                          intrinsics=s.intrinsics(im_id), extras={"im_id": str(im_id)})
        return Observation(im_id, frame, s.mask_visib(im_id, self.gt[im_id].gt_index))

    def viewing_direction(self, im_id: int) -> FloatArray:
        """Unit vector from the object origin to the camera centre, in the object frame."""
        T = self.gt[im_id].T_camera_object
        centre = -T[:3, :3].T @ T[:3, 3]
        return centre / np.linalg.norm(centre)


def select_references(seq: ObjectSequence, n: int, min_visib: float = REFERENCE_MIN_VISIB,
                      exclude: Collection[int] = ()) -> list[int]:
    """N reference frames surrounding the object (see module docstring), in time order; never one in ``exclude``."""
    candidates = [i for i in seq.image_ids if seq.gt[i].visib_fract > min_visib and i not in exclude]
    if not candidates:
        msg = f"object {seq.object_id} is never more than {min_visib:.0%} visible in {seq.scene.dir}"
        raise DatasetError(msg)
    chosen = [candidates[0]]
    dirs = np.stack([seq.viewing_direction(i) for i in candidates])
    best = np.arccos(np.clip(dirs @ dirs[0], -1, 1))  # angle to the nearest chosen direction
    while len(chosen) < min(n, len(candidates)):
        k = int(np.argmax(best))
        chosen.append(candidates[k])
        best = np.minimum(best, np.arccos(np.clip(dirs @ dirs[k], -1, 1)))
    return sorted(chosen)


def select_test_frames(seq: ObjectSequence, references: Sequence[int], min_visib: float = TEST_MIN_VISIB) -> list[int]:
    """Every other frame where the object is more than ``min_visib`` visible, in time order."""
    refs = set(references)
    return [i for i in seq.image_ids if i not in refs and seq.gt[i].visib_fract > min_visib]


def noisy_odometry(seq: ObjectSequence, seed: int = 0, noise: OdometryNoise | None = None) -> dict[int, FloatArray]:
    """Drifting camera odometry ``T_first_camera`` for every frame, as a SLAM system would give.

    Frame-to-frame motion comes from the ground truth (the object is static) plus a random walk
    whose spread grows as sqrt(frames) (``noise``; by default about 1 cm and 1 deg after 10 frames).
    """
    noise = noise or OdometryNoise()
    rng = np.random.default_rng(seed)
    ids = seq.image_ids
    sigma_t = noise.trans_m_per_10 / np.sqrt(10) / np.sqrt(3)
    sigma_r = np.deg2rad(noise.rot_deg_per_10) / np.sqrt(10) / np.sqrt(3)
    T_first = seq.gt[ids[0]].T_camera_object
    drift = np.eye(4)
    out = {}
    for im_id in ids:
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec(rng.normal(0, sigma_r, 3)).as_matrix()
        step[:3, 3] = rng.normal(0, sigma_t, 3)
        drift = drift @ step if im_id != ids[0] else drift
        true = T_first @ np.linalg.inv(seq.gt[im_id].T_camera_object)  # T_first_camera
        out[im_id] = true @ drift
    return out


def reference_views(seq: ObjectSequence, references: Sequence[int], setting: Setting,
                    odometry: dict[int, FloatArray] | None = None,
                    noise: OdometryNoise | None = None) -> list[ReferenceView]:
    """Reference views as a method receives them in ``setting`` (``noise``: what made ``odometry``)."""
    noise = noise or OdometryNoise()
    views = []
    odo0 = None if odometry is None else np.linalg.inv(odometry[references[0]])
    index = {im_id: k for k, im_id in enumerate(seq.image_ids)}  # the walk takes one step per frame
    for k, im_id in enumerate(references):
        known = setting == "known" or k == 0
        T_object_camera = invert(seq.gt[im_id].T_camera_object) if known else None
        odo = sigma = None
        if odometry is not None and odo0 is not None:
            odo = odo0 @ odometry[im_id]
            sigma = noise.rotation_sigma_deg(abs(index[im_id] - index[references[0]]))
        views.append(ReferenceView(seq.observe(im_id), T_object_camera, odo, sigma))
    return views
