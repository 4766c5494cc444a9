"""``unpose bench --through-graph``: the benchmark's reference-view protocol through the four nodes.

The same protocol as the in-process run (:mod:`unpose_core.eval.bench`), played through the node
graph as separate processes, in lockstep so that the result is deterministic:
1. A graph is launched per (object, N, setting) with the method's ``SessionConfig`` as parameters.
2. The first reference is published (colour, depth, camera_info, instance labels); the prior node
   initialises the object, mapping builds the model, the backend starts its graph; the driver waits
   until tracking holds the model.
3. Each further reference: its camera pose goes on ``/tf`` (known poses: exact, ``tf_camera_poses:
   exact``; estimated with odometry: the odometry, ``guess``, its expected drift as the tracking node's
   ``tf_rotation_sigma_deg``), a ``unpose/capture_keyframe`` request
   for its stamp, then the frame; the driver waits for the backend's verdict and, when accepted,
   for the new model to reach tracking.
4. ``unpose/refine_models`` runs the final pass; the completed cloud and the keyframe poses are read (in
   setting "estimated" the frame tie is made again on that cloud, :mod:`unpose_core.eval.frame_tie`).
5. Test frames: tracking switches to ``estimation: per-frame`` and each frame's ObjectArray is awaited.
The graph's object frame is tied to the GT model frame at the first reference, as in process.
"""

from __future__ import annotations

import json
import signal
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import rclpy
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_msgs.msg import Header, String, UInt32
from tf2_msgs.msg import TFMessage
from unpose_msgs.msg import KeyframePoses, ObjectArray, ObjectState

from unpose_core.errors import UnposeError
from unpose_core.eval.frame_tie import retie, tie_applies
from unpose_core.eval.methods import PoseResult, Reconstruction
from unpose_core.io import topics
from unpose_core.pipeline.records import candidate_keyframe_id
from unpose_core.pipeline.tracking_stage import MIN_MODEL_POINTS
from unpose_core.tracking import ObjectModel
from unpose_ros import conversions as cv
from unpose_ros.launch import LaunchConfig, Launcher
from unpose_ros.nodes import messages
from unpose_ros.nodes.base import latched_qos, reliable_qos

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    from unpose_core.eval.protocol import Observation, ReferenceView
    from unpose_core.eval.unpose_method import UnposeMethodConfig
    from unpose_core.interfaces import FloatArray

WORLD = "bench_world"
CAMERA = "bench_camera"
FRAME_PERIOD_NS = 100_000_000
"""Stamps: the k-th frame the driver publishes is stamped 1 s + k * 0.1 s (references come before the
test frames, out of their time order, and the graph drops stamps that go back)."""


def graph_parameters(cfg: UnposeMethodConfig, *, tf_mode: str) -> dict[str, Any]:
    """The node parameters that make the graph run ``cfg`` (session.* mirrors SessionConfig)."""

    def plain(value: Any) -> Any:  # noqa: ANN401
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items() if not k.startswith("_") and v is not None}
        if isinstance(value, tuple | list):
            return [plain(v) for v in value]
        return value

    session = plain(asdict(cfg.session))
    session["identity"]["stable_frames"] = 1  # the protocol's first reference is the frame that initialises
    return {"session": session, "stats_period_s": 0.3, "inputs": {"reliable": True}, "min_mask_px": 100,
            "prior_retries": 0,  # the protocol's first reference is fixed, as in process: no later view instead
            "world_frame": WORLD if tf_mode != "none" else "", "tf_camera_poses": tf_mode,
            "relocalization_period_s": 0.0, "relocalization_wait_s": 20.0, "estimation": "tracking",
            "registration": "inline",  # every frame's answer is scored: none may be deferred
            "provisional_tracking": False,  # the protocol's poses are against the system's models only
            "candidate_buffer": 64, "history_depth": 64}


class GraphDriver(Node):
    """Publishes the benchmark's frames into the graph and collects what comes back."""

    def __init__(self, context: Context) -> None:
        """Publishers for the camera topics, TF and the graph's requests; subscriptions to its outputs."""
        super().__init__("unpose_bench_driver", context=context)
        t = topics.FrameTopics()
        qos = reliable_qos(10)
        self.color_pub = self.create_publisher(Image, t.color, qos)
        self.depth_pub = self.create_publisher(Image, t.depth, qos)
        self.info_pub = self.create_publisher(CameraInfo, t.camera_info, qos)
        self.mask_pub = self.create_publisher(Image, t.mask, qos)
        self.tf_pub = self.create_publisher(TFMessage, "/tf", reliable_qos(100))
        self.capture_pub = self.create_publisher(Header, "/unpose/capture_keyframe", qos)
        self.refine_pub = self.create_publisher(UInt32, "/unpose/refine_models", qos)
        self.cond = threading.Condition()
        self.objects: dict[int, dict[int, tuple[FloatArray, int]]] = {}
        self.stats: dict[str, dict[str, Any]] = {}
        self.poses: KeyframePoses | None = None
        self.cloud: FloatArray | None = None
        self.create_subscription(ObjectArray, "/unpose/objects", self._on_objects, reliable_qos(50))
        self.create_subscription(KeyframePoses, "/unpose/keyframe_poses", self._on_poses, latched_qos(64))
        self.create_subscription(PointCloud2, "/unpose/completed_clouds", self._on_cloud, latched_qos(64))
        for name in ("prior", "mapping", "tracking", "backend"):
            self.create_subscription(String, f"/unpose_{name}/stats", lambda m, n=name: self._on_stats(n, m),
                                     latched_qos(1))
        self.params = self.create_client(SetParameters, "/unpose_tracking/set_parameters")

    def _on_objects(self, msg: ObjectArray) -> None:
        with self.cond:
            self.objects[cv.stamp_to_ns(msg.header.stamp)] = {
                int(o.object_id): (cv.matrix_from_pose(o.pose.pose), int(o.tracking_state)) for o in msg.objects}
            self.cond.notify_all()

    def _on_poses(self, msg: KeyframePoses) -> None:
        with self.cond:
            self.poses = msg
            self.cond.notify_all()

    def _on_cloud(self, msg: PointCloud2) -> None:
        cloud = cv.point_cloud2_to_arrays(msg)
        with self.cond:
            self.cloud = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float64)
            self.cond.notify_all()

    def _on_stats(self, name: str, msg: String) -> None:
        with self.cond:
            self.stats[name] = json.loads(msg.data)
            self.cond.notify_all()

    def wait(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Wait until ``predicate()`` (called under the lock); UnposeError naming ``what`` on timeout."""
        with self.cond:
            if not self.cond.wait_for(predicate, timeout=timeout_s):
                msg = f"through-graph bench: timed out after {timeout_s:.0f} s waiting for {what}"
                raise UnposeError(msg)

    def counter(self, node: str, prefix: str) -> int:
        """Sum of a node's counters starting with ``prefix`` (call under the lock)."""
        return sum(v for k, v in self.stats.get(node, {}).get("counters", {}).items() if k.startswith(prefix))

    def publish_frame(self, obs: Observation, object_id: int, stamp_ns: int) -> None:
        """One RGB-D frame and its instance labels, every message with the same stamp."""
        f = obs.frame
        labels = (np.asarray(obs.mask) > 0).astype(np.uint16) * object_id
        self.info_pub.publish(cv.camera_info_from_intrinsics(f.intrinsics, stamp_ns, CAMERA))
        self.color_pub.publish(cv.image_msg(np.ascontiguousarray(f.color), "rgb8", stamp_ns, CAMERA))
        self.depth_pub.publish(cv.image_msg(np.ascontiguousarray(f.depth, np.float32), "32FC1", stamp_ns, CAMERA))
        self.mask_pub.publish(cv.image_msg(labels, "mono16", stamp_ns, CAMERA))

    def publish_camera_pose(self, T_world_camera: FloatArray, stamp_ns: int) -> None:
        """The camera's pose on /tf at ``stamp_ns``."""
        self.tf_pub.publish(TFMessage(transforms=[cv.transform_stamped_from_matrix(T_world_camera, stamp_ns, WORLD,
                                                                                     CAMERA)]))

    def set_estimation(self, mode: str) -> None:
        """Switch the tracking node's ``estimation`` parameter."""
        self._set_parameter("estimation", ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=mode))

    def set_tf_rotation_sigma(self, sigma_deg: float) -> None:
        """Set the tracking node's ``tf_rotation_sigma_deg`` (a reference's odometry drift; < 0 = not held)."""
        self._set_parameter("tf_rotation_sigma_deg",
                            ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(sigma_deg)))

    def _set_parameter(self, name: str, value: ParameterValue, timeout_s: float = 30.0) -> None:
        """Set one parameter of the tracking node and wait until it is accepted."""
        if not self.params.wait_for_service(timeout_sec=timeout_s):
            msg = "through-graph bench: the tracking node's parameter service is not there"
            raise UnposeError(msg)
        future = self.params.call_async(SetParameters.Request(parameters=[ParameterMsg(name=name, value=value)]))
        deadline = time.monotonic() + timeout_s
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.05)
        if not future.done() or not future.result().results[0].successful:
            msg = f"through-graph bench: the tracking node refused {name}"
            raise UnposeError(msg)


@dataclass
class GraphRun:
    """One launched graph and its driver."""

    launcher: Launcher
    context: Context
    driver: GraphDriver
    executor: SingleThreadedExecutor
    spinner: threading.Thread


class GraphMethod:
    """A :class:`~unpose_core.eval.methods.PoseMethod` whose every step runs in the node graph."""

    def __init__(self, name: str, seed: int, cfg: UnposeMethodConfig, *, step_timeout_s: float = 300.0,
                 log_dir: Path | None = None) -> None:
        """Nothing starts until :meth:`reconstruct`."""
        self.name = f"{name} (graph)"
        self.cfg = replace(cfg, session=replace(cfg.session, seed=seed))
        self.timeout = step_timeout_s
        self.log_dir = log_dir
        self.object_id = 1
        self.run: GraphRun | None = None
        self.T_gt_ours = np.eye(4)
        self.stamps: dict[int, int] = {}
        """im_id -> the stamp its frame was published with."""

    # --- graph lifetime ----------------------------------------------------------------------------
    def _start(self, tf_mode: str) -> GraphRun:
        work = Path(tempfile.mkdtemp(prefix="unpose_graph_bench_"))
        params = work / "params.yaml"
        # JSON is YAML: the ROS parameter file needs no YAML writer.
        params.write_text(json.dumps({"/**": {"ros__parameters": graph_parameters(self.cfg, tf_mode=tf_mode)}}))
        launcher = Launcher(LaunchConfig(params_file=params, model_dir="", log_dir=self.log_dir or work / "logs"))
        launcher.start()
        context = Context()
        rclpy.init(context=context)
        driver = GraphDriver(context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(driver)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        run = GraphRun(launcher, context, driver, executor, spinner)
        driver.wait(lambda: all(n in driver.stats for n in ("prior", "mapping", "tracking", "backend")),
                    self.timeout, "the four nodes' first ~/stats")
        deadline = time.monotonic() + self.timeout
        while min(p.get_subscription_count() for p in (driver.color_pub, driver.mask_pub)) < 2:
            if time.monotonic() > deadline:
                msg = "through-graph bench: prior and tracking never subscribed to the camera topics"
                raise UnposeError(msg)
            time.sleep(0.1)
        return run

    def close(self) -> None:
        """Stop the graph (idempotent)."""
        run, self.run = self.run, None
        if run is None:
            return
        run.executor.shutdown(timeout_sec=5)
        run.driver.destroy_node()
        rclpy.try_shutdown(context=run.context)
        run.launcher.stop()

    def __del__(self) -> None:
        """Never leave a graph running."""
        self.close()

    # --- protocol ----------------------------------------------------------------------------------
    def stamp_of(self, im_id: int) -> int:
        """The stamp of a dataset frame (a new one the first time it is asked for)."""
        if im_id not in self.stamps:
            self.stamps[im_id] = 1_000_000_000 + len(self.stamps) * FRAME_PERIOD_NS
        return self.stamps[im_id]

    def _frame(self, obs: Observation, *, capture: bool = False) -> dict[int, tuple[FloatArray, int]]:
        if self.run is None:
            msg = "reconstruct() must run before estimate()"
            raise UnposeError(msg)
        d, stamp = self.run.driver, self.stamp_of(obs.im_id)
        if capture:
            d.capture_pub.publish(Header(stamp=cv.time_msg(stamp)))
            time.sleep(0.05)  # the request is on another topic: let it arrive first
        d.publish_frame(obs, self.object_id, stamp)
        d.wait(lambda: stamp in d.objects, self.timeout, f"the ObjectArray of frame {obs.im_id}")
        with d.cond:
            return d.objects[stamp]

    def reconstruct(self, references: Sequence[ReferenceView]) -> Reconstruction:
        """Steps 1-4 of the module docstring."""
        first = references[0]
        if first.T_object_camera is None:
            msg = "the first reference must carry its pose: it fixes the object frame"
            raise ValueError(msg)
        known = all(r.T_object_camera is not None for r in references)
        odometry = all(r.odometry_T_ref0_camera is not None for r in references[1:])
        tf_mode = "exact" if known else "guess" if odometry else "none"
        self.run = self._start(tf_mode)
        d = self.run.driver
        if tf_mode != "none":
            d.publish_camera_pose(np.eye(4), self.stamp_of(first.observation.im_id))  # world = the first camera
        self._frame(first.observation)
        # The settled first model (mapping publishes a rough one first): what the in-process run starts from.
        d.wait(lambda: self._settled_model_tracked(d), self.timeout, "the settled first model to reach tracking")
        d.wait(lambda: d.poses is not None, self.timeout, "the first keyframe poses")
        with d.cond:
            T_ours_c0 = messages.keyframe_poses_from_msg(d.poses)[0]  # type: ignore[arg-type]
        self.T_gt_ours = first.T_object_camera @ np.linalg.inv(T_ours_c0)
        for ref in references[1:]:
            self._offer_reference(ref, first.T_object_camera)
        if len(references) > 1:
            with d.cond:
                applied = d.counter("tracking", "models.applied")
            d.refine_pub.publish(UInt32(data=self.cfg.final_iterations_per_keyframe))
            d.wait(lambda: d.counter("tracking", "models.applied") > applied, self.timeout, "the final pass")
        if self.cfg.tie_to_final_model and tie_applies(references):
            self._tie_to_final_model(first)
        recon = self._reconstruction(references)
        d.set_estimation("per-frame")
        return recon

    def _tie_to_final_model(self, first: ReferenceView) -> None:
        """As in process (:mod:`unpose_core.eval.frame_tie`), on the completed cloud the graph published."""
        assert self.run is not None  # noqa: S101 - reconstruct() started the graph
        with self.run.driver.cond:
            cloud = None if self.run.driver.cloud is None else self.run.driver.cloud.copy()
        if cloud is None or len(cloud) < MIN_MODEL_POINTS:
            return
        model = ObjectModel.from_points(cloud, max_points=self.cfg.session.model_max_points)
        self.T_gt_ours = retie(model, first, self.T_gt_ours, self.cfg.session)

    def _settled_model_tracked(self, d: GraphDriver) -> bool:
        """Mapping owes no initial steps and tracking holds its latest version (call under ``d.cond``)."""
        key = str(self.object_id)
        mapped = d.stats.get("mapping", {}).get("objects", {}).get(key)
        tracked = d.stats.get("tracking", {}).get("objects", {}).get(key)
        return (mapped is not None and tracked is not None and mapped.get("owed_iterations", 0) == 0
                and tracked["model_version"] >= mapped["version"])

    def _offer_reference(self, ref: ReferenceView, T_gt_c0: FloatArray) -> None:
        """Step 3 for one reference: its camera pose on /tf, a capture request, the frame, then the verdict."""
        assert self.run is not None  # noqa: S101 - reconstruct() started the graph
        d = self.run.driver
        stamp = self.stamp_of(ref.observation.im_id)
        if ref.T_object_camera is not None:
            d.publish_camera_pose(np.linalg.inv(T_gt_c0) @ ref.T_object_camera, stamp)
        elif ref.odometry_T_ref0_camera is not None:
            sigma = self.cfg.guess_rotation_sigma_deg(ref)  # as in process: held as far as it drifted
            d.set_tf_rotation_sigma(-1.0 if sigma is None else sigma)
            d.publish_camera_pose(ref.odometry_T_ref0_camera, stamp)
        with d.cond:
            verdicts = d.counter("backend", "candidates.")
            accepted = d.counter("backend", "candidates.accepted")
            proposed = d.counter("tracking", "keyframes.candidates")
            applied = d.counter("tracking", "models.applied")
        self._frame(ref.observation, capture=True)
        time.sleep(0.5)  # tracking's ~/stats after this frame (published every 0.3 s)
        with d.cond:
            if d.counter("tracking", "keyframes.candidates") == proposed:
                return  # not located: tracking proposed nothing
        d.wait(lambda: d.counter("backend", "candidates.") > verdicts, self.timeout, "the backend's verdict")
        with d.cond:
            fused = d.counter("backend", "candidates.accepted") > accepted
        if fused:
            d.wait(lambda: d.counter("tracking", "models.applied") > applied, self.timeout,
                   "the fused model to reach tracking")

    def _reconstruction(self, references: Sequence[ReferenceView]) -> Reconstruction:
        """Step 4: the completed cloud and the references' refined poses, in the GT model frame."""
        assert self.run is not None  # noqa: S101 - reconstruct() started the graph
        d = self.run.driver
        with d.cond:
            poses = messages.keyframe_poses_from_msg(d.poses) if d.poses is not None else {}
            cloud = d.cloud if d.cloud is not None else np.zeros((0, 3))
        by_id = {candidate_keyframe_id(self.stamp_of(r.observation.im_id)): r.observation.im_id
                 for r in references[1:]}
        first = references[0]
        ref_poses = {first.observation.im_id: first.T_object_camera}
        ref_poses |= {by_id[k]: self.T_gt_ours @ T for k, T in poses.items() if k in by_id}
        points = cloud @ self.T_gt_ours[:3, :3].T + self.T_gt_ours[:3, 3]
        return Reconstruction(points, None, ref_poses)

    def estimate(self, observation: Observation, *, mode: str = "per-frame", restart: bool = False) -> PoseResult:  # noqa: ARG002
        """Step 5: one test frame through the graph (per-frame estimation)."""
        state = self._frame(observation).get(self.object_id)
        if state is None or state[1] in (ObjectState.TRACKING_UNINITIALIZED, ObjectState.TRACKING_INITIALIZING):
            return PoseResult(None)
        T_c_ours, _ = state
        return PoseResult(T_c_ours @ np.linalg.inv(self.T_gt_ours), 0.0)

    def node_stats(self) -> dict[str, Any]:
        """The nodes' last ~/stats (written beside the results)."""
        if self.run is None:
            return {}
        with self.run.driver.cond:
            return dict(self.run.driver.stats)


def graph_factory(method: str) -> Callable[[int, Sequence[str]], GraphMethod]:
    """Factory of the graph-run twin of an unpose method (its configuration with the ``--set`` overrides)."""
    from unpose_core.config_overrides import apply_overrides  # noqa: PLC0415
    from unpose_core.eval.unpose_method import configs  # noqa: PLC0415

    cfg = configs().get(method)
    if cfg is None:
        msg = f"--through-graph runs the unpose methods ({sorted(configs())}), not {method!r}"
        raise UnposeError(msg)

    def make(seed: int, options: Sequence[str] = ()) -> GraphMethod:
        return GraphMethod(method, seed, apply_overrides(cfg, options))

    return make


def main(argv: Sequence[str] | None = None) -> int:
    """``unpose bench --through-graph ...``: :func:`unpose_core.eval.bench.main` with the graph's factory."""
    import argparse  # noqa: PLC0415
    import sys  # noqa: PLC0415

    from unpose_core.eval.bench import main as bench_main  # noqa: PLC0415

    args = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--method", default="baseline")
    pre.add_argument("--estimation", default="per-frame")
    known, _ = pre.parse_known_args(args)
    if known.estimation != "per-frame":
        print("unpose bench: --through-graph runs per-frame estimation only", file=sys.stderr)  # noqa: T201
        return 2
    try:
        factory = graph_factory(known.method)
    except UnposeError as err:
        print(f"unpose bench: {err}", file=sys.stderr)  # noqa: T201
        return 2

    def interrupt(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)  # SIGTERM too unwinds through close(): no orphaned node processes
    try:
        return bench_main(args, factory)
    except KeyboardInterrupt:
        return 130
