"""Wonder3D backend, model side: architecture, strict checkpoint loading, view/domain mixing, cameras."""

from __future__ import annotations

import json
import math
import os
import shutil
from typing import TYPE_CHECKING

os.environ["HF_HUB_OFFLINE"] = "1"  # weights are local only; the hub must never be asked

import numpy as np
import pytest
import torch
from diffusers.models.attention_processor import Attention, AttnProcessor
from safetensors.torch import load_file, save_file

from unpose_core.prior.wonder3d import (
    CheckpointError,
    Wonder3DConfig,
    Wonder3DDenoiser,
    Wonder3DError,
    Wonder3DPrior,
    camera_embeddings,
    normals_to_view_frames,
    prepare_input,
    view_poses,
)
from unpose_core.prior.wonder3d.attention import CrossDomainAttnProcessor, MultiViewAttnProcessor
from unpose_core.prior.wonder3d.checkpoint import load_components
from unpose_core.prior.wonder3d.tiny import TinyWonder3DConfig, write_tiny_checkpoint

if TYPE_CHECKING:
    from pathlib import Path

CPU = torch.device("cpu")
UNET_FILE = "unet/diffusion_pytorch_model.safetensors"


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_checkpoint(tmp_path_factory.mktemp("wonder3d_tiny"))


def _copy_ckpt(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _cond(b: int, embed_dim: int = 16, side: int = 16, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"image_latents": torch.randn(b, 4, side, side, generator=g),
            "image_embeds": torch.randn(b, 1, embed_dim, generator=g),
            "camera_embeds": camera_embeddings().repeat(b // 12, 1)}


# -- architecture and parameter names -------------------------------------------------------------------


def test_unet_has_wonder3d_parameter_names_and_conv_out_is_the_last_layer(tiny_ckpt: Path) -> None:
    unet = load_components(tiny_ckpt, CPU, torch.float32).unet
    keys = list(unet.state_dict())
    assert "down_blocks.0.attentions.0.transformer_blocks.0.attn_joint_mid.to_q.weight" in keys
    assert "mid_block.attentions.0.transformer_blocks.0.norm_joint_mid.weight" in keys
    assert "up_blocks.1.attentions.0.transformer_blocks.0.attn1.to_k.weight" in keys
    assert not any("attn_joint_last" in k for k in keys)  # cd_attention_last is off in v1.0
    assert "class_embedding.linear_1.weight" in keys
    assert unet.state_dict()["class_embedding.linear_1.weight"].shape[1] == 10
    assert unet.conv_in.weight.shape[1] == 8  # noisy latent + conditioning latent
    assert [n for n, m in unet.named_modules() if isinstance(m, torch.nn.Conv2d)][-1] == "conv_out"
    assert unet.num_multiview_blocks == 4  # down 0 (1 layer), mid (1), up 1 (layers + 1 = 2)
    with pytest.raises(Wonder3DError, match="cannot be replaced"):
        unet.set_attn_processor(AttnProcessor())


def test_tiny_checkpoint_round_trips_through_the_strict_loader(tiny_ckpt: Path) -> None:
    saved = load_file(str(tiny_ckpt / UNET_FILE))
    unet = load_components(tiny_ckpt, CPU, torch.float32).unet
    state = unet.state_dict()
    assert set(state) == set(saved)
    assert all(torch.equal(state[k], saved[k]) for k in saved)


def test_renamed_key_fails_naming_both_names(tiny_ckpt: Path, tmp_path: Path) -> None:
    ckpt = _copy_ckpt(tiny_ckpt, tmp_path / "ckpt")
    state = load_file(str(ckpt / UNET_FILE))
    old = "mid_block.attentions.0.transformer_blocks.0.attn_joint_mid.to_v.weight"
    state["mid_block.attentions.0.transformer_blocks.0.attn_cross_domain.to_v.weight"] = state.pop(old)
    save_file(state, str(ckpt / UNET_FILE))
    with pytest.raises(CheckpointError, match=r"unet checkpoint.*missing keys: mid_block\.attentions\.0\."
                                              r"transformer_blocks\.0\.attn_joint_mid\.to_v\.weight.*"
                                              r"unexpected keys: .*attn_cross_domain\.to_v\.weight"):
        Wonder3DPrior.from_pretrained(ckpt, Wonder3DConfig(device="cpu", resolution=32))


def test_missing_and_misshaped_keys_fail_loudly(tiny_ckpt: Path, tmp_path: Path) -> None:
    ckpt = _copy_ckpt(tiny_ckpt, tmp_path / "ckpt")
    state = load_file(str(ckpt / UNET_FILE))
    del state["conv_out.bias"]
    state["conv_in.weight"] = state["conv_in.weight"][:, :4].contiguous()  # an SD-shaped 4-channel conv_in
    save_file(state, str(ckpt / UNET_FILE))
    with pytest.raises(CheckpointError, match=r"missing keys: conv_out\.bias.*shape mismatches: conv_in\.weight"):
        load_components(ckpt, CPU, torch.float32)


def test_legacy_joint_attention_names_are_translated(tiny_ckpt: Path, tmp_path: Path) -> None:
    ckpt = _copy_ckpt(tiny_ckpt, tmp_path / "ckpt")
    state = load_file(str(ckpt / UNET_FILE))
    legacy = {k.replace("attn_joint_mid.", "attn_joint_twice.").replace("norm_joint_mid.", "norm_joint_twice."): v
              for k, v in state.items()}
    save_file(legacy, str(ckpt / UNET_FILE))
    config = json.loads((ckpt / "unet/config.json").read_text())
    config["joint_attention_twice"] = config.pop("cd_attention_mid")
    (ckpt / "unet/config.json").write_text(json.dumps(config))
    unet = load_components(ckpt, CPU, torch.float32, unet_overrides={}).unet
    key = "mid_block.attentions.0.transformer_blocks.0.attn_joint_mid.to_q.weight"
    assert torch.equal(unet.state_dict()[key], state[key])


def test_legacy_vae_attention_names_and_clip_position_ids_are_accepted(tiny_ckpt: Path, tmp_path: Path) -> None:
    ckpt = _copy_ckpt(tiny_ckpt, tmp_path / "ckpt")
    vae_file = ckpt / "vae/diffusion_pytorch_model.safetensors"
    state = load_file(str(vae_file))
    legacy_names = {"to_q.": "query.", "to_k.": "key.", "to_v.": "value.", "to_out.0.": "proj_attn."}
    legacy = {}
    for key, value in state.items():
        for new, old in legacy_names.items():
            if ".mid_block.attentions.0." in key:
                key = key.replace(new, old)  # noqa: PLW2901
        legacy[key] = value
    assert "decoder.mid_block.attentions.0.query.weight" in legacy
    save_file(legacy, str(vae_file))
    clip_file = ckpt / "image_encoder/model.safetensors"
    clip = load_file(str(clip_file))
    clip["vision_model.embeddings.position_ids"] = torch.arange(17)[None]  # stored by old transformers
    save_file(clip, str(clip_file))
    vae = load_components(ckpt, CPU, torch.float32).vae
    torch.testing.assert_close(vae.state_dict()["decoder.mid_block.attentions.0.to_q.weight"],
                               state["decoder.mid_block.attentions.0.to_q.weight"])


def test_unknown_unet_config_key_is_rejected(tiny_ckpt: Path, tmp_path: Path) -> None:
    ckpt = _copy_ckpt(tiny_ckpt, tmp_path / "ckpt")
    config = json.loads((ckpt / "unet/config.json").read_text())
    config["view_concat_condition"] = True
    (ckpt / "unet/config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="view_concat_condition=True is not supported"):
        load_components(ckpt, CPU, torch.float32)


def test_incomplete_folder_and_unsupported_scheduler_are_rejected(tiny_ckpt: Path, tmp_path: Path) -> None:
    partial = tmp_path / "partial"
    (partial / "unet").mkdir(parents=True)
    with pytest.raises(CheckpointError, match=r"not a Wonder3D checkpoint folder: missing vae/, image_encoder/"):
        load_components(partial, CPU, torch.float32)
    ckpt = _copy_ckpt(tiny_ckpt, tmp_path / "ckpt")
    sched = json.loads((ckpt / "scheduler/scheduler_config.json").read_text())
    sched["prediction_type"] = "v_prediction"
    (ckpt / "scheduler/scheduler_config.json").write_text(json.dumps(sched))
    with pytest.raises(CheckpointError, match="prediction_type='v_prediction'"):
        load_components(ckpt, CPU, torch.float32)


# -- view and domain mixing -----------------------------------------------------------------------------


def _eps(denoiser: Wonder3DDenoiser, x: torch.Tensor, cond: dict[str, torch.Tensor]) -> torch.Tensor:
    t = torch.full((x.shape[0],), 600, dtype=torch.int64)
    with torch.no_grad():
        out: torch.Tensor = denoiser(x, t, cond)
    return out


def test_attention_mixes_views_and_domains_within_a_view_set_only(tiny_ckpt: Path) -> None:
    denoiser = Wonder3DDenoiser(load_components(tiny_ckpt, CPU, torch.float32).unet)
    x = torch.randn(24, 4, 16, 16, generator=torch.Generator().manual_seed(1))  # two view sets
    cond = _cond(24)
    base = _eps(denoiser, x, cond)
    x2 = x.clone()
    x2[6] += 1.0  # set 0, colour domain, view 0
    diff = (_eps(denoiser, x2, cond) - base).abs().amax(dim=(1, 2, 3))
    assert torch.all(diff[7:12] > 1e-5)  # the other colour views of set 0 (multi-view attention)
    assert diff[0] > 1e-5  # normal view 0 of set 0 (cross-domain attention)
    assert torch.all(diff[12:] == 0)  # set 1 is untouched: sets never mix


def test_without_view_and_domain_attention_images_are_independent(tmp_path: Path) -> None:
    ckpt = write_tiny_checkpoint(tmp_path / "plain", TinyWonder3DConfig(cd_attention_mid=False,
                                                                         multiview_attention=False))
    unet = load_components(ckpt, CPU, torch.float32, unet_overrides={"cd_attention_mid": False}).unet
    denoiser = Wonder3DDenoiser(unet)
    x = torch.randn(12, 4, 16, 16, generator=torch.Generator().manual_seed(2))
    cond = _cond(12)
    x2 = x.clone()
    x2[6] += 1.0
    diff = (_eps(denoiser, x2, cond) - _eps(denoiser, x, cond)).abs().amax(dim=(1, 2, 3))
    assert diff[6] > 1e-5
    assert torch.all(diff[torch.arange(12) != 6] < 1e-6)


def _wonder3d_reference(attn: Attention, h: torch.Tensor, views: int, joint: bool) -> torch.Tensor:
    """Wonder3D's formulation (MVAttnProcessor / JointAttnProcessor) written out with diffusers helpers."""
    q, k, v = attn.to_q(h), attn.to_k(h), attn.to_v(h)
    if joint:  # halves of the batch are the two domains; keys of both, for both
        k = torch.cat(torch.cat(k.chunk(2), dim=1).unsqueeze(0).expand(2, -1, -1, -1).unbind(0))
        v = torch.cat(torch.cat(v.chunk(2), dim=1).unsqueeze(0).expand(2, -1, -1, -1).unbind(0))
    else:  # "(b t) d c -> b (t d) c", repeated for each view
        b = h.shape[0] // views
        k = k.reshape(b, -1, k.shape[-1]).repeat_interleave(views, dim=0)
        v = v.reshape(b, -1, v.shape[-1]).repeat_interleave(views, dim=0)
    q, k, v = attn.head_to_batch_dim(q), attn.head_to_batch_dim(k), attn.head_to_batch_dim(v)
    out = attn.batch_to_head_dim(torch.bmm(attn.get_attention_scores(q, k, None), v))
    result: torch.Tensor = attn.to_out[1](attn.to_out[0](out))
    return result


@pytest.mark.parametrize("joint", [False, True])
def test_attention_processors_match_wonder3d_formulation_for_one_view_set(joint: bool) -> None:
    torch.manual_seed(3)
    attn = Attention(query_dim=16, heads=2, dim_head=8)
    h = torch.randn(12, 10, 16)  # one view set: 2 domains x 6 views, 10 tokens each
    attn.set_processor(CrossDomainAttnProcessor(6) if joint else MultiViewAttnProcessor(6))  # type: ignore[arg-type]
    with torch.no_grad():
        torch.testing.assert_close(attn(h), _wonder3d_reference(attn, h, 6, joint), rtol=1e-5, atol=1e-6)


def test_denoiser_rejects_batches_that_are_not_whole_view_sets(tiny_ckpt: Path) -> None:
    denoiser = Wonder3DDenoiser(load_components(tiny_ckpt, CPU, torch.float32).unet)
    with pytest.raises(Wonder3DError, match="not a whole number of view sets"):
        _eps(denoiser, torch.zeros(6, 4, 16, 16), {k: v[:6] for k, v in _cond(12).items()})


# -- cameras and input ----------------------------------------------------------------------------------


def test_camera_embeddings_follow_wonder3d_sincos_layout() -> None:
    emb = camera_embeddings()
    assert emb.shape == (12, 10)
    # columns: sin(e0..e4), cos(e0..e4); e3, e4 = task one-hot, normal rows first
    torch.testing.assert_close(emb[:6, 3], torch.full((6,), math.sin(1.0)))
    torch.testing.assert_close(emb[6:, 4], torch.full((6,), math.sin(1.0)))
    torch.testing.assert_close(emb[:6, :3], emb[6:, :3])
    nominal = camera_embeddings("nominal")
    torch.testing.assert_close(nominal[2, 2], torch.tensor(math.sin(math.pi / 2)))


def test_view_cameras_orbit_the_object_centre_at_elevation_zero() -> None:
    poses = view_poses(distance=1.3)
    centre = np.array([0.0, 0.0, 1.3])
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    for T in poses:
        R, p = T[:3, :3], T[:3, 3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(R[:, 2], (centre - p) / np.linalg.norm(centre - p), atol=1e-12)  # looks at it
        assert abs(p[1]) < 1e-12  # elevation 0: same height as the input camera
        assert abs(np.linalg.norm(centre - p) - 1.3) < 1e-12
    assert poses[2, 0, 3] > 1.0  # the 90 deg ("right") camera sits on the input camera's +x side


def test_normals_facing_each_camera_point_to_minus_z_in_its_frame() -> None:
    poses = view_poses()
    # a surface facing view k's camera has normal -z_k; in the input OpenGL frame (y, z flipped)
    n_cv = -poses[:, :3, 2]
    n_gl = n_cv * np.array([1.0, -1.0, -1.0])
    out = normals_to_view_frames(np.broadcast_to(n_gl[:, None, None], (6, 2, 2, 3)).astype(np.float32), poses)
    np.testing.assert_allclose(out[:, 0, 0], np.tile([0.0, 0.0, -1.0], (6, 1)), atol=1e-6)


def test_input_is_recentred_and_scaled_on_white() -> None:
    rgb = np.zeros((50, 80, 3), dtype=np.uint8)
    mask = np.zeros((50, 80), dtype=bool)
    mask[10:30, 20:60] = True  # 40 wide, 20 high
    rgb[mask] = (200, 10, 10)
    image, tf = prepare_input(rgb, mask, resolution=64, crop_size=48)
    assert image.shape == (64, 64, 3)
    assert image.dtype == np.uint8
    assert tuple(image[0, 0]) == (255, 255, 255)
    assert tuple(image[32, 32]) == (200, 10, 10)
    rows = np.nonzero(np.any(image[..., 1] < 128, axis=1))[0]
    cols = np.nonzero(np.any(image[..., 1] < 128, axis=0))[0]
    assert cols.size == 48
    assert abs(rows.size - 24) <= 1
    np.testing.assert_allclose(tf.to_prior(np.array([[20.0, 10.0], [60.0, 30.0]])), [[8.0, 20.0], [56.0, 44.0]])
    with pytest.raises(Wonder3DError, match="mask is empty"):
        prepare_input(rgb, np.zeros_like(mask))
