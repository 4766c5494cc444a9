"""Shared fixtures: ROS isolation per test, paths to bundled and shared data."""

from __future__ import annotations

import itertools
import os
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from collections.abc import Iterator

    from rclpy.context import Context

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_BAG = ROOT / "bags" / "lmo_scene2"
SHARED_DATA = Path(os.environ.get("UNPOSE_SHARED_DATA", ROOT.parent / "shared" / "data"))
_domains = itertools.count()


@pytest.fixture
def ros_env(monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """A unique ROS_DOMAIN_ID and localhost-only discovery, for this process and its children."""
    domain = 1 + (os.getpid() * 7 + next(_domains)) % 100
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return dict(os.environ)


@pytest.fixture
def context(ros_env: dict[str, str]) -> Iterator[Context]:
    """An rclpy context of the test's own, on its ROS domain, for nodes created in the test process."""
    import rclpy  # noqa: PLC0415 (the core's tests run without ROS)
    from rclpy.context import Context  # noqa: PLC0415

    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture
def lmo_scene() -> Path:
    """The LM-O scene in ../shared/data; skips when absent."""
    path = SHARED_DATA / "lmo_scene2" / "test" / "000002"
    if not path.is_dir():
        pytest.skip(f"shared data not found at {path} (set UNPOSE_SHARED_DATA)")
    return path


@pytest.fixture
def single_torch_thread() -> Iterator[None]:
    """Run torch single-threaded: with libgomp's default spin-waiting, two threads on two shared cores
    ran the Gaussian tests up to 20x slower than one (see unpose_core/gaussians/bench.py)."""
    import torch  # noqa: PLC0415

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
