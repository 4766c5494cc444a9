"""What every UnPose node shares: parameters mirrored from core configs, QoS, workers, statistics.

Threading model (the reason for the worker): subscription callbacks only parse stamps and queue work;
the heavy core calls run on one worker thread per node. A worker's queue is bounded; when it is full
the *oldest* pending item is dropped and counted, so a slow node skips frames instead of building a
backlog (``capacity=1`` is a latest-only slot, used for camera frames).
"""

from __future__ import annotations

import dataclasses
import json
import math
import resource
import threading
import time
from collections import Counter, deque
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from std_msgs.msg import String

if TYPE_CHECKING:
    from collections.abc import Callable

    from rclpy.publisher import Publisher

T = TypeVar("T")
C = TypeVar("C")

SENSOR_QOS = qos_profile_sensor_data
"""Camera inputs: best effort, keep last 5 (the RealSense driver's default)."""


def reliable_qos(depth: int = 10) -> QoSProfile:
    """Keyframes, poses, object arrays: reliable, volatile."""
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)


def latched_qos(depth: int = 1) -> QoSProfile:
    """Models and other latched data: reliable + transient local, so late joiners get the latest."""
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


class KeyedLatch:
    """A transient-local publisher that keeps the latest message of *every* key in its history.

    ROS topics have no keys: a late joiner gets the last ``depth`` samples, whatever object they
    belong to. After each publish, any key whose latest sample is about to fall out of the history
    is published again, so late joiners (a restarted tracking node) always see every object's latest.
    """

    def __init__(self, node: UnposeNode, msg_type: type, topic: str, depth: int = 32) -> None:
        """Create the publisher (reliable, transient local, keep last ``depth``)."""
        self.node = node
        self.depth = max(2, depth)
        self.publisher = node.create_publisher(msg_type, topic, latched_qos(self.depth))
        self._latest: dict[int, tuple[int, Any]] = {}
        self._count = 0
        self._lock = threading.Lock()

    def publish(self, key: int, msg: Any) -> None:  # noqa: ANN401
        """Publish ``msg`` as the latest of ``key``."""
        with self._lock:
            self._send(key, msg)
            for other, (index, old) in list(self._latest.items()):
                if other != key and self._count - index >= self.depth - 1:
                    self._send(other, old)

    def _send(self, key: int, msg: Any) -> None:  # noqa: ANN401
        self.node.publish(self.publisher, msg)
        self._latest[key] = (self._count, msg)
        self._count += 1


class NodeStats:
    """Thread-safe counters and timings of one node, published as JSON on ``~/stats``."""

    def __init__(self, window: int = 500) -> None:
        """Keep the last ``window`` samples of every timing."""
        self._lock = threading.Lock()
        self.counters: Counter[str] = Counter()
        self._timings: dict[str, deque[float]] = {}
        self._window = window
        self._started = time.monotonic()
        self.extra: dict[str, Callable[[], dict[str, int]]] = {}
        """Providers of further counters (e.g. the input synchronizer's drops)."""

    def inc(self, key: str, n: int = 1) -> None:
        """Add ``n`` to counter ``key``."""
        with self._lock:
            self.counters[key] += n

    def timing(self, key: str, seconds: float) -> None:
        """Record one duration."""
        with self._lock:
            self._timings.setdefault(key, deque(maxlen=self._window)).append(seconds)

    def get(self, key: str) -> int:
        """Return a counter's value (0 if never counted)."""
        with self._lock:
            return self.counters[key]

    def snapshot(self) -> dict[str, Any]:
        """Counters, timing summaries (ms), peak RSS (MB) and uptime."""
        with self._lock:
            counters = dict(self.counters)
            timings = {k: np.asarray(v) * 1e3 for k, v in self._timings.items() if v}
        for provider in self.extra.values():
            counters.update(provider())
        return {
            "counters": dict(sorted(counters.items())),
            "timings_ms": {k: {"n": len(v), "mean": float(v.mean()), "p50": float(np.percentile(v, 50)),
                               "p95": float(np.percentile(v, 95)), "max": float(v.max())}
                           for k, v in sorted(timings.items())},
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "uptime_s": time.monotonic() - self._started,
        }


class Worker(Generic[T]):
    """One background thread fed by a bounded queue; full queue = drop the oldest droppable item (counted).

    ``droppable(item)`` says which items may go when the queue is full (default: any). Items it keeps
    (an object's initialisation, its pose graph) are never dropped; the queue then holds more than
    ``capacity`` for a while: their producers send a few per object, where keyframe candidates come
    several a second and may be dropped (issue 17: a flood of candidates pushed a drill's
    initialisation out of the mapping queue, and the drill never got a model).

    ``handler`` gets a list: one item, or with ``batch=True`` everything pending at once (mapping
    coalesces keyframes into one optimization). Exceptions of the handler are logged and counted as
    ``<name>.errors``; the worker keeps running.

    Cooperative cancel: :meth:`stop` sets :attr:`cancel` before it joins, so a long handler that
    checks ``worker.cancel.is_set`` between steps (``Mapper.optimize(should_stop=...)``) returns in
    time instead of outliving the join timeout and aborting the process at exit.
    """

    def __init__(self, node: UnposeNode, name: str, handler: Callable[[list[T]], None], *, capacity: int = 1,
                 batch: bool = False, droppable: Callable[[T], bool] | None = None) -> None:
        """Create (not start) the worker."""
        if capacity < 1:
            msg = f"worker capacity must be >= 1, got {capacity}"
            raise ValueError(msg)
        self.node, self.name, self.handler, self.batch = node, name, handler, batch
        self._droppable = droppable
        self._queue: deque[T] = deque()
        self._capacity = capacity
        self._cond = threading.Condition()
        self._stop = False
        self._busy = False
        self.cancel = threading.Event()
        """Set when the worker is asked to stop: handlers check it between steps and return early."""
        self._thread = threading.Thread(target=self._run, name=f"{node.get_name()}.{name}", daemon=True)

    def start(self) -> None:
        """Start the thread."""
        self._thread.start()

    def submit(self, item: T) -> bool:
        """Queue ``item``; returns False when an older pending item had to be dropped for it."""
        with self._cond:
            dropped = len(self._queue) >= self._capacity and self._drop_oldest()
            self._queue.append(item)
            self._cond.notify()
        self.node.stats.inc(f"{self.name}.submitted")
        if dropped:
            self.node.stats.inc(f"{self.name}.dropped")
            self.node.warn_throttled(f"{self.name}.dropped", f"{self.name}: worker busy, dropped the oldest pending "
                                     f"item ({self.node.stats.get(self.name + '.dropped')} so far)")
        return not dropped

    def _drop_oldest(self) -> bool:
        """Remove the oldest droppable pending item (under the lock); False when none may go."""
        if self._droppable is None:
            self._queue.popleft()
            return True
        for i, pending in enumerate(self._queue):
            if self._droppable(pending):
                del self._queue[i]
                return True
        return False

    @property
    def idle(self) -> bool:
        """Nothing queued and nothing running."""
        with self._cond:
            return not self._queue and not self._busy

    @property
    def alive(self) -> bool:
        """The thread runs (started and not finished)."""
        return self._thread.is_alive()

    def request_stop(self) -> None:
        """Set :attr:`cancel` and wake the thread, without waiting (pending items are dropped)."""
        self.cancel.set()
        with self._cond:
            self._stop = True
            self._cond.notify()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Cancel the current item cooperatively, then wait for the thread (pending items are dropped)."""
        self.request_stop()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                self.node.get_logger().error(f"{self.name}: worker still busy {timeout_s:.0f} s after the stop "
                                             "request")

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                items = list(self._queue) if self.batch else [self._queue.popleft()]
                if self.batch:
                    self._queue.clear()
                self._busy = True
            t0 = time.perf_counter()
            try:
                self.handler(items)
            except Exception as err:  # noqa: BLE001
                self.node.stats.inc(f"{self.name}.errors")
                self.node.get_logger().error(f"{self.name}: {type(err).__name__}: {err}")
            finally:
                self.node.stats.timing(self.name, time.perf_counter() - t0)
                with self._cond:
                    self._busy = False


class UnposeNode(Node):
    """Base of the four nodes: parameter helpers, ``~/stats``, workers that stop with the node."""

    def __init__(self, name: str, **kwargs: Any) -> None:  # noqa: ANN401
        """Create the node, its statistics and their publisher."""
        super().__init__(name, **kwargs)
        self.stats = NodeStats()
        self._workers: list[Worker[Any]] = []
        self._stats_pub = self.create_publisher(String, "~/stats", latched_qos())
        period = self.param("stats_period_s", 2.0, "period of the ~/stats JSON (counters, timings, RSS)")
        self._log_every = max(1, round(self.param("log_period_s", 30.0, "period of the stats log line") / period))
        self._stats_ticks = 0
        self._warned_at: dict[str, float] = {}
        self.create_timer(period, self.publish_stats)

    def warn_throttled(self, key: str, text: str, period_s: float = 5.0) -> None:
        """Log ``text`` at most once per ``period_s`` for ``key``.

        rclpy's own ``throttle_duration_sec`` inspects the caller's stack on every call, logged or not
        (8 % of the tracking node's CPU while it dropped frames): hot paths check the clock here first.
        """
        now = time.monotonic()
        if now - self._warned_at.get(key, -math.inf) < period_s:
            return
        self._warned_at[key] = now
        self.get_logger().warning(text)

    # --- parameters -------------------------------------------------------------------------------
    def param(self, name: str, default: Any, description: str = "") -> Any:  # noqa: ANN401
        """Declare a read-only parameter and return its value (defaults mirror the core configs).

        ``default`` may be a ``Parameter.Type`` for a parameter without a default (value None if unset).
        """
        descriptor = ParameterDescriptor(description=description, read_only=True)
        return self.declare_parameter(name, default, descriptor).value

    def declare_config(self, prefix: str, config: C) -> C:
        """Declare one parameter per scalar (or numeric tuple) field of a core config dataclass.

        Nested configs become ``prefix.sub.field``; returns the config with the values given to the node.

        Private fields (``_target``), ``None`` defaults and non-numeric tuples are not exposed.
        """
        changes: dict[str, Any] = {}
        for f in dataclasses.fields(config):  # type: ignore[arg-type]
            if f.name.startswith("_"):
                continue
            value = getattr(config, f.name)
            key = f"{prefix}.{f.name}"
            if dataclasses.is_dataclass(value) and not isinstance(value, type):
                changes[f.name] = self.declare_config(key, value)
            elif isinstance(value, bool | int | float | str):
                changes[f.name] = self.param(key, value)
            elif isinstance(value, tuple) and value and all(isinstance(v, int | float) for v in value):
                as_float = any(isinstance(v, float) for v in value)
                got = self.param(key, [float(v) for v in value] if as_float else list(value))
                changes[f.name] = tuple(got)
        return dataclasses.replace(config, **changes)  # type: ignore[type-var]

    # --- workers and publishing ---------------------------------------------------------------------
    def make_worker(self, name: str, handler: Callable[[list[T]], None], *, capacity: int = 1,
                    batch: bool = False, droppable: Callable[[T], bool] | None = None) -> Worker[T]:
        """Create and start a worker that :meth:`destroy_node` stops."""
        worker: Worker[T] = Worker(self, name, handler, capacity=capacity, batch=batch, droppable=droppable)
        self._workers.append(worker)
        worker.start()
        return worker

    def publish(self, publisher: Publisher, msg: Any) -> None:  # noqa: ANN401
        """Publish unless the node is shutting down (workers outlive the executor briefly)."""
        if not self.context.ok():
            return
        try:
            publisher.publish(msg)
        except Exception as err:  # noqa: BLE001
            if self.context.ok():
                self.stats.inc("publish_errors")
                self.get_logger().error(f"publish on {publisher.topic_name} failed: {err}")

    def publish_stats(self) -> None:
        """Publish ``~/stats`` and, every ``log_period_s``, log a one-line summary."""
        snap = self.snapshot()
        self.publish(self._stats_pub, String(data=json.dumps(snap)))
        self._stats_ticks += 1
        if self._stats_ticks % self._log_every == 0:
            busy = ", ".join(f"{k} p50 {v['p50']:.0f} ms" for k, v in snap["timings_ms"].items())
            drops = {k: v for k, v in snap["counters"].items() if "drop" in k or "error" in k or "bad" in k}
            self.get_logger().info(f"stats: {busy or 'idle'}; problems: {drops or 'none'}; "
                                   f"peak RSS {snap['peak_rss_mb']:.0f} MB")

    def snapshot(self) -> dict[str, Any]:
        """Return what ``~/stats`` carries; nodes add their own state."""
        return self.stats.snapshot()

    @property
    def workers_idle(self) -> bool:
        """True when no worker has anything to do (tests and replays wait on this)."""
        return all(w.idle for w in self._workers)

    @property
    def workers_alive(self) -> bool:
        """True while a worker thread still runs (after destroy_node: it missed its join timeout)."""
        return any(w.alive for w in self._workers)

    def cancel_work(self) -> None:
        """Ask every worker to stop (their ``cancel`` is set) without waiting; destroy_node joins them."""
        for worker in self._workers:
            worker.request_stop()

    def destroy_node(self) -> None:
        """Cancel every worker, join them, then destroy the node."""
        self.cancel_work()
        for worker in self._workers:
            worker.stop()
        super().destroy_node()
