"""The tracking node's threads beside its frame worker, so that no frame waits for slow work.

- A pool tracks a frame's objects in parallel (the ICP kernels release the GIL).
- Background threads run what takes 0.1-0.3 s and would stall the stream: global registrations (the
  frame meanwhile answers RELOCALIZING, the next frame tracks from the answer) and the provisional
  models of new objects (their closest-point tables). With ``registration: inline`` both run in the
  frame. Two by default: when the camera jumps, every object is lost at once, and one thread made
  the third wait for two registrations (demo, 6 runs each: 1627 against 1497 object-frames OK, median).
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, TypeVar

from unpose_core.errors import UnposeError

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable

    import numpy as np

    from unpose_core.interfaces import RgbdFrame
    from unpose_core.pipeline.records import TrackOutcome
    from unpose_ros.nodes.base import UnposeNode
    from unpose_ros.nodes.object_tracks import ObjectTrack, ObjectTracks

T = TypeVar("T")


class TrackThreads:
    """Object pool and background threads of one tracking node."""

    def __init__(self, node: UnposeNode, tracks: ObjectTracks, *, threads: int, background: bool,
                 background_threads: int = 2) -> None:
        """``threads`` > 1: objects in parallel; ``background``: slow work off the frame, on ``background_threads``.

        Each background registration holds only its own object's lock.
        """
        self.node, self.tracks = node, tracks
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="unpose_track") if threads > 1 else None
        self._background = (ThreadPoolExecutor(max(1, background_threads), thread_name_prefix="unpose_register")
                            if background else None)
        self._lock = threading.Lock()
        self._provisional_pending: set[int] = set()

    @property
    def defer_registrations(self) -> bool:
        """True when registrations run in the background."""
        return self._background is not None

    def map(self, fn: Callable[[int], T], ids: Iterable[int]) -> list[T]:
        """``fn`` of every object id, in parallel where there is a pool."""
        ids = list(ids)
        if self._pool is None or len(ids) < 2:
            return [fn(i) for i in ids]
        return list(self._pool.map(fn, ids))

    def relocate(self, track: ObjectTrack, frame: RgbdFrame, mask: np.ndarray,
                 on_done: Callable[[ObjectTrack, RgbdFrame, TrackOutcome], None]) -> None:
        """Run the stage's deferred registration of ``frame`` in the background; ``on_done(track, frame, outcome)``."""
        if self._background is None:
            msg = "relocate() needs registration: background"
            raise RuntimeError(msg)
        track.relocating = self._background.submit(self._guarded, self._relocate, track, frame, mask, on_done)

    def _relocate(self, track: ObjectTrack, frame: RgbdFrame, mask: np.ndarray,
                  on_done: Callable[[ObjectTrack, RgbdFrame, TrackOutcome], None]) -> None:
        t0 = time.perf_counter()
        try:
            with track.lock:
                outcome = track.stage.relocate(frame, mask)
        except UnposeError as err:  # a model swapped to an unusable one meanwhile: the next frame retries
            self.node.stats.inc("relocalization.errors")
            self.node.warn_throttled("relocate", f"object {track.stage.object_id}: registration failed: {err}")
            return
        self.node.stats.timing("registration", time.perf_counter() - t0)
        on_done(track, frame, outcome)

    def provisional(self, object_id: int, frame: RgbdFrame) -> ObjectTrack | None:
        """A provisional model of a new object from ``frame``: now (inline), or in the background (None now)."""
        if self._background is None:
            return self._provisional(object_id, frame)
        with self._lock:
            if object_id in self._provisional_pending:
                return None
            self._provisional_pending.add(object_id)
        self._background.submit(self._guarded, self._provisional, object_id, frame)
        return None

    def _guarded(self, fn: Callable[..., object], *args: object) -> None:
        """``fn(*args)`` on the background thread; an error is logged and counted, as a node worker's is.

        A Future would otherwise keep the exception where nobody looks.
        """
        try:
            fn(*args)
        except Exception as err:  # noqa: BLE001
            self.node.stats.inc("background.errors")
            self.node.get_logger().error(f"background: {type(err).__name__}: {err}")

    def _provisional(self, object_id: int, frame: RgbdFrame) -> ObjectTrack | None:
        try:
            track = self.tracks.start_provisional(object_id, frame)
        except (UnposeError, ValueError) as err:
            self.node.stats.inc("models.provisional_failed")
            self.node.warn_throttled("provisional", f"object {object_id}: no provisional model: {err}")
            track = None
        finally:
            with self._lock:
                self._provisional_pending.discard(object_id)
        if track is not None:
            self.node.stats.inc("models.provisional")
        return track

    def shutdown(self) -> None:
        """Wait for running work; drop what is queued."""
        for pool in (self._pool, self._background):
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)

