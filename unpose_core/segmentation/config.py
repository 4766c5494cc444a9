"""Parameters of the tabletop segmenter: working volume, support plane, clustering, id tracking.

Every field is a plain scalar or a numeric tuple, so a node mirrors them one to one as ROS parameters
(``segmenter.volume.max_depth_m`` ...). Lengths are metres, sizes of clusters are pixels of the
input image.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class VolumeConfig:
    """Where objects may be: a depth range and an optional box in the camera's optical frame."""

    min_depth_m: float = 0.2
    """Nearer depth is ignored (the RealSense D4xx minimum range is about 0.2-0.3 m)."""
    max_depth_m: float = 2.0
    """Farther depth is ignored (walls, the floor beyond the table)."""
    use_box: bool = False
    """Also keep only points inside ``box_min_m``..``box_max_m`` (camera frame)."""
    box_min_m: tuple[float, float, float] = (-1.0, -1.0, 0.0)
    """Lower corner (x, y, z) of the box, camera optical frame."""
    box_max_m: tuple[float, float, float] = (1.0, 1.0, 2.0)
    """Upper corner (x, y, z) of the box, camera optical frame."""


@dataclass(frozen=True)
class PlaneConfig:
    """RANSAC for the support plane (the table top) on a subsampled depth cloud."""

    distance_m: float = 0.012
    """Points closer than this to the plane belong to the table; objects start above it."""
    stride_px: int = 4
    """Pixel stride of the cloud the plane is fitted on (4 = 160x120 samples at 640x480)."""
    max_points: int = 2000
    """At most this many of those samples score each hypothesis."""
    iterations: int = 128
    """Plane hypotheses per frame (the previous frame's plane is tried as well)."""
    min_inlier_fraction: float = 0.15
    """A plane needs at least this share of the valid samples; otherwise the frame has no table."""
    highest: bool = True
    """Prefer a higher parallel plane that holds ``upper_fraction`` of the samples and is wider than
    ``min_table_extent_m``: a table seen with the floor around it is the support, not the floor."""
    upper_fraction: float = 0.1
    """Share of the valid samples a higher parallel plane needs to replace the first one."""
    min_table_extent_m: float = 0.4
    """A higher plane must span more than this (2-98 % of its inliers along one axis) to be the table."""
    min_table_step_m: float = 0.25
    """... and must lie this much above the first plane (a table over the floor, not a box lid)."""
    parallel_deg: float = 10.0
    """Largest angle between the first plane and a higher one that may replace it."""
    max_height_m: float = 0.6
    """Points higher above the plane than this are ignored (people, shelves above the table)."""
    within_table: bool = True
    """Keep only points whose foot on the plane lies inside the table's outline (the convex hull of
    the largest connected region of plane inliers); drops the floor and furniture beyond the table."""
    hull_margin_m: float = 0.02
    """The table outline is grown by this much before the test."""
    keep_previous_fraction: float = 0.9
    """The previous frame's plane is refitted and kept, with no new search, while it holds this share of
    the inliers it had (a camera over a table sees the same plane frame after frame); 0 = search every frame."""
    search_every: int = 30
    """... but a full search (RANSAC and the higher-plane step) runs at least every this many frames."""
    seed: int = 0
    """Seed of the hypothesis sampler (results are reproducible)."""


@dataclass(frozen=True)
class ClusterConfig:
    """Euclidean clustering of the points above the plane as connected components of a voxel grid."""

    stride_px: int = 2
    """Pixel stride of the cloud that is clustered (2 = 320x240 samples at 640x480); the label image
    is then filled at full resolution: each pixel above the table takes its sample's cluster."""
    voxel_m: float = 0.006
    """Voxel edge: two points are in one cluster when a chain of touching (26-neighbour) occupied
    voxels joins them, i.e. gaps under ``voxel_m`` always join and gaps over ``2 * sqrt(3) * voxel_m``
    never do."""
    min_pixels: int = 300
    """Smaller clusters (in pixels of the input image) are dropped as noise."""
    max_extent_m: float = 0.8
    """Clusters larger than this along any axis are dropped (not a tabletop object)."""


@dataclass(frozen=True)
class TrackIdConfig:
    """Association of this frame's clusters with the previous frame's objects."""

    max_centroid_distance_m: float = 0.06
    """A cluster may keep an id if its centroid moved less than this ..."""
    min_iou: float = 0.3
    """... or if its mask overlaps the object's last mask by at least this IoU."""
    iou_weight: float = 1.0
    """Cost of a pairing = centroid distance / max_centroid_distance_m + iou_weight * (1 - IoU)."""
    max_missing_frames: int = 5
    """An object unseen for more frames than this has left (its id is never reused)."""
    confirm_frames: int = 1
    """A new cluster gets into the label image after this many consecutive frames (1 = at once)."""


@dataclass(frozen=True)
class SegmenterConfig:
    """The whole tabletop segmenter."""

    volume: VolumeConfig = field(default_factory=VolumeConfig)
    plane: PlaneConfig = field(default_factory=PlaneConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    ids: TrackIdConfig = field(default_factory=TrackIdConfig)
