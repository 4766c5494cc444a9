"""Model geometry under noise: surface points apart from rendering centres, sensor-noise weights, bench-field."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np
import pytest
import torch
from test_gaussians_field import RADIUS, small_field
from test_gaussians_mapping import keyframe

from unpose_core.gaussians import GaussianField, MappingConfig
from unpose_core.gaussians.sensor import SENSOR_PRESETS, DepthSensorModel
from unpose_core.sim.noise import DepthNoiseModel

if TYPE_CHECKING:
    from pathlib import Path

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def noisy(kf_az: float, kf_el: float, seed: int):
    """A sphere view with LM-O's depth noise at the view's distance, scaled up 5x to show in a test."""
    kf = keyframe(kf_az, kf_el)
    rng = np.random.default_rng(seed)
    sigma = 5 * DepthNoiseModel().b_mm_per_m2 * 1e-3 * kf.depth**2
    depth = np.where(kf.depth > 0, kf.depth + rng.normal(0.0, 1.0, kf.depth.shape) * sigma, 0.0)
    return dataclasses.replace(kf, depth=depth.astype(np.float32))


def sphere_error_mm(points: np.ndarray) -> float:
    return float(np.abs(np.linalg.norm(points, axis=1) - RADIUS).mean() * 1e3)


def map_sphere(cfg: MappingConfig) -> GaussianField:
    mapper = cfg.setup()
    for i, (az, el) in enumerate(((0, 20), (60, 10), (120, 30), (180, 15), (240, 25), (300, 10))):
        mapper.add_keyframe(noisy(az, el, seed=i))
        mapper.optimize(10)
    mapper.optimize(60, final_lr_scale=0.1)
    return mapper.field


def test_surface_points_average_noisy_depth_while_the_render_stays_the_same() -> None:
    base = map_sphere(MappingConfig(init_budget=1500, densify_budget=500, surface_points=False))
    split = map_sphere(MappingConfig(init_budget=1500, densify_budget=500, surface_points=True))
    # Rendering parameters are identical: the surface points take nothing from the render loss.
    for name in ("means", "log_radii", "colors", "opacity_logits"):
        torch.testing.assert_close(getattr(split, name), getattr(base, name), rtol=0, atol=0)
    torch.testing.assert_close(base.surface, base.means, rtol=0, atol=0)  # without the split they coincide
    published = split.to_arrays().means
    assert sphere_error_mm(published) < 0.7 * sphere_error_mm(base.to_arrays().means)
    np.testing.assert_array_equal(published, split.surface.detach().numpy())


def test_a_version_1_field_file_loads_with_surface_points_at_the_centres(tmp_path: Path) -> None:
    field = small_field()
    path = tmp_path / "old.npz"
    arrays = {n: getattr(field, n).detach().numpy() for n in ("means", "log_radii", "colors", "opacity_logits")}
    np.savez(path, format_version=np.int64(1), **arrays)
    loaded = GaussianField.load(path)
    torch.testing.assert_close(loaded.surface, field.means)
    with torch.no_grad():
        field.surface += 0.001
    field.save(tmp_path / "new.npz")
    torch.testing.assert_close(GaussianField.load(tmp_path / "new.npz").surface, field.surface)


def test_sensor_weights_fall_with_depth_and_are_one_at_the_reference() -> None:
    model = DepthSensorModel(weigh_depth=True)
    depth = np.array([[0.0, 0.3, 0.5, 1.0, 2.0]], np.float32)
    weight = model.depth_weight(depth)
    np.testing.assert_allclose(weight, [[1.0, 1.0, 1.0, 0.25, 0.0625]], rtol=1e-5)
    assert np.all(dataclasses.replace(model, weigh_depth=False).depth_weight(depth) == 1.0)
    assert SENSOR_PRESETS["kinect_v1"].sigma(np.float32(1.0)) == pytest.approx(0.003693, rel=1e-4)
    d435 = SENSOR_PRESETS["realsense_d435"]
    assert d435.sigma(np.float32(0.5)) < d435.sigma(np.float32(1.0))


def test_mapping_weighs_only_real_keyframes_depth_by_the_sensor_model() -> None:
    mapper = MappingConfig(init_budget=500).setup()
    far = keyframe(0, 20)
    real_id = mapper.add_keyframe(far)
    virtual_id = mapper.add_keyframe(dataclasses.replace(keyframe(90, 20), is_virtual=True), densify=False)
    real_w = mapper._keyframes[real_id].depth_weight.numpy()  # noqa: SLF001
    virtual_w = mapper._keyframes[virtual_id].depth_weight.numpy()  # noqa: SLF001
    assert np.all(virtual_w == 1.0)
    assert real_w.min() == 1.0  # the sphere views are at 0.3 m, nearer than the reference
    weighted = dataclasses.replace(MappingConfig(init_budget=500),
                                   depth_noise=DepthSensorModel(reference_depth_m=0.15, weigh_depth=True)).setup()
    kf_id = weighted.add_keyframe(far)
    w = weighted._keyframes[kf_id]  # noqa: SLF001
    assert float(w.depth_weight[w.mask].max()) < 0.5


def test_bench_field_rejects_a_bad_override_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from unpose_core.gaussians.bench import main  # noqa: PLC0415

    assert main(["--out", str(tmp_path), "--skip-render", "--set", "mapping.no_such_setting=1"]) == 2
    assert "no_such_setting" in capsys.readouterr().err
    assert not (tmp_path / "bench_field.json").exists()


def test_bench_field_maps_noisy_views_with_overrides(tmp_path: Path) -> None:
    import json  # noqa: PLC0415

    from conftest import SHARED_DATA  # noqa: PLC0415

    from unpose_core.gaussians.bench import main  # noqa: PLC0415

    if not (SHARED_DATA / "ycbv_models" / "025_mug").is_dir():
        pytest.skip("shared YCB-V models not found")
    args = ["--out", str(tmp_path), "--skip-render", "--objects", "025_mug", "--views", "2", "--held-out", "1",
            "--depth-noise", "clean", "lmo"]
    assert main([*args, "--set", "mapping.surface_points=false", "--set", "schedule.carve_tolerance_m=0"]) == 0
    rows = json.loads((tmp_path / "bench_field.json").read_text())["reconstruction"]
    assert [r["depth_noise"] for r in rows] == ["clean", "lmo"]
    assert all(0 <= r["precision_2mm"] <= r["precision_5mm"] <= 100 for r in rows)
    assert rows[0]["chamfer_mm"] != rows[1]["chamfer_mm"]  # the noise reached the mapped depth
