"""Wonder3D's camera set: view order, camera/task embeddings, view poses and normal-map frames.

Wonder3D generates, for one input view, k = 6 orthographic views at elevation 0 around the object's
vertical axis, at azimuths 0, 45, 90, 180, 270, 315 degrees relative to the input view (names
``front, front_right, right, back, left, front_left``), each as a normal map and a colour image.

Frames (see :mod:`unpose_core.interfaces`): ``input`` is the optical frame (x right, y down, z
forward) of the input view's orthographic camera; ``view k`` that of generated view k. Positive
azimuth moves the camera towards the input camera's right (+x), around the axis through the object
centre parallel to the input camera's y axis. This follows Wonder3D's ``single_image_dataset.get_T``
(azimuth difference target - input, mod 2 pi, of cameras on a z-up sphere) and the ``front`` pose of
``mvdiffusion/data/fixed_poses`` (camera at -y looking at +y, OpenGL axes, so its right is +x).

Wonder3D's normal maps (``normal_system: front`` in its NeuS config) are expressed in the *input*
camera's OpenGL frame (x right, y up, z towards the viewer) and encoded as ``img = (n + 1) / 2``;
:func:`normals_to_view_frames` rotates them into each view's optical frame.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch

if TYPE_CHECKING:
    from unpose_core.interfaces import Float32Array, FloatArray

VIEW_NAMES = ("front", "front_right", "right", "back", "left", "front_left")
"""The generated views, in Wonder3D's order."""
VIEW_AZIMUTHS_DEG = (0.0, 45.0, 90.0, 180.0, 270.0, 315.0)
"""Nominal azimuth of each view relative to the input view, degrees."""
DOMAINS = ("normal", "color")
"""Order of the two domains in a view-set batch: all normal views first, then all colour views
(Wonder3D's ``torch.cat([normal_task_embeddings, color_task_embeddings])`` and its
``normals_pred = out[:bsz]; images_pred = out[bsz:]``)."""
NUM_VIEWS = len(VIEW_NAMES)

# Wonder3D's pipeline default (MVDiffusionImagePipeline.camera_embedding, stored as float16): per view
# (elevation of the input view, elevation difference, azimuth difference) in radians. The official
# inference paths (gradio app, README pipeline call) use this table; the non-zero elevation column
# comes from their fixed render poses, not from the nominal elevation-0 set.
_PIPELINE_CAMERAS = (
    (0.0, 0.0, 0.0),
    (0.0, -0.2362, 0.8125),
    (0.0, -0.1686, 1.6934),
    (0.0, 0.5220, 3.1406),
    (0.0, 0.6904, 4.8359),
    (0.0, 0.3733, 5.5859),
)
CameraEmbeddingKind = Literal["pipeline", "nominal"]


def camera_table(kind: CameraEmbeddingKind = "pipeline") -> Float32Array:
    """(elevation_cond, d_elevation, d_azimuth) per view, radians, shape (6, 3).

    Args:
        kind: ``pipeline``: Wonder3D's built-in table (float16 values, as its pipeline uses them);
            ``nominal``: (0, 0, azimuth) of the nominal camera set.

    """
    if kind == "pipeline":
        return np.asarray(_PIPELINE_CAMERAS, dtype=np.float16).astype(np.float32)
    return np.asarray([(0.0, 0.0, math.radians(a)) for a in VIEW_AZIMUTHS_DEG], dtype=np.float32)


def camera_embeddings(kind: CameraEmbeddingKind = "pipeline") -> torch.Tensor:
    """Return the class-label input of the UNet for one view set: (12, 10) float32, normal views first.

    Each row is ``[sin(e), cos(e)]`` of ``e = (elev_cond, d_elev, d_azim, task_normal, task_color)``
    (Wonder3D's ``e_de_da_sincos``: the one-hot task vector goes through sin/cos too).
    """
    cams = torch.from_numpy(camera_table(kind))  # (6, 3)
    rows = []
    for task in ((1.0, 0.0), (0.0, 1.0)):  # DOMAINS order: normal, colour
        e = torch.cat([cams, torch.tensor(task).expand(cams.shape[0], 2)], dim=1)  # (6, 5)
        rows.append(torch.cat([torch.sin(e), torch.cos(e)], dim=1))
    return torch.cat(rows, dim=0)


def view_poses(azimuths_deg: tuple[float, ...] = VIEW_AZIMUTHS_DEG, distance: float = 1.3) -> FloatArray:
    """Poses ``T_input_view`` (k, 4, 4) of the orthographic view cameras in the input camera's frame.

    The object centre is at ``(0, 0, distance)`` in the input frame; every view camera sits at the same
    distance from it, at elevation 0, and looks at it. For orthographic cameras the distance only
    places the frames (Wonder3D's render poses use 1.3 in units where the object fits [-1, 1]^3).
    """
    poses = np.tile(np.eye(4), (len(azimuths_deg), 1, 1))
    centre = np.array([0.0, 0.0, distance])
    for k, az in enumerate(azimuths_deg):
        a = math.radians(az)
        c, s = math.cos(a), math.sin(a)
        R = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])  # columns: view axes in the input frame
        poses[k, :3, :3] = R
        poses[k, :3, 3] = centre + R @ np.array([0.0, 0.0, -distance])
    return poses


# OpenGL camera axes (x right, y up, z back) -> optical axes (x right, y down, z forward).
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])


def normals_to_view_frames(normals_input_gl: Float32Array, T_input_view: FloatArray) -> Float32Array:
    """Rotate normals given in the input camera's OpenGL frame into each view's optical frame.

    Args:
        normals_input_gl: (k, H, W, 3) unit normals as Wonder3D decodes them (``2 img - 1``).
        T_input_view: (k, 4, 4) view poses from :func:`view_poses`.

    Returns:
        (k, H, W, 3) float32 normals in the optical frame of each view (facing the camera: n_z < 0).

    """
    R_view_gl = np.einsum("kji,jl->kil", T_input_view[:, :3, :3], _GL_TO_CV)  # R_view_input @ GL->CV
    out: Float32Array = np.einsum("kij,khwj->khwi", R_view_gl, normals_input_gl.astype(np.float64)).astype(np.float32)
    return out
