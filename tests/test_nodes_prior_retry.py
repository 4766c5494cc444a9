"""The prior node sets aside a first view its prior cannot be aligned to and models a later one (real node process)."""

from __future__ import annotations

import signal
import sys
import time
from itertools import islice
from typing import TYPE_CHECKING

import pytest
from conftest import ROOT
from unpose_msgs.msg import PriorViews

from unpose_core.io.rgbd_stream import iter_bag_frames

sys.path.insert(0, str(ROOT / "tests" / "helpers"))
from node_harness import LATCHED, Probe, start_node, stop

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

MUG = 14
# bags/ycb_table's mug: at frame 100 (3.3 s) it is still half behind the box and the embedded prior's
# alignment fails (ICP fitness 0.54 < 0.6); at frame 130 it fits (0.71).
REJECTED_FRAME, FITTING_FRAME = 100, 130
RETRY_S = 0.1


@pytest.fixture
def probe(ros_env: dict[str, str]) -> Iterator[Probe]:
    p = Probe()
    yield p
    p.close()


@pytest.mark.parametrize("retries", [2, 0], ids=["retry", "no-retry"])
def test_a_view_the_prior_cannot_be_aligned_to_waits_for_a_later_one(ros_env: dict[str, str], probe: Probe,
                                                                     tmp_path: Path, retries: int) -> None:
    frames = list(islice(iter_bag_frames(ROOT / "bags" / "ycb_table"), FITTING_FRAME + 1))
    log = tmp_path / "prior.log"
    probe.watch_stats("unpose_prior")
    views = probe.watch("unpose/prior_views", PriorViews, LATCHED)
    proc = start_node(["prior"], ros_env, log, ["-p", "stats_period_s:=0.3", "-p", "inputs.reliable:=true",
                                                "-p", f"objects:=[{MUG}]", "-p", "session.identity.stable_frames:=1",
                                                "-p", f"retry_period_s:={RETRY_S}", "-p", f"prior_retries:={retries}"])

    def show(index: int) -> None:
        stamp = frames[index].stamp_ns
        probe.publish_frame(frames[index])
        assert probe.spin_until(lambda: probe.stats.get("unpose_prior", {}).get("last_stamp_ns", 0) >= stamp
                                and probe.counter("unpose_prior", "frames.decoded") >= 1, 90), log.read_text()[-3000:]

    try:
        assert probe.wait_for_readers(1, 90), log.read_text()[-3000:]
        show(REJECTED_FRAME)
        if retries:
            assert probe.counter("unpose_prior", "objects.prior_retry") == 1
            assert probe.counter("unpose_prior", "objects.initialized") == 0 and not views
            time.sleep(3 * RETRY_S)  # the object is set aside for retry_period_s: a frame before that is ignored
            show(FITTING_FRAME)
        assert probe.spin_until(lambda: len(views) == 1, 30)
    finally:
        rc = stop(proc, signal.SIGINT)
    assert rc == 0, log.read_text()[-3000:]
    assert probe.counter("unpose_prior", "objects.initialized") == 1
    (published,) = views
    if retries:  # modelled from the later view, with the prior's views
        assert published.header.stamp.sec * 10**9 + published.header.stamp.nanosec == frames[FITTING_FRAME].stamp_ns
        assert len(published.views) == 6
    else:  # the view alone, as before
        assert len(published.views) == 0
        assert probe.counter("unpose_prior", "objects.prior_not_used") == 1
