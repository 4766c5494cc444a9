"""Wonder3D backend, pipeline side: generate with variance, Laplace fit, reproducibility, CLI (tiny model)."""

from __future__ import annotations

import json
import os
from dataclasses import replace
from typing import TYPE_CHECKING

os.environ["HF_HUB_OFFLINE"] = "1"  # weights are local only; the hub must never be asked

import numpy as np
import pytest
import torch
from PIL import Image

from unpose_core.prior import LaplaceConfig, LastLayerLaplace
from unpose_core.prior.wonder3d import (
    LAST_LAYER,
    PriorViewsResult,
    Wonder3DConfig,
    Wonder3DError,
    Wonder3DFittingSample,
    Wonder3DPrior,
    merge_posteriors,
    prepare_input,
)
from unpose_core.prior.wonder3d.run import main as run_main
from unpose_core.prior.wonder3d.tiny import write_tiny_checkpoint

if TYPE_CHECKING:
    from pathlib import Path

CFG = Wonder3DConfig(steps=2, mc_samples=3, decode_samples=3, resolution=32, crop_size=24, device="cpu", seed=7)


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_checkpoint(tmp_path_factory.mktemp("wonder3d_tiny"))


@pytest.fixture(scope="module")
def crop() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    rgb = (rng.random((40, 30, 3)) * 255).astype(np.uint8)
    mask = np.zeros((40, 30), dtype=bool)
    mask[6:34, 5:25] = True
    return rgb, mask


@pytest.fixture(scope="module")
def prior(tiny_ckpt: Path, crop: tuple[np.ndarray, np.ndarray]) -> Wonder3DPrior:
    prior = Wonder3DPrior.from_pretrained(tiny_ckpt, CFG)
    prior.fit_laplace([Wonder3DFittingSample(*crop)], LaplaceConfig(draws_per_batch=2))
    return prior


def test_generate_returns_six_views_with_finite_nonnegative_variance(
        prior: Wonder3DPrior, crop: tuple[np.ndarray, np.ndarray]) -> None:
    r = prior.generate(*crop)
    assert isinstance(r, PriorViewsResult)
    assert r.colors.shape == (6, 32, 32, 3)
    assert r.colors.dtype == np.uint8
    assert r.normals.shape == (6, 32, 32, 3)
    assert r.normals.dtype == np.float32
    for var in (r.color_variance, r.normal_variance):
        assert var.shape == (6, 32, 32)
        assert var.dtype == np.float32
        assert np.isfinite(var).all()
        assert (var >= 0).all()
        assert var.max() > 0  # a random model is uncertain
    assert r.masks.shape == (6, 32, 32)
    assert r.masks.dtype == np.bool_
    assert r.azimuths_deg == (0.0, 45.0, 90.0, 180.0, 270.0, 315.0)
    assert r.T_input_view.shape == (6, 4, 4)
    assert r.latent_mean.shape == r.latent_variance.shape == (12, 4, 16, 16)
    assert (r.latent_variance >= 0).all()
    assert np.isfinite(r.normals).all()
    norms = np.linalg.norm(r.normals, axis=-1)
    np.testing.assert_allclose(norms[r.masks], 1.0, atol=1e-4)
    assert (norms[~r.masks] == 0).all()
    assert len(r.diagnostics) == 2


def test_generate_is_reproducible_for_a_seed(prior: Wonder3DPrior, crop: tuple[np.ndarray, np.ndarray]) -> None:
    a, b = prior.generate(*crop, seed=3), prior.generate(*crop, seed=3)
    np.testing.assert_array_equal(a.latent_mean, b.latent_mean)
    np.testing.assert_array_equal(a.color_variance, b.color_variance)
    np.testing.assert_array_equal(a.colors, b.colors)
    c = prior.generate(*crop, seed=4)
    assert not np.array_equal(a.latent_mean, c.latent_mean)


def test_zero_posterior_variance_gives_zero_output_variance(
        prior: Wonder3DPrior, crop: tuple[np.ndarray, np.ndarray]) -> None:
    fitted = prior.laplace
    certain = fitted.posterior.with_prior_precision(float("inf"))  # Var(W) = Var(b) = 1 / inf = 0
    try:
        prior.set_laplace(LastLayerLaplace(prior.denoiser, certain, LAST_LAYER))
        r = prior.generate(*crop)
    finally:
        prior.set_laplace(fitted)
    assert (r.latent_variance == 0).all()
    assert (r.color_variance == 0).all()
    assert (r.normal_variance == 0).all()
    # without variance the engine's mean path is plain deterministic DDIM
    cond, uncond = prior.condition(prepare_input(*crop, CFG.resolution, CFG.crop_size)[0])
    np.testing.assert_allclose(r.latent_mean, prior.sample_latents(cond, uncond, CFG.seed).numpy(), atol=1e-5)


def test_laplace_fit_saves_and_reloads(prior: Wonder3DPrior, tmp_path: Path, tiny_ckpt: Path) -> None:
    path = tmp_path / "llla.safetensors"
    prior.save_laplace(path)
    other = Wonder3DPrior.from_pretrained(tiny_ckpt, replace(CFG, laplace_path=str(path)))
    a, b = prior.laplace.posterior, other.laplace.posterior
    assert a.layer_name == b.layer_name == LAST_LAYER
    assert a.num_samples == b.num_samples == 24  # 2 draws x 12 images
    torch.testing.assert_close(a.curvature_w, b.curvature_w)


def test_fit_with_ground_truth_views_and_merge_sums_curvature(
        prior: Wonder3DPrior, crop: tuple[np.ndarray, np.ndarray]) -> None:
    rng = np.random.default_rng(1)
    views = (rng.random((6, 32, 32, 3)) * 255).astype(np.uint8)
    sample = Wonder3DFittingSample(*crop, target_normals=views, target_colors=views[::-1].copy())
    fitted = prior.laplace
    try:
        lap = prior.fit_laplace([sample], LaplaceConfig(draws_per_batch=1, noise_std=None))
    finally:
        prior.set_laplace(fitted)
    assert lap.posterior.num_samples == 12
    assert lap.posterior.noise_std > 0
    p = fitted.posterior
    merged = merge_posteriors([p, p], LaplaceConfig())
    torch.testing.assert_close(merged.curvature_w, 2 * p.curvature_w)
    assert merged.num_samples == 2 * p.num_samples


def test_guidance_changes_the_sample(prior: Wonder3DPrior, crop: tuple[np.ndarray, np.ndarray]) -> None:
    guided = Wonder3DPrior(prior.components, replace(CFG, guidance_scale=3.0))
    guided.set_laplace(LastLayerLaplace(guided.denoiser, prior.laplace.posterior, LAST_LAYER))
    a, b = prior.generate(*crop), guided.generate(*crop)
    assert np.isfinite(b.color_variance).all()
    assert not np.array_equal(a.latent_mean, b.latent_mean)


def test_generate_without_posterior_or_with_bad_input_raises(
        prior: Wonder3DPrior, crop: tuple[np.ndarray, np.ndarray]) -> None:
    with pytest.raises(Wonder3DError, match="no Laplace posterior"):
        Wonder3DPrior(prior.components, CFG).generate(*crop)
    with pytest.raises(Wonder3DError, match="uint8"):
        prior.generate(crop[0].astype(np.float32), crop[1])


def test_cli_fits_generates_and_writes_views(tiny_ckpt: Path, crop: tuple[np.ndarray, np.ndarray],
                                             tmp_path: Path) -> None:
    Image.fromarray(crop[0]).save(tmp_path / "crop.png")
    Image.fromarray(crop[1].astype(np.uint8) * 255).save(tmp_path / "mask.png")
    out = tmp_path / "out"
    argv = ["--checkpoint", str(tiny_ckpt), "--image", str(tmp_path / "crop.png"), "--mask", str(tmp_path / "mask.png"),
            "--fit-laplace", str(tmp_path / "fit.safetensors"), "--fit-draws", "1", "--out", str(out), "--steps", "2",
            "--mc-samples", "2", "--decode-samples", "2", "--device", "cpu", "--resolution", "32"]
    assert run_main(argv) == 0
    assert (tmp_path / "fit.safetensors").is_file()
    for k in range(6):
        for name in ("color", "normal", "mask", "color_var", "normal_var"):
            assert (out / f"{name}_{k}.png").is_file()
    with np.load(out / "views.npz") as z:
        assert z["colors"].shape == (6, 32, 32, 3)
        assert z["color_variance"].shape == (6, 32, 32)
        assert z["T_input_view"].shape == (6, 4, 4)
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["steps"]) == 2
    bad = [*argv[:6], "--laplace", str(tmp_path / "missing.safetensors"), "--out", str(out), "--device", "cpu"]
    assert run_main(bad) == 1


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float16", "bfloat16"])
def test_half_precision_weights_run_the_whole_path(tiny_ckpt: Path, crop: tuple[np.ndarray, np.ndarray],
                                                   dtype: str) -> None:
    half = Wonder3DPrior.from_pretrained(tiny_ckpt, replace(CFG, dtype=dtype, guidance_scale=2.0))  # type: ignore[arg-type]
    half.fit_laplace([Wonder3DFittingSample(*crop)], LaplaceConfig(draws_per_batch=1))
    r = half.generate(*crop)
    assert np.isfinite(r.color_variance).all()
    assert np.isfinite(r.normals).all()
    assert r.color_variance.max() > 0
