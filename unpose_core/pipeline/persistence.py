"""Saving and resuming an in-process session: the field, the real keyframes' images, the pose state.

Layout of a session folder: ``field.npz`` (the Gaussian field), ``keyframe_<id>.npz`` per real
keyframe (images and camera; written once, they never change), ``session.json`` (format version,
model version, keyframe poses, last pose). Every file is written to a temporary name and renamed,
so a kill mid-save leaves the previous state readable.
"""

from __future__ import annotations

import json
import logging
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.gaussians.field import GaussianField
from unpose_core.gaussians.keyframe import Keyframe
from unpose_core.interfaces import CameraIntrinsics
from unpose_core.pipeline.mapping_stage import MappingStage
from unpose_core.pipeline.prior_stage import PipelineError

if TYPE_CHECKING:
    from pathlib import Path

    from unpose_core.pipeline.config import SessionConfig
    from unpose_core.pipeline.session import ObjectSession

log = logging.getLogger(__name__)
SESSION_FILE_VERSION = 2
"""2: keyframe ids are the graph's (0 = first view, stamp-based ids for later ones)."""


def _keyframe_path(directory: Path, keyframe_id: int) -> Path:
    return directory / f"keyframe_{keyframe_id:010d}.npz"


def save_session(session: ObjectSession, directory: Path) -> None:
    """Write ``session`` to ``directory`` (see the module docstring)."""
    mapping = session.mapping
    if mapping is None:
        msg = "session not initialised: nothing to save"
        raise PipelineError(msg)
    directory.mkdir(parents=True, exist_ok=True)
    session.field.save(directory / "field.npz")
    real = mapping.real_keyframes
    for kf_id in real:
        path = _keyframe_path(directory, kf_id)
        if path.exists():
            continue
        kf = mapping.keyframe(kf_id)
        i = kf.intrinsics
        tmp = path.with_suffix(".tmp")
        with tmp.open("wb") as f:
            np.savez_compressed(f, color=kf.color, depth=kf.depth, mask=kf.mask,
                                camera=np.array([i.width, i.height, i.fx, i.fy, i.cx, i.cy]))
        tmp.replace(path)
    tracker = session.tracker
    meta = {"format_version": SESSION_FILE_VERSION, "version": mapping.version,
            "real_keyframes": {str(k): np.asarray(v).tolist() for k, v in real.items()},
            "T_camera_object": None if tracker is None or tracker.T_camera_object is None
            else tracker.T_camera_object.tolist()}
    tmp = directory / "session.json.tmp"
    tmp.write_text(json.dumps(meta))
    tmp.replace(directory / "session.json")


def load_session(directory: Path, cfg: SessionConfig | None = None) -> ObjectSession:
    """Resume a session saved by :func:`save_session`.

    Raises:
        PipelineError: When ``session.json`` is missing, unreadable or of another format version.

    """
    from unpose_core.pipeline.config import SessionConfig  # noqa: PLC0415
    from unpose_core.pipeline.session import ObjectSession  # noqa: PLC0415

    try:
        meta = json.loads((directory / "session.json").read_text())
    except (OSError, ValueError) as err:
        msg = f"cannot read session state in {directory}: {err}"
        raise PipelineError(msg) from None
    if meta.get("format_version") != SESSION_FILE_VERSION:
        msg = f"{directory}: unsupported session file version {meta.get('format_version')}"
        raise PipelineError(msg)
    cfg = cfg or SessionConfig()
    session = ObjectSession(cfg, build_prior=False)
    mapper = cfg.mapping.setup(GaussianField.load(directory / "field.npz", device=cfg.mapping.device))
    mapping = MappingStage(cfg, session.object_id, mapper, version=int(meta["version"]))
    real: dict[int, Keyframe] = {}
    for k, T in meta["real_keyframes"].items():
        try:
            with np.load(_keyframe_path(directory, int(k))) as z:
                w, h, fx, fy, cx, cy = z["camera"].tolist()
                real[int(k)] = Keyframe(z["color"], z["depth"], z["mask"].astype(bool),
                                        CameraIntrinsics(int(w), int(h), fx, fy, cx, cy), np.asarray(T, np.float64))
        except (OSError, KeyError, ValueError) as err:
            log.warning("keyframe %s of %s not restored: %s", k, directory, err)
    for kf_id, kf in sorted(real.items()):
        mapping.restore_keyframe(kf_id, kf)
    session.mapping = mapping
    session.backend.restore(real)
    session._publish_model()  # noqa: SLF001
    session.tracking.set_keyframe_poses(session.backend.record())
    T = meta.get("T_camera_object")
    session.tracking.reset(None if T is None else np.asarray(T))
    return session
