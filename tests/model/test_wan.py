"""The official preset's Wan2.2 video encoder (model/video/wan.py) on a tiny random Wan saved to disk.

The tiny model (2 blocks, 32 wide, the Wan2.2 VAE layout at base width 8) is written with
``save_pretrained`` and loaded back through ``load_wan``, the code path of the real checkpoint. The
full TI2V-5B layout is checked on the meta device (shapes only, no weights).
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

pytest.importorskip("diffusers", reason="the Wan encoder needs the optional extra: pip install '.[wan]'")

from model.video import wan  # noqa: E402
from tests.model.wan_tiny import TINY_TRANSFORMER, TINY_VAE, build_tiny_wan  # noqa: E402


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return build_tiny_wan(tmp_path_factory.mktemp("wan"))


@pytest.fixture(scope="module")
def models(tiny_dir):
    torch.set_num_threads(1)
    return wan.load_wan(tiny_dir, transformer_config=TINY_TRANSFORMER, vae_config=TINY_VAE)


def _clip(frames: int = 9, size: int = 64, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, frames, size, size, generator=g) * 2 - 1


def _context(models: wan.WanModels) -> torch.Tensor:
    return wan.pad_context(wan.load_context_null()).float()


#################################################################################
#                            Layout and constants                               #
#################################################################################


def test_full_ti2v_5b_layout_on_meta():
    """5.0 B parameters; a 65-frame 256² clip → latent (1, 48, 17, 16, 16) → 1,088 × 3,072 tokens."""
    from diffusers import AutoencoderKLWan, WanTransformer3DModel

    with torch.device("meta"):
        transformer = WanTransformer3DModel(**wan.TI2V_5B_TRANSFORMER)
        vae = AutoencoderKLWan(**wan.TI2V_5B_VAE, latents_mean=[0.0] * 48, latents_std=[1.0] * 48)
    assert len(transformer.blocks) == 30
    assert 4.9e9 < sum(p.numel() for p in transformer.parameters()) < 5.1e9
    assert tuple(transformer.patch_embedding.weight.shape) == (3072, 48, 1, 2, 2)
    latents = wan.encode_latents(vae, torch.empty(1, 3, 65, 256, 256, device="meta"))
    assert tuple(latents.shape) == (1, 48, 17, 16, 16)
    feats = wan.block_features(transformer, latents, torch.empty(1, 512, 4096, device="meta"), wan.DEFAULT_BLOCK)
    assert tuple(feats.shape) == (1, 1088, 3072)
    assert wan.token_count(64, 256) == 1088


def test_context_null_is_the_release_copy():
    from pathlib import Path

    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "official" / "wan_context_null.safetensors"
    if fixture.exists():
        assert hashlib.sha256(wan.CONTEXT_NULL.read_bytes()).digest() == hashlib.sha256(fixture.read_bytes()).digest()
    ctx = wan.load_context_null()
    assert ctx.shape == (1, 4096) and ctx.dtype == torch.bfloat16
    assert abs(float(ctx.float().norm()) - 1.649) < 1e-3
    padded = wan.pad_context(ctx)
    assert padded.shape == (1, 512, 4096)
    assert torch.equal(padded[0, 0], ctx[0]) and not padded[0, 1:].any()


#################################################################################
#                               Preprocessing                                   #
#################################################################################


def test_center_crop_uses_torchvision_rounding():
    # offsets round(d / 2) with Python's half-to-even rounding: d = 1 → 0, 3 → 2, 5 → 2, 4 → 2
    assert wan.center_crop_box(41, 40) == (0, 0, 40)
    assert wan.center_crop_box(43, 40) == (2, 0, 40)
    assert wan.center_crop_box(40, 45) == (0, 2, 40)
    assert wan.center_crop_box(40, 44) == (0, 2, 40)
    assert wan.center_crop_box(30, 30) == (0, 0, 30)


def test_preprocess_matches_the_release_on_a_synthetic_video():
    """First T frames, crop, LANCZOS 256, [-1, 1], first frame duplicated → (3, T + 1, 256, 256)."""
    from PIL import Image

    rng = np.random.default_rng(3)
    T, H, W = 6, 43, 60  # width − height = 17: offset round(8.5) = 8 (half to even)
    frames = rng.integers(0, 256, size=(T + 3, H, W, 3), dtype=np.uint8)
    frames[:, :, :8] = 0  # columns cut away by the crop: they must not leak in
    clip = wan.preprocess_frames(frames, num_frames=T, size=256)
    assert clip.shape == (3, T + 1, 256, 256) and clip.dtype == torch.float32
    assert torch.equal(clip[:, 0], clip[:, 1])  # the first frame, duplicated
    for i in range(T):
        img = Image.fromarray(np.ascontiguousarray(frames[i, :, 8 : 8 + 43])).resize((256, 256), Image.LANCZOS)
        want = torch.from_numpy(np.asarray(img, dtype=np.float32) / 127.5 - 1.0).permute(2, 0, 1)
        torch.testing.assert_close(clip[:, i + 1], want, atol=1e-6, rtol=0)
    assert float(clip.min()) >= -1.0 and float(clip.max()) <= 1.0
    with pytest.raises(ValueError, match="frames"):
        wan.preprocess_frames(frames[:3], num_frames=T)


#################################################################################
#                              Whole-clip VAE encode                            #
#################################################################################


def test_encode_is_whole_clip_with_zero_padded_temporal_downsampling(models):
    vae = models.vae
    clip = _clip(9)
    seen: list[torch.Tensor] = []
    convs = [m.time_conv for m in vae.encoder.modules() if getattr(m, "mode", None) == "downsample3d"]
    assert len(convs) == 2  # temporal down-sampling [False, True, True]
    handles = [c.register_forward_pre_hook(lambda _m, a: seen.append(a[0])) for c in convs]
    try:
        lat = wan.encode_latents(vae, clip)
    finally:
        for h in handles:
            h.remove()
    assert lat.shape == (1, 48, 3, 4, 4)
    # each temporal conv ran once over the whole clip with two zero frames in front: 9 → 11, 5 → 7
    assert [x.shape[2] for x in seen] == [11, 7]
    for x in seen:
        assert not x[:, :, :2].any() and x[:, :, 2].abs().sum() > 0


def test_encode_is_causal_and_its_first_frame_is_conv_of_zeros_and_f0(models):
    vae = models.vae
    clip = _clip(9)
    full = wan.encode_latents(vae, clip)
    # latent frame k sees input frames <= 4k only: a prefix encodes to the same leading frames
    torch.testing.assert_close(wan.encode_latents(vae, clip[:, :, :5]), full[:, :, :2], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(wan.encode_latents(vae, clip[:, :, :1]), full[:, :, :1], atol=1e-5, rtol=1e-4)
    later = clip.clone()
    later[:, :, 5:] = -later[:, :, 5:]
    changed = wan.encode_latents(vae, later)
    torch.testing.assert_close(changed[:, :, :2], full[:, :, :2], atol=1e-5, rtol=1e-4)
    assert (changed[:, :, 2] - full[:, :, 2]).abs().max() > 1e-3
    # not the stock chunked encode (which passes frame 0 through the temporal convs untouched)
    stock = vae.encode(clip).latent_dist.mean
    mean = torch.tensor(vae.config.latents_mean).view(1, -1, 1, 1, 1)
    std = torch.tensor(vae.config.latents_std).view(1, -1, 1, 1, 1)
    assert ((stock - mean) / std - full)[:, :, 0].abs().max() > 1e-3
    with pytest.raises(ValueError):
        wan.encode_latents(vae, clip[:, :, :8])


#################################################################################
#                         Transformer block capture                             #
#################################################################################


@pytest.mark.parametrize("block", [0, 1])
def test_hook_returns_the_configured_blocks_output(models, block):
    tr = models.transformer
    lat = wan.encode_latents(models.vae, _clip(9))
    ctx = _context(models)
    observed: list[torch.Tensor] = []
    handle = tr.blocks[block].register_forward_hook(lambda _m, _a, out: observed.append(out.detach().clone()))
    try:
        with torch.no_grad():
            tr(hidden_states=lat, timestep=torch.tensor([1]), encoder_hidden_states=ctx, return_dict=False)
    finally:
        handle.remove()
    with torch.no_grad():
        got = wan.block_features(tr, lat, ctx, block)
    assert got.shape == (1, 3 * 2 * 2, 32)  # (F' · H'/2 · W'/2, heads · head_dim)
    torch.testing.assert_close(got, observed[0], atol=0, rtol=0)
    if block == 0:  # a different block gives different features
        assert (got - wan.block_features(tr, lat, ctx, 1)).abs().max() > 1e-4


def test_blocks_after_the_configured_one_never_run(models):
    tr = models.transformer
    calls: dict[str, int] = {}

    def counter(name):
        def hook(_m, _a):
            calls[name] = calls.get(name, 0) + 1

        return hook

    watched = {"block0": tr.blocks[0], "block1": tr.blocks[1], "norm_out": tr.norm_out, "proj_out": tr.proj_out}
    handles = [m.register_forward_pre_hook(counter(n)) for n, m in watched.items()]
    try:
        with torch.no_grad():
            wan.block_features(tr, wan.encode_latents(models.vae, _clip(9)), _context(models), 0)
    finally:
        for h in handles:
            h.remove()
    assert calls == {"block0": 1}
    assert not tr.blocks[0]._forward_hooks  # the capture hook is removed again
    with pytest.raises(ValueError, match="block 2"):
        wan.block_features(tr, torch.zeros(1, 48, 1, 2, 2), _context(models), 2)


#################################################################################
#                              Loading and the encoder                          #
#################################################################################


def test_encoder_end_to_end_shapes_and_float16_round_trip(models):
    enc = wan.WanVideoEncoder(models, num_frames=8, size=64, block=1)
    frames = np.random.default_rng(0).integers(0, 256, size=(10, 48, 80, 3), dtype=np.uint8)
    feats = enc(frames)
    assert feats.shape == (1, wan.token_count(8, 64), 32) and feats.dtype == torch.float32
    assert torch.equal(feats, feats.half().float())  # stored through float16, as the release
    assert enc.width == 32
    clip = wan.preprocess_frames(frames, 8, 64)[None]
    direct = wan.block_features(models.transformer, wan.encode_latents(models.vae, clip), _context(models), 1)
    torch.testing.assert_close(feats, direct.half().float(), atol=0, rtol=0)


def test_load_refuses_other_architectures_and_missing_folders(tiny_dir, tmp_path):
    with pytest.raises(wan.WanUnavailable, match="num_attention_heads|num_layers"):
        wan.load_wan(tiny_dir)  # the default expects the full TI2V-5B: the tiny folder is refused
    with pytest.raises(wan.WanUnavailable, match="does not exist"):
        wan.load_wan(tmp_path / "nowhere")
    with pytest.raises(wan.WanUnavailable, match="transformer/config.json"):
        wan.load_wan(tmp_path)


def test_bfloat16_load_keeps_diffusers_float32_modules_and_runs(tiny_dir, models):
    """The GPU dtype plan (bf16 weights, time embedding / modulation / norms in fp32), exercised on the CPU."""
    bf = wan.load_wan(tiny_dir, dtype=torch.bfloat16, transformer_config=TINY_TRANSFORMER, vae_config=TINY_VAE)
    tr = bf.transformer
    assert tr.patch_embedding.weight.dtype == torch.bfloat16 and tr.blocks[0].attn1.to_q.weight.dtype == torch.bfloat16
    assert tr.scale_shift_table.dtype == torch.float32
    assert next(tr.condition_embedder.time_embedder.parameters()).dtype == torch.float32
    assert next(bf.vae.parameters()).dtype == torch.float32
    frames = np.random.default_rng(1).integers(0, 256, size=(8, 64, 64, 3), dtype=np.uint8)
    got = wan.WanVideoEncoder(bf, num_frames=8, size=64, block=1)(frames)
    ref = wan.WanVideoEncoder(models, num_frames=8, size=64, block=1)(frames)
    assert got.dtype == torch.float32 and torch.isfinite(got).all()
    assert (got - ref).abs().max() < 0.1 * ref.abs().max()  # bf16 rounding, same computation
