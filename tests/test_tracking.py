"""Registration, scoring and tracking against a known model on synthetic RGB-D views."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_prior_embedded_shapes import INTR, l_shape_mesh

from unpose_core.geometry.pointcloud import rotation_angle_deg
from unpose_core.interfaces import RgbdFrame
from unpose_core.sim.mesh import TexturedMesh
from unpose_core.sim.render import render_rgbd
from unpose_core.tracking import ObjectModel, Registrar, TrackerConfig, TrackingError, TrackingState, observe
from unpose_core.tracking.hypotheses import rotation_hypotheses
from unpose_core.tracking.scoring import score_poses

pytestmark = pytest.mark.usefixtures("single_torch_thread")

WALL = TexturedMesh(np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=np.float64),
                     np.array([[0, 1, 2], [0, 2, 3]], np.int32), vertex_colors=np.full((4, 3), 90, np.uint8))


@pytest.fixture(scope="module")
def mesh() -> TexturedMesh:
    return l_shape_mesh()


@pytest.fixture(scope="module")
def model(mesh: TexturedMesh) -> ObjectModel:
    pts, cols = mesh.sample_surface(30_000, seed=0)
    return ObjectModel.from_points(pts, cols)


def random_pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = [rng.uniform(-0.08, 0.08), rng.uniform(-0.05, 0.05), rng.uniform(0.4, 0.6)]
    return T


def view(mesh: TexturedMesh, T_camera_object: np.ndarray, background: bool = True) -> tuple[RgbdFrame, np.ndarray]:
    """The object with a wall 5 cm behind its centre (a real scene has depth around the object)."""
    static = []
    if background:
        T_camera_wall = np.eye(4)  # the quad lies in its z = 0 plane, facing the camera
        T_camera_wall[2, 3] = T_camera_object[2, 3] + 0.12
        static = [(WALL, T_camera_wall)]
    r = render_rgbd({1: mesh}, {1: T_camera_object}, INTR, static=static)
    return RgbdFrame(0, "camera", r.color, r.depth, INTR), r.labels == 1


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation deg)."""
    return float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]) * 1e3), rotation_angle_deg(T_est[:3, :3], T_gt[:3, :3])


def test_hypotheses_cover_the_rotation_group() -> None:
    R = rotation_hypotheses(1, 6)
    assert R.shape == (252, 3, 3)
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-9)
    probes = Rotation.random(500, random_state=3).as_matrix()
    cos = (np.einsum("pij,hij->ph", probes, R) - 1.0) / 2.0
    nearest = np.degrees(np.arccos(np.clip(cos.max(axis=1), -1, 1)))
    assert nearest.max() < 36.0  # every rotation is within ICP's reach of some hypothesis


def test_the_true_pose_outscores_perturbed_ones(mesh: TexturedMesh, model: ObjectModel) -> None:
    T = random_pose(11)
    frame, mask = view(mesh, T)
    obs = observe(frame, mask)
    bad = []
    for dt, dr in [(0.02, 0), (0, 15), (0.01, 8), (0, 180)]:
        P = T.copy()
        P[:3, 3] += dt * np.array([1.0, 0.0, 0.0])
        P[:3, :3] = Rotation.from_rotvec(np.radians(dr) * np.array([0.0, 0.6, 0.8])).as_matrix() @ P[:3, :3]
        bad.append(P)
    s = score_poses(model, np.stack([T, *bad]), obs, fine=True)
    assert s.inlier_ratio[0] > 0.9
    assert s.score[0] > s.score[1:].max()


def test_measured_surface_wins_over_a_mirrored_guess_of_it(mesh: TexturedMesh, model: ObjectModel) -> None:
    """A prior that completes the hidden side as a copy of the seen one must not win the tie."""
    from unpose_core.tracking.scoring import ScoringConfig  # noqa: PLC0415

    T = random_pose(4)
    frame, mask = view(mesh, T)
    obs = observe(frame, mask)
    # Measured: the model points facing the camera at T. Guessed: the same points turned by F, a
    # half turn about the object's y axis, so that the pose T F^-1 shows the guess where T shows them.
    R, t = T[:3, :3], T[:3, 3]
    facing = ((model.normals @ R.T) * (model.points @ R.T + t)).sum(axis=1) < 0
    seen_p, seen_n = model.points[facing], model.normals[facing]
    F = np.eye(4)
    F[:3, :3] = Rotation.from_euler("y", 180.0, degrees=True).as_matrix()
    F[:3, 3] = seen_p.mean(axis=0) - F[:3, :3] @ seen_p.mean(axis=0)
    mirrored = ObjectModel(np.concatenate([seen_p, seen_p @ F[:3, :3].T + F[:3, 3]]),
                           np.concatenate([seen_n, seen_n @ F[:3, :3].T]),
                           np.concatenate([model.colors[facing]] * 2), 0,
                           np.concatenate([np.ones(len(seen_p)), np.full(len(seen_p), 0.05)]))
    poses = np.stack([T, T @ np.linalg.inv(F)])
    plain = score_poses(mirrored, poses, obs, fine=True)
    assert abs(plain.score[0] - plain.score[1]) < 0.05  # geometry and colour alone cannot tell them apart
    assert np.allclose(plain.ranking, plain.score)
    ranked = score_poses(mirrored, poses, obs, fine=True, cfg=ScoringConfig(unmeasured_credit=0.5))
    assert np.allclose(ranked.score, plain.score)
    assert ranked.ranking[0] > ranked.ranking[1] + 0.2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_registration_recovers_a_random_pose(mesh: TexturedMesh, model: ObjectModel, seed: int) -> None:
    T = random_pose(seed)
    frame, mask = view(mesh, T)
    reg = Registrar(model).register(observe(frame, mask))
    dt, dr = pose_error(reg.T_camera_object, T)
    assert dt < 5.0
    assert dr < 5.0
    assert reg.score > 0.6


def test_tracker_follows_a_sequence_and_survives_a_lost_object(mesh: TexturedMesh, model: ObjectModel) -> None:
    T0 = random_pose(5)
    spin = np.eye(4)  # about the object's own origin, as when a robot turns it in its hand
    spin[:3, :3] = Rotation.from_euler("xyz", [2.0, 3.0, 1.0], degrees=True).as_matrix()
    shift = np.eye(4)
    shift[:3, 3] = [0.004, -0.002, 0.003]
    tracker = TrackerConfig().setup(model)
    tracker.reset(T0)
    T = T0
    errors, registrations = [], []
    for _ in range(12):
        T = shift @ T @ spin
        frame, mask = view(mesh, T)
        r = tracker.track(frame, mask)
        assert r.T_camera_object is not None
        errors.append(pose_error(r.T_camera_object, T))
        registrations.append(r.registered)
        assert r.state == TrackingState.OK
    assert max(e[0] for e in errors) < 5.0
    assert max(e[1] for e in errors) < 5.0
    assert not any(registrations)  # small motion: no re-registration needed
    # The object disappears (empty mask): the last pose is kept and the state says LOST.
    frame, mask = view(mesh, T)
    r = tracker.track(frame, np.zeros_like(mask))
    assert r.state == TrackingState.LOST
    assert r.T_camera_object is not None
    assert np.allclose(r.T_camera_object, tracker.T_camera_object)
    # It reappears far away: re-registration finds it.
    T_new = random_pose(9)
    frame, mask = view(mesh, T_new)
    r = tracker.track(frame, mask)
    assert r.registered
    assert r.state == TrackingState.OK
    dt, dr = pose_error(r.T_camera_object, T_new)
    assert dt < 5.0
    assert dr < 5.0


def test_bad_observations_raise_clear_errors(mesh: TexturedMesh) -> None:
    frame, mask = view(mesh, random_pose(1))
    with pytest.raises(TrackingError, match="masked pixels"):
        observe(frame, np.zeros_like(mask))
    nan_frame = RgbdFrame(0, "camera", frame.color, np.full_like(frame.depth, np.nan), INTR)
    with pytest.raises(TrackingError, match="masked pixels"):
        observe(nan_frame, mask)
    with pytest.raises(TrackingError, match="disagree"):
        observe(frame, mask[:-1])


def test_pose_covariance_reflects_what_the_surface_constrains(mesh: TexturedMesh, model: ObjectModel) -> None:
    T = random_pose(4)
    frame, mask = view(mesh, T)
    tracker = TrackerConfig().setup(model)
    tracker.reset(T)
    r = tracker.track(frame, mask)
    assert r.covariance is not None
    cov = r.covariance
    assert cov.shape == (6, 6)
    assert np.allclose(cov, cov.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov) >= -1e-15)
    assert np.sqrt(cov[:3, :3].diagonal()).max() < 0.002  # a textured L-shape: sub-2 mm translation sigma
    # A flat patch cannot constrain sliding along itself: that direction's variance is much larger.
    flat = ObjectModel.from_points(np.c_[np.random.default_rng(0).uniform(-0.05, 0.05, (4000, 2)), np.zeros(4000)])
    from unpose_core.tracking.icp import IcpConfig, ModelIcp  # noqa: PLC0415

    icp = ModelIcp(flat, IcpConfig())
    T_flat = np.eye(4)
    T_flat[2, 3] = 0.5
    pts = np.c_[np.random.default_rng(1).uniform(-0.04, 0.04, (1500, 2)), np.full(1500, 0.5)]
    pts[:, 2] += np.random.default_rng(2).normal(0, 0.0005, 1500)
    c = icp.covariance(pts, T_flat)
    assert c[0, 0] > 100 * c[2, 2]  # x slides, z (the normal) is pinned
