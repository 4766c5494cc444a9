"""``unpose make-bag``: convert a BOP scene folder into a rosbag2 bag shaped like a RealSense recording.

Topics (RealSense driver names, frame ``camera_color_optical_frame``): colour, aligned depth
(16UC1 mm), camera_info, an instance-label image built from ``mask_visib/`` (mono16; value = object
id) and ground-truth poses as ``unpose_msgs/ObjectArray``. Images are raw, image_transport-compressed
(colour jpeg, depth compressedDepth png, labels png), or both.

The bag is written inside a hidden temporary folder beside ``out`` and moved to ``out`` only when
complete: a missing image, a bad file or a full disk leaves no partial bag that looks valid.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from tqdm import tqdm

from unpose_core.errors import UnposeError
from unpose_core.io import bag_messages as bm
from unpose_core.io import image_codec, topics
from unpose_core.io.bags import BagWriter, Storage
from unpose_core.io.bop import BopScene, ModelInfo, load_models_info
from unpose_core.io.errors import BagError, DatasetError

if TYPE_CHECKING:
    from collections.abc import Sequence

log = logging.getLogger(__name__)
ImageMode = Literal["raw", "compressed", "both"]


@dataclass(frozen=True)
class MakeBagConfig:
    """What to put in the bag."""

    scene_dir: Path
    """BOP scene folder (holds rgb/, depth/, mask_visib/, scene_camera.json, scene_gt.json)."""
    out: Path
    """Bag folder to create (must not exist)."""
    object_ids: tuple[int, ...] = ()
    """Objects to label and give ground truth for; empty = all annotated objects."""
    models_dir: Path | None = None
    """BOP models folder for bounding boxes in the ground truth; default ``<scene>/../../models``."""
    first: int = 0
    """Index (not im_id) of the first image to take."""
    max_frames: int = 0
    """Stop after this many frames; 0 = all."""
    stride: int = 1
    """Take every stride-th image."""
    fps: float = 10.0
    """Stamps are spaced 1/fps apart (BOP scenes carry no times)."""
    start_ns: int = 1_700_000_000_000_000_000
    """Stamp of the first frame."""
    images: ImageMode = "compressed"
    storage: Storage = "mcap"
    jpeg_quality: int = 90
    png_level: int = 3
    """PNG compression of the depth, 0-9 (9 = image_transport's compressedDepth default, smallest)."""


def make_bag(cfg: MakeBagConfig, *, progress: bool = True) -> dict[str, int]:
    """Write the bag; returns message counts per topic. Frames without depth are skipped and logged.

    Raises DatasetError (scene, JSON, images), BagError (``out`` exists or cannot be created) or
    OSError (disk); then nothing is left at ``out`` nor beside it.
    """
    out = Path(cfg.out)
    if out.exists():
        msg = f"cannot create bag {out}: it already exists"
        raise BagError(msg)
    if not out.parent.is_dir():
        msg = f"cannot create bag {out}: folder {out.parent} does not exist"
        raise BagError(msg)
    scene = BopScene(cfg.scene_dir)  # a missing scene or bad JSON fails before anything is written
    try:
        staging = out.parent / f".{out.name}.partial-{os.getpid()}"
        staging.mkdir()
    except OSError as err:
        msg = f"cannot create bag {out}: {err.strerror or err}"
        raise BagError(msg) from None
    try:
        counts = _write(cfg, scene, staging / out.name, progress=progress)
        (staging / out.name).rename(out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return counts


def _write(cfg: MakeBagConfig, scene: BopScene, path: Path, *, progress: bool) -> dict[str, int]:  # noqa: C901, PLR0915
    wanted = list(cfg.object_ids) or scene.object_ids
    if missing := [o for o in wanted if o not in scene.object_ids]:
        msg = f"objects {missing} are not annotated in {cfg.scene_dir}; present: {scene.object_ids}"
        raise DatasetError(msg)
    models_dir = cfg.models_dir or cfg.scene_dir.parent.parent / "models"
    infos: dict[int, ModelInfo] = load_models_info(models_dir) if (models_dir / "models_info.json").is_file() else {}
    ids = scene.image_ids[cfg.first::max(cfg.stride, 1)]
    if cfg.max_frames > 0:
        ids = ids[: cfg.max_frames]

    raw = cfg.images in ("raw", "both")
    comp = cfg.images in ("compressed", "both")
    plan = [(topics.CAMERA_INFO, "sensor_msgs/msg/CameraInfo"),
            (topics.GROUND_TRUTH, "unpose_msgs/msg/ObjectArray")]
    if raw:
        plan += [(t, "sensor_msgs/msg/Image") for t in (topics.COLOR, topics.DEPTH, topics.MASK)]
    if comp:
        plan += [(topics.COLOR + topics.COMPRESSED_SUFFIX, "sensor_msgs/msg/CompressedImage"),
                 (topics.DEPTH + topics.COMPRESSED_DEPTH_SUFFIX, "sensor_msgs/msg/CompressedImage"),
                 (topics.MASK + topics.COMPRESSED_SUFFIX, "sensor_msgs/msg/CompressedImage")]
    counts = dict.fromkeys((t for t, _ in plan), 0)
    frame = topics.CAMERA_FRAME
    skipped = 0
    with BagWriter(path, cfg.storage) as bag:
        for topic, msgtype in plan:
            bag.add_topic(topic, msgtype)

        def put(topic: str, stamp: int, message: object) -> None:
            bag.write(topic, stamp, message)
            counts[topic] += 1

        for i, im_id in enumerate(tqdm(ids, desc="make-bag", unit="frame", disable=not progress)):
            if not scene.has_depth(im_id):
                log.warning("image %d has no depth; skipped", im_id)
                skipped += 1
                continue
            stamp = cfg.start_ns + round(i * 1e9 / cfg.fps)
            rgb, depth_mm = scene.rgb(im_id), scene.depth_mm(im_id)
            labels = scene.label_image(im_id, wanted)
            put(topics.CAMERA_INFO, stamp, bm.camera_info(stamp, frame, scene.intrinsics(im_id)))
            if raw:
                put(topics.COLOR, stamp, bm.image(stamp, frame, rgb, "rgb8"))
                put(topics.DEPTH, stamp, bm.image(stamp, frame, depth_mm, "16UC1"))
                put(topics.MASK, stamp, bm.image(stamp, frame, labels, "mono16"))
            if comp:
                fmt, data = image_codec.encode_compressed(rgb, "rgb8", "jpeg", cfg.jpeg_quality)
                put(topics.COLOR + topics.COMPRESSED_SUFFIX, stamp, bm.compressed_image(stamp, frame, fmt, data))
                fmt, data = image_codec.encode_compressed_depth(depth_mm, "16UC1", png_level=cfg.png_level)
                put(topics.DEPTH + topics.COMPRESSED_DEPTH_SUFFIX, stamp,
                    bm.compressed_image(stamp, frame, fmt, data))
                fmt, data = image_codec.encode_compressed(labels, "mono16", "png")
                put(topics.MASK + topics.COMPRESSED_SUFFIX, stamp, bm.compressed_image(stamp, frame, fmt, data))
            states = []
            for inst in scene.ground_truth(im_id):
                if inst.object_id not in wanted:
                    continue
                info = infos.get(inst.object_id)
                center = None if info is None else info.bbox_min + info.bbox_size / 2
                states.append(bm.object_state(stamp, frame, inst.object_id, inst.T_camera_object,
                                              confidence=inst.visib_fract, bbox_center=center,
                                              bbox_size=None if info is None else info.bbox_size))
            put(topics.GROUND_TRUTH, stamp, bm.object_array(stamp, frame, states))
    if skipped:
        log.warning("%d of %d frames had no depth and were skipped", skipped, len(ids))
    return counts


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point."""
    p = argparse.ArgumentParser(prog="unpose make-bag", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene_dir", type=Path, help="BOP scene folder, e.g. .../lmo/test/000002")
    p.add_argument("out", type=Path, help="bag folder to create")
    p.add_argument("--objects", type=int, nargs="*", default=[], help="object ids (default: all)")
    p.add_argument("--models", type=Path, default=None, help="BOP models folder (for bounding boxes)")
    p.add_argument("--first", type=int, default=0, help="index of the first image")
    p.add_argument("--max-frames", type=int, default=0, help="0 = all")
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--fps", type=float, default=10.0, help="frame rate of the stamps")
    p.add_argument("--images", choices=["raw", "compressed", "both"], default="compressed")
    p.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap")
    p.add_argument("--jpeg-quality", type=int, default=90)
    p.add_argument("--png-level", type=int, default=3, choices=range(10), metavar="0-9",
                   help="PNG compression of the depth (9 = smallest, image_transport's default)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = MakeBagConfig(args.scene_dir, args.out, tuple(args.objects), args.models, args.first,
                        args.max_frames, args.stride, args.fps, images=args.images, storage=args.storage,
                        jpeg_quality=args.jpeg_quality, png_level=args.png_level)
    try:
        counts = make_bag(cfg)
    except (UnposeError, OSError) as err:  # expected: missing scene or image, bad JSON, unwritable output
        text = f"{err.strerror}: {err.filename}" if isinstance(err, OSError) and err.strerror else str(err)
        print(f"unpose make-bag: {text}; no bag written", file=sys.stderr)  # noqa: T201
        return 2
    size = sum(f.stat().st_size for f in cfg.out.rglob("*") if f.is_file())
    log.info("wrote %s (%.1f MB): %s", cfg.out, size / 1e6, ", ".join(f"{t}={n}" for t, n in counts.items()))
    return 0
