"""``unpose``: one command with subcommands; each imports only what it needs."""

from __future__ import annotations

import sys
from importlib import import_module
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("unpose_ros.demo", "replay the bundled bag through the node graph: poses, accuracy, timings"),
    "play": ("unpose_ros.bag_player", "publish a rosbag2 (MCAP or sqlite3) into the ROS graph"),
    "monitor": ("unpose_ros.topic_monitor", "report what arrives on topics"),
    "node": ("unpose_ros.nodes.runner", "run UnPose nodes (prior, mapping, tracking, backend, all) in this process"),
    "launch": ("unpose_ros.launch", "start the node graph (separate processes or --composed) with a parameter file"),
    "replay": ("unpose_ros.replay", "replay a bag through the node graph, record the outputs, score against GT"),
    "make-bag": ("unpose_core.io.make_bag", "convert a BOP scene into a RealSense-shaped rosbag2"),
    "make-synthetic": ("unpose_core.sim.sequence", "render synthetic RGB-D scenes of meshes in the BOP layout"),
    "overlay": ("unpose_core.eval.overlay_video", "draw a replay's poses on its frames: overlay video, contact sheet"),
    "segment": ("unpose_core.segmentation.cli", "tabletop segmenter on one RGB-D frame: labels.png and an overlay"),
    "bench": ("unpose_core.eval.bench", "run a method over the reference-view protocol and score it"),
    "bench-frame": ("unpose_core.eval.held_out_frame", "estimate a held-out (real) frame from an N-view model"),
    "bag-info": ("unpose_core.io.bag_info", "list a bag's topics, types, counts and sync drops"),
    "bench-field": ("unpose_core.gaussians.bench", "time the Gaussian renderer and score field reconstruction"),
    "bench-tracking": ("unpose_core.tracking.bench", "time and score tracking on smooth synthetic sequences"),
    "bench-backend": ("unpose_core.backend.bench", "score the pose graph, loop closure and relocalization; time them"),
    "bench-prior": ("unpose_core.prior.bench_prior", "score the embedded prior's completion and variance"),
    "bench-uncertainty": ("unpose_core.prior.bench_uncertainty", "time the LLLA/DDIM uncertainty engine"),
    "wonder3d": ("unpose_core.prior.wonder3d.run", "run the Wonder3D prior from a local checkpoint folder"),
}


def main(argv: Sequence[str] | None = None) -> int:
    """Dispatch to a subcommand's ``main``."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help") or args[0] not in SUBCOMMANDS:
        width = max(map(len, SUBCOMMANDS))
        lines = [f"  {name:<{width}}  {text}" for name, (_, text) in SUBCOMMANDS.items()]
        print("usage: unpose <command> [args]\n\ncommands:\n" + "\n".join(lines))  # noqa: T201
        return 0 if args and args[0] in ("-h", "--help") else 2
    module = SUBCOMMANDS[args[0]][0]
    if args[0] == "bench" and "--through-graph" in args:  # the same benchmark, every step in the node graph
        module = "unpose_ros.graph_bench"
    entry: Callable[[list[str]], int] = import_module(module).main
    return int(entry(args[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
