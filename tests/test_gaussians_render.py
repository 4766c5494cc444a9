"""The packed-pairs renderer: agreement with a dense reference, gradients, crops, pair reuse, SE(3)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.spatial.transform import Rotation

from unpose_core.gaussians import (
    GaussianTensors,
    RenderError,
    RenderSettings,
    Roi,
    TorchBackend,
    get_backend,
    render_gaussians,
    se3_exp,
)
from unpose_core.gaussians.gsplat_backend import gsplat_available
from unpose_core.gaussians.reference import DenseReferenceBackend
from unpose_core.interfaces import CameraIntrinsics

DENSE = DenseReferenceBackend()
# Thresholds (cutoff ellipse, alpha_min, transmittance cut) make the image piecewise smooth; finite
# differences need settings where no pair sits near one, so gradchecks use these.
SMOOTH = RenderSettings(sigma_cutoff=12.0, alpha_min=1e-20, transmittance_min=1e-30, alpha_max=0.999)


def random_scene(n: int, seed: int = 0, dtype: torch.dtype = torch.float64) -> GaussianTensors:
    g = torch.Generator().manual_seed(seed)
    return GaussianTensors(
        means=torch.randn(n, 3, generator=g, dtype=dtype) * 0.05,
        radii=torch.rand(n, generator=g, dtype=dtype) * 0.01 + 0.003,
        colors=torch.rand(n, 3, generator=g, dtype=dtype),
        opacities=torch.rand(n, generator=g, dtype=dtype) * 0.9 + 0.05)


def camera_pose(distance: float = 0.4) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.2, -0.3, 0.1]).as_matrix()
    T[:3, 3] = [0.01, -0.02, distance]
    return T


INTR = CameraIntrinsics(24, 20, 30.0, 32.0, 11.5, 9.7)


pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.mark.parametrize("orthographic", [False, True])
@pytest.mark.parametrize("background", [(0.0, 0.0, 0.0), (0.2, 0.5, 1.0)])
def test_packed_render_matches_dense_reference(orthographic: bool, background: tuple[float, float, float]) -> None:
    g = random_scene(80)
    intr = CameraIntrinsics(24, 20, 300.0, 320.0, 11.5, 9.7) if orthographic else INTR
    settings = RenderSettings(background=background)
    a = render_gaussians(g, intr, camera_pose(), settings=settings, orthographic=orthographic, depth_sq_ref=0.3)
    b = render_gaussians(g, intr, camera_pose(), settings=settings, orthographic=orthographic, depth_sq_ref=0.3,
                         backend=DENSE)
    assert a.pairs is not None
    assert a.pairs.num_pairs > 100
    assert float(a.silhouette.max()) > 0.5
    for name in ("color", "depth", "silhouette", "depth_sq"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=1e-10)


def test_analytic_gradients_equal_autograd_of_dense_reference() -> None:
    # Default thresholds: the images are piecewise smooth and both renderers share the same pieces.
    g0 = random_scene(60, seed=1)
    w = torch.rand(5, INTR.height, INTR.width, generator=torch.Generator().manual_seed(2), dtype=torch.float64)

    def grads(backend: DenseReferenceBackend | None) -> list[torch.Tensor]:
        params = [t.clone().requires_grad_() for t in (g0.means, g0.radii, g0.colors, g0.opacities)]
        xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
        out = render_gaussians(GaussianTensors(*params), INTR, camera_pose(), xi=xi, backend=backend,
                               depth_sq_ref=0.4)
        assert out.depth_sq is not None
        loss = ((out.color * w[:3].permute(1, 2, 0)).sum() + (out.depth * w[3]).sum()
                + (out.silhouette * w[4]).sum() + out.depth_sq.sum())
        return list(torch.autograd.grad(loss, [*params, xi]))

    for ga, gb in zip(grads(None), grads(DENSE), strict=True):
        torch.testing.assert_close(ga, gb, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("orthographic", [False, True])
def test_gradcheck_every_parameter_and_the_pose_increment(orthographic: bool) -> None:
    g = random_scene(5, seed=3)
    intr = CameraIntrinsics(9, 8, 12.0, 13.0, 4.2, 3.6)
    if orthographic:
        intr = CameraIntrinsics(9, 8, 120.0, 130.0, 4.2, 3.6)
    params = [t.clone().requires_grad_() for t in (g.means, g.radii, g.colors, g.opacities)]
    xi = (torch.randn(6, generator=torch.Generator().manual_seed(4), dtype=torch.float64) * 0.01).requires_grad_()

    def fn(means: torch.Tensor, radii: torch.Tensor, colors: torch.Tensor, opacities: torch.Tensor,
           twist: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = render_gaussians(GaussianTensors(means, radii, colors, opacities), intr, camera_pose(0.3), xi=twist,
                               settings=SMOOTH, orthographic=orthographic, depth_sq_ref=0.3)
        assert out.depth_sq is not None
        return out.color, out.depth, out.silhouette, out.depth_sq

    assert torch.autograd.gradcheck(fn, (*params, xi), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradcheck_pose_increment_at_identity() -> None:
    g = random_scene(4, seed=5)
    intr = CameraIntrinsics(8, 7, 12.0, 12.0, 3.5, 3.0)
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)

    def fn(twist: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = render_gaussians(g, intr, camera_pose(0.3), xi=twist, settings=SMOOTH)
        return out.color, out.depth, out.silhouette

    assert torch.autograd.gradcheck(fn, (xi,), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_crop_render_equals_region_of_full_render() -> None:
    g = random_scene(120, seed=6, dtype=torch.float32)
    intr = CameraIntrinsics(64, 48, 80.0, 80.0, 31.5, 23.5)
    full = render_gaussians(g, intr, camera_pose())
    roi = Roi(13, 7, 30, 25)
    crop = render_gaussians(g, intr, camera_pose(), roi=roi)
    rows, cols = roi.slices
    assert crop.color.shape == (25, 30, 3)
    assert float(full.silhouette[rows, cols].max()) > 0.5
    torch.testing.assert_close(crop.color, full.color[rows, cols], rtol=0, atol=2e-5)
    torch.testing.assert_close(crop.depth, full.depth[rows, cols], rtol=0, atol=2e-5)
    torch.testing.assert_close(crop.silhouette, full.silhouette[rows, cols], rtol=0, atol=2e-5)


def test_reused_pair_list_reproduces_fresh_render_and_tracks_small_changes() -> None:
    g = random_scene(100, seed=7)
    first = render_gaussians(g, INTR, camera_pose())
    again = render_gaussians(g, INTR, camera_pose(), reuse=first.pairs)
    assert again.pairs is first.pairs
    torch.testing.assert_close(again.color, first.color, rtol=0, atol=1e-12)
    moved = GaussianTensors(g.means + 1e-4, g.radii, g.colors, g.opacities)
    fresh = render_gaussians(moved, INTR, camera_pose())
    reused = render_gaussians(moved, INTR, camera_pose(), reuse=first.pairs)
    assert float((reused.color - fresh.color).abs().max()) < 0.02


def test_pair_list_of_another_field_size_is_not_reused() -> None:
    first = render_gaussians(random_scene(50), INTR, camera_pose())
    other = render_gaussians(random_scene(51), INTR, camera_pose(), reuse=first.pairs)
    assert other.pairs is not first.pairs


def test_nothing_visible_renders_empty_images() -> None:
    g = random_scene(10)
    behind = camera_pose(-1.0)
    out = render_gaussians(g, INTR, behind)
    assert out.pairs is not None
    assert out.pairs.num_pairs == 0
    assert float(out.silhouette.abs().max()) == 0.0
    assert float(out.depth.abs().max()) == 0.0


def test_render_follows_the_dtype_of_the_gaussians() -> None:
    g = random_scene(30, dtype=torch.float32)
    out = render_gaussians(g, INTR, camera_pose())
    assert out.color.dtype == torch.float32
    assert out.color.device == g.means.device


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_render_on_cuda_matches_cpu() -> None:
    g = random_scene(60, dtype=torch.float32)
    gc = GaussianTensors(*(t.cuda() for t in (g.means, g.radii, g.colors, g.opacities)))
    a = render_gaussians(g, INTR, camera_pose())
    b = render_gaussians(gc, INTR, camera_pose())
    assert b.color.is_cuda
    torch.testing.assert_close(b.color.cpu(), a.color, rtol=0, atol=1e-5)


def test_render_rejects_a_pose_that_is_not_4x4() -> None:
    with pytest.raises(RenderError, match="4x4"):
        render_gaussians(random_scene(3), INTR, np.eye(3))


def test_empty_crop_is_rejected() -> None:
    with pytest.raises(RenderError, match="empty crop"):
        render_gaussians(random_scene(3), INTR, camera_pose(), roi=Roi(0, 0, 0, 5))


def test_se3_exp_matches_matrix_exponential_and_is_identity_at_zero() -> None:
    xi = torch.tensor([0.1, -0.2, 0.3, 0.4, -0.5, 0.6], dtype=torch.float64)
    twist = np.zeros((4, 4))
    w = xi[3:].numpy()
    twist[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    twist[:3, 3] = xi[:3].numpy()
    np.testing.assert_allclose(se3_exp(xi).numpy(), scipy.linalg.expm(twist), atol=1e-12)
    np.testing.assert_allclose(se3_exp(torch.zeros(6, dtype=torch.float64)).numpy(), np.eye(4), atol=0)
    small = torch.tensor([0.0, 0.0, 0.0, 1e-5, 2e-5, -1e-5], dtype=torch.float64)
    twist[:] = 0
    twist[:3, :3] = [[0, 1e-5, 2e-5], [-1e-5, 0, -1e-5], [-2e-5, 1e-5, 0]]
    np.testing.assert_allclose(se3_exp(small).numpy(), scipy.linalg.expm(twist), atol=1e-15)


def test_se3_exp_gradient_is_finite_at_zero() -> None:
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(se3_exp, (xi,), eps=1e-6, atol=1e-8)
    xi2 = torch.tensor([0.0, 0.0, 0.0, 0.3, 0.2, -0.1], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(se3_exp, (xi2,), eps=1e-6, atol=1e-8)


def test_backend_selection_falls_back_to_torch_and_reports_a_missing_gsplat() -> None:
    assert isinstance(get_backend("auto", "cpu"), TorchBackend)
    assert isinstance(get_backend("torch"), TorchBackend)
    if not gsplat_available():
        with pytest.raises(RenderError, match="gsplat is not installed"):
            get_backend("gsplat")
    with pytest.raises(RenderError, match="unknown render backend"):
        get_backend("vulkan", "cuda")  # type: ignore[arg-type]
