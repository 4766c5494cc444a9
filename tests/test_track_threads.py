"""The tracking node's background registrations: one object's does not wait behind another's."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import pytest
from test_realtime_tracking import frame, mesh_record, pose

from unpose_core.pipeline.config import SessionConfig
from unpose_core.pipeline.tracking_stage import TrackingStage
from unpose_core.tracking import TrackingState
from unpose_ros.nodes import messages
from unpose_ros.nodes.base import UnposeNode
from unpose_ros.nodes.object_tracks import ObjectTrack, ObjectTracks
from unpose_ros.nodes.track_threads import TrackThreads

if TYPE_CHECKING:
    from rclpy.context import Context

    from unpose_core.interfaces import RgbdFrame
    from unpose_core.pipeline.records import TrackOutcome


def lost_track() -> ObjectTrack:
    """The box's stage with its pose 10 cm off (farther than ICP reaches), its registration deferred."""
    cfg = SessionConfig(symmetry=None)
    stage = TrackingStage(cfg, 1)
    stage.set_model(mesh_record())
    assert stage.tracker is not None and stage.model is not None
    wrong = pose(0).copy()
    wrong[:3, 3] += [0.1, 0.0, 0.0]
    stage.tracker.reset(wrong)
    assert stage.track(*frame(0), defer_registration=True).result.state == TrackingState.RELOCALIZING
    return ObjectTrack(stage, messages.bbox_of(stage.model.points))


@pytest.mark.parametrize("background_threads", [2, 1])
def test_a_registration_runs_while_another_objects_waits_for_its_lock(context: Context,
                                                                       background_threads: int) -> None:
    node = UnposeNode(f"test_track_threads_{background_threads}", context=context)
    threads = TrackThreads(node, ObjectTracks(SessionConfig(), lambda *_: None), threads=2, background=True,
                           background_threads=background_threads)
    blocked, free = lost_track(), lost_track()
    f, mask = frame(0)
    done: dict[int, TrackOutcome] = {}
    finished = threading.Event()

    def on_done(track: ObjectTrack, _frame: RgbdFrame, outcome: TrackOutcome) -> None:
        done[id(track)] = outcome
        if track is free:
            finished.set()

    try:
        with blocked.lock:  # its frame thread (or a model swap) holds the first object for now
            threads.relocate(blocked, f, mask, on_done)
            threads.relocate(free, f, mask, on_done)
            if background_threads == 1:  # one thread: the second object waits behind the first
                assert not finished.wait(3.0) and not done
                return
            assert finished.wait(60.0)
            assert id(blocked) not in done
        assert done[id(free)].result.state == TrackingState.OK
    finally:
        threads.shutdown()
        node.destroy_node()
    assert done[id(blocked)].result.state == TrackingState.OK
