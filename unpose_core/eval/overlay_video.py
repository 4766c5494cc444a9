"""What the graph saw and said, as pictures: an overlay video and a contact sheet of a replay.

Every camera frame of the input bag is drawn with, for each object the graph reported at that stamp,
the outline of its reconstructed model (the latest completed cloud in the recording, in the object's
own frame) and its axes at the estimated pose, coloured by tracking state. A frame the graph gave no
answer for (dropped under load, or still starting) says so in its banner, so what the numbers count
can be seen. Reads bags with the core reader only (no ROS process needed).
"""

from __future__ import annotations

import argparse
import itertools
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from unpose_core.geometry.pointcloud import project, transform
from unpose_core.io.bags import BagReader, loop_shifts
from unpose_core.io.messages import pose_to_matrix, stamp_to_ns
from unpose_core.io.rgbd_stream import iter_bag_frames

if TYPE_CHECKING:
    from collections.abc import Iterable, Mapping, Sequence

    from unpose_core.interfaces import CameraIntrinsics, FloatArray, UInt8Array

log = logging.getLogger(__name__)

STATE_NAMES = {0: "uninitialised", 1: "initialising", 2: "ok", 3: "lost", 4: "relocalising"}
"""unpose_msgs/ObjectState TRACKING_* values."""
STATE_COLOURS = {0: (150, 150, 150), 1: (240, 200, 40), 2: (40, 220, 70), 3: (255, 140, 0), 4: (235, 50, 50)}
"""RGB per tracking state: grey, yellow, green (safe to use), orange, red."""
AXIS_COLOURS = ((235, 40, 40), (40, 220, 40), (50, 90, 255))
"""x, y, z axes in RGB."""


@dataclass(frozen=True)
class ReportedObject:
    """One object of one ObjectArray the graph published."""

    object_id: int
    state: int
    """unpose_msgs/ObjectState tracking state."""
    T_camera_object: FloatArray


@dataclass(frozen=True)
class Recording:
    """The graph's answers in a replay's recording."""

    objects: dict[int, tuple[ReportedObject, ...]]
    """Header stamp (ns) of the camera frame -> the objects reported for it."""
    models: dict[int, FloatArray]
    """Object id -> (N, 3) points of its latest completed cloud, object frame, metres."""


def cloud_points(msg: Any) -> FloatArray:  # noqa: ANN401
    """(N, 3) float64 x, y, z of a sensor_msgs/PointCloud2 whose x, y, z are float32."""
    offsets = {f.name: int(f.offset) for f in msg.fields}
    if not {"x", "y", "z"} <= offsets.keys():
        msg_ = f"point cloud has fields {sorted(offsets)}, not x, y, z"
        raise ValueError(msg_)
    n = int(msg.width) * int(msg.height)
    raw = np.frombuffer(bytes(msg.data), np.uint8)[: n * int(msg.point_step)].reshape(n, int(msg.point_step))
    dtype = np.dtype(">f4" if msg.is_bigendian else "<f4")
    cols = [raw[:, offsets[c]:offsets[c] + 4].copy().view(dtype)[:, 0] for c in "xyz"]
    return np.stack(cols, axis=1).astype(np.float64)


def read_recording(recording: Path) -> Recording:
    """ObjectArrays and the last completed cloud per object from a replay's recorded bag."""
    objects: dict[int, tuple[ReportedObject, ...]] = {}
    models: dict[int, FloatArray] = {}
    with BagReader(recording) as bag:
        wanted = [t for t in bag.topics if t.endswith(("unpose/objects", "unpose/completed_clouds"))]
        for message in bag.messages(wanted):
            msg: Any = bag.deserialize(message)
            if message.topic.endswith("completed_clouds"):
                points = cloud_points(msg)
                if len(points):
                    models[int(msg.header.frame_id.rsplit("_", 1)[-1])] = points
                continue
            objects[stamp_to_ns(msg.header.stamp)] = tuple(
                ReportedObject(int(o.object_id), int(o.tracking_state),
                               pose_to_matrix(o.pose.pose.position, o.pose.pose.orientation))
                for o in msg.objects)
    return Recording(objects, models)


def model_outline(points: FloatArray, T: FloatArray, intr: CameraIntrinsics) -> list[np.ndarray]:
    """Pixel contours of the model's silhouette: its points splatted, closed, outer boundary traced."""
    cam = transform(T, points)
    cam = cam[cam[:, 2] > 0.05]
    if not len(cam):
        return []
    uv = np.rint(project(cam, intr)).astype(np.int64)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
    if not inside.any():
        return []
    mask = np.zeros((intr.height, intr.width), np.uint8)
    mask[uv[inside, 1], uv[inside, 0]] = 255
    # Splat radius from the point spacing at this distance (a sparse cloud would leave holes).
    spacing_px = intr.fx * 0.006 / float(np.median(cam[:, 2]))
    r = int(np.clip(np.ceil(spacing_px), 2, 9))
    closed = cv2.morphologyEx(cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)),
                            cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (4 * r + 1,) * 2))
    contours, _ = cv2.findContours(closed, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return list(contours)


def draw_frame(rgb: UInt8Array, intr: CameraIntrinsics, reported: Sequence[ReportedObject] | None,
               models: Mapping[int, FloatArray], banner: str) -> UInt8Array:
    """``rgb`` with each reported object's outline and axes at its pose; ``reported`` None = no answer."""
    img = np.ascontiguousarray(rgb.copy())
    for obj in reported or ():
        colour = STATE_COLOURS.get(obj.state, (255, 255, 255))
        points = models.get(obj.object_id)
        if obj.state in (0, 1) or points is None:  # no model yet: nothing to draw but the label
            continue
        cv2.drawContours(img, model_outline(points, obj.T_camera_object, intr), -1, colour, 2, cv2.LINE_AA)
        length = 0.5 * float(np.ptp(points, axis=0).max())
        ends = transform(obj.T_camera_object, np.vstack([np.zeros(3), np.eye(3) * length]))
        if (ends[:, 2] > 0.05).all():
            uv = np.rint(project(ends, intr)).astype(int)
            for k in range(3):
                cv2.line(img, tuple(uv[0]), tuple(uv[k + 1]), AXIS_COLOURS[k], 2, cv2.LINE_AA)
            at = (int(uv[0][0]) + 6, int(uv[0][1]) - 6)
            cv2.putText(img, str(obj.object_id), at, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(img, str(obj.object_id), at, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    states = "no answer (dropped or not started)" if reported is None else "  ".join(
        f"{o.object_id}: {STATE_NAMES.get(o.state, o.state)}" for o in sorted(reported, key=lambda o: o.object_id))
    cv2.rectangle(img, (0, 0), (img.shape[1], 22), (0, 0, 0), -1)
    cv2.putText(img, f"{banner}  {states}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                cv2.LINE_AA)
    return img


def contact_sheet(frames: Sequence[UInt8Array], columns: int = 4, width: int = 320) -> UInt8Array:
    """Frames shrunk to ``width`` and tiled row by row (blank tiles pad the last row)."""
    h, w = frames[0].shape[:2]
    th = round(h * width / w)
    tiles = [cv2.resize(f, (width, th), interpolation=cv2.INTER_AREA) for f in frames]
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % columns)
    rows = [np.hstack(tiles[i:i + columns]) for i in range(0, len(tiles), columns)]
    return np.vstack(rows)


@dataclass(frozen=True)
class OverlayOutputs:
    """What :func:`write_overlays` wrote."""

    video: Path
    sheet: Path
    frames: int
    answered: int
    """Frames the graph published an ObjectArray for."""


def write_overlays(bag: Path, recording: Path, out_dir: Path, *, fps: float = 0.0, max_frames: int = 0,
                   loops: int = 1, sheet_frames: int = 12) -> OverlayOutputs:
    """``overlay.mp4`` (or ``overlay.gif`` where no MP4 encoder exists) and ``contact_sheet.png`` in ``out_dir``.

    ``fps`` 0 takes the bag's own frame rate (from its stamps); ``max_frames`` > 0 draws only the first
    frames (those a shortened replay played); ``loops`` > 1 draws every pass of a looped replay (each
    pass restamped one frame period after the last, as ``unpose replay --loops`` does).
    """
    rec = read_recording(recording)
    frames = list(itertools.islice(iter_bag_frames(bag, require_mask=False), max_frames or None))
    if not frames:
        msg = f"{bag} has no camera frames"
        raise ValueError(msg)
    shifts = loop_shifts(frames[0].stamp_ns, frames[-1].stamp_ns, len(frames), loops)  # as the replay restamps
    period_ns = (frames[-1].stamp_ns - frames[0].stamp_ns) // max(len(frames) - 1, 1)
    if fps <= 0:
        fps = 1e9 / period_ns if period_ns > 0 else 10.0
    out_dir.mkdir(parents=True, exist_ok=True)
    drawn, answered = [], 0
    for n, shift in enumerate(shifts):
        for k, frame in enumerate(frames):
            stamp = frame.stamp_ns + shift
            answered += stamp in rec.objects
            t = (stamp - frames[0].stamp_ns) * 1e-9
            drawn.append(draw_frame(frame.color, frame.intrinsics, rec.objects.get(stamp), rec.models,
                                    f"frame {k} t={t:5.2f}s" + (f" pass {n + 1}/{loops}" if loops > 1 else "")))
    video = _write_video(drawn, out_dir / "overlay.mp4", fps)
    picks = np.unique(np.linspace(0, len(drawn) - 1, min(sheet_frames, len(drawn))).round().astype(int))
    sheet = out_dir / "contact_sheet.png"
    cv2.imwrite(str(sheet), cv2.cvtColor(contact_sheet([drawn[i] for i in picks]), cv2.COLOR_RGB2BGR))
    return OverlayOutputs(video, sheet, len(drawn), answered)


def _write_video(frames: Iterable[UInt8Array], path: Path, fps: float) -> Path:
    """MP4 (OpenCV's mp4v encoder); an animated GIF through Pillow if OpenCV cannot open an MP4 writer."""
    frames = list(frames)
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
    if writer.isOpened():
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        writer.release()
        if path.is_file() and path.stat().st_size > 0:
            return path
    log.warning("no MP4 encoder in this OpenCV; writing a GIF instead")
    from PIL import Image  # noqa: PLC0415

    gif = path.with_suffix(".gif")
    images = [Image.fromarray(cv2.resize(f, (w // 2, h // 2))) for f in frames]
    images[0].save(gif, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    return gif


def main(argv: Sequence[str] | None = None) -> int:
    """``unpose overlay BAG RECORDING OUT``: draw a replay's answers on its input frames."""
    p = argparse.ArgumentParser(prog="unpose overlay", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", type=Path, help="the bag that was replayed")
    p.add_argument("recording", type=Path, help="the replay's recording (<replay out>/bag)")
    p.add_argument("out", type=Path, help="folder for overlay.mp4 and contact_sheet.png")
    p.add_argument("--fps", type=float, default=0.0, help="video frame rate (0 = the bag's)")
    p.add_argument("--max-frames", type=int, default=0, help="only the first frames (0 = all)")
    p.add_argument("--loops", type=int, default=1, help="the replay's --loops")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    res = write_overlays(a.bag, a.recording, a.out, fps=a.fps, max_frames=a.max_frames, loops=a.loops)
    print(f"{res.video}, {res.sheet}: {res.answered} of {res.frames} frames answered")  # noqa: T201
    return 0
