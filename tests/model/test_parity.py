"""Parity with the official release: the fixture state dicts load strictly into our modules and every
stored intermediate and output matches (atol 1e-5 / rtol 1e-4; integers and booleans exactly).

With PyTorch's MATH attention backend (the one the fixtures were made with) the outputs were
bit-identical on an Intel Xeon and within 1.3e-6 on an AMD EPYC; the default CPU kernels differ by
float32 rounding only.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel

from model import flow
from model.config import fixture
from model.dit import RDMeshDiT, timestep_embedding
from model.fps import farthest_point_sampling, farthest_point_sampling_torch, replace_nonpositive
from model.layers import NeighbourGraph
from model.vae import RDMeshVAE, build_graph, vae_loss

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "official"
ATOL, RTOL = 1e-5, 1e-4


def _load(name: str) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    path = FIXTURES / name
    if not path.exists():
        pytest.skip(f"official fixtures missing: {path}")
    return load_file(str(path))


@pytest.fixture(scope="module")
def vio():
    return _load("vae_io.safetensors")


@pytest.fixture(scope="module")
def dio():
    return _load("dit_io.safetensors")


@pytest.fixture(scope="module")
def rio():
    return _load("rf_io.safetensors")


@pytest.fixture(scope="module")
def vae():
    m = RDMeshVAE(fixture().vae).eval()
    m.load_state_dict(_load("vae_state.safetensors"), strict=True)
    return m


@pytest.fixture(scope="module")
def dit():
    m = RDMeshDiT(fixture().dit).eval()
    m.load_state_dict(_load("dit_state.safetensors"), strict=True)
    return m


def close(actual: torch.Tensor, expected: torch.Tensor) -> None:
    torch.testing.assert_close(actual, expected, atol=ATOL, rtol=RTOL)


def _graph(vio) -> NeighbourGraph:
    return NeighbourGraph(dense=vio["in.adj_nhops"].float())


#################################################################################
#                                     VAE                                       #
#################################################################################


def test_graph_builder_reproduces_fixture_hops(vio):
    g = build_graph(vio["in.faces"], 220, vio["in.valid_length"], "dense", 4, 0.5)
    assert torch.equal(g.dense, vio["in.adj_nhops"].float())


def test_fps_indices_and_replacement(vio):
    e0, lengths = vio["out.pc0_embed_ori"], vio["in.valid_length"]
    raw = farthest_point_sampling(e0, lengths, 64)
    assert torch.equal(raw, vio["out.fps_idx_raw"])
    assert torch.equal(farthest_point_sampling_torch(e0, lengths, 64), vio["out.fps_idx_raw"])
    assert torch.equal(replace_nonpositive(raw, lengths, vio["in.fps_rand_u"]), vio["out.idx"])


@pytest.mark.parametrize("backend", ["default", "math"])
def test_vae_encoder_outputs(vae, vio, backend):
    ctx = sdpa_kernel(SDPBackend.MATH) if backend == "math" else contextlib.nullcontext()
    with torch.no_grad(), ctx:
        enc = vae.encode(
            vio["in.vertices"],
            vio["in.valid_mask"],
            _graph(vio),
            64,
            fps_u=vio["in.fps_rand_u"],
            sample_posterior=False,
        )
    assert torch.equal(enc.idx_raw, vio["out.fps_idx_raw"]) and torch.equal(enc.idx, vio["out.idx"])
    for ours, name in [
        (enc.e0_point, "pc0_point_embed"),
        (enc.e1, "pc1_jump_embed"),
        (enc.et, "pct_traj_embed"),
        (enc.e0, "pc0_embed_ori"),
        (enc.mean_x1, "mean_x1"),
        (enc.logvar_x1, "logvar_x1"),
        (enc.mean_xt, "mean_xt"),
        (enc.logvar_xt, "logvar_xt"),
        (enc.latent, "latent"),
        (enc.kl_x1, "kl_x1"),
        (enc.kl_xt, "kl_temp"),
    ]:
        # The acceptance tolerance (atol 1e-5 / rtol 1e-4) on both attention backends. On the math backend
        # these agreed to 1e-6 on an Intel Xeon, but not on an AMD EPYC (2 of 512 elements of mean_x1 off
        # by 1.25e-6: its BLAS sums in another order), so no tighter bound is asserted.
        close(ours, vio[f"out.{name}"])


def test_vae_decoder_outputs(vae, vio):
    with torch.no_grad():
        enc = vae.encode(
            vio["in.vertices"],
            vio["in.valid_mask"],
            _graph(vio),
            64,
            fps_u=vio["in.fps_rand_u"],
            sample_posterior=False,
        )
        dec = vae.decode(vio["out.latent"], vio["in.vertices"][:, 0], enc.e0)
    close(dec.recon, vio["out.recon_pc"])
    close(dec.recon_x1, vio["out.recon_x1"])
    close(dec.rel_xt, vio["out.rel_xt"])


def test_vae_posterior_noise_and_static_encode(vae, vio):
    pc, mask, g, u = vio["in.vertices"], vio["in.valid_mask"], _graph(vio), vio["in.fps_rand_u"]
    with torch.no_grad():
        enc = vae.encode(pc, mask, g, 64, fps_u=u, eps_x1=vio["in.eps_x1"], eps_xt=vio["in.eps_xt"])
        close(enc.latent, vio["out.latent_eps"])
        close(vae.decode(enc.latent, pc[:, 0], enc.e0).recon, vio["out.recon_pc_eps"])
        static = pc[:, :1].expand(-1, pc.shape[1], -1, -1)
        enc_s = vae.encode(static, mask, g, 64, fps_u=u, sample_posterior=False)
        close(enc_s.latent, vio["out.latent_static"])
        x0, _, idx = vae.encode_geometry(pc[:, 0], mask, g, 64, fps_u=u)
    close(x0, vio["out.latent"][..., :8])
    assert torch.equal(idx, vio["out.idx"])


def test_vae_global_rng_draw_order(vae, vio):
    """Without injected noise the draws follow the release: rand(B, K) (FPS), randn (jump), randn (traj)."""
    pc, mask, g = vio["in.vertices"], vio["in.valid_mask"], _graph(vio)
    torch.manual_seed(7)
    u = torch.rand(2, 64)
    e1, et = torch.randn(2, 64, 4), torch.randn(2, 64, 8)
    torch.manual_seed(7)
    with torch.no_grad():
        a = vae.encode(pc, mask, g, 64)
        b = vae.encode(pc, mask, g, 64, fps_u=u, eps_x1=e1, eps_xt=et)
    assert torch.equal(a.idx, b.idx) and torch.equal(a.latent, b.latent)


def test_vae_forward_and_losses(vae, vio):
    pc, mask = vio["in.vertices"], vio["in.valid_mask"]
    with torch.no_grad():
        out = vae(pc, mask, _graph(vio), 64, fps_u=vio["in.fps_rand_u"], sample_posterior=False)
    close(out["recon_pc"], vio["out.recon_pc"])
    order = ("loss", "loss_rec", "loss_rec_global", "loss_x1", "loss_xt", "kl_x1", "kl_xt")
    for per_instance, sep, name in ((True, True, "loss_perins_sep"), (False, False, "loss_global")):
        losses = vae_loss(pc, mask, out, per_instance=per_instance, sep_rec_loss=sep)
        close(torch.stack([losses[k] for k in order]), vio[f"out.{name}"])


#################################################################################
#                                     DiT                                       #
#################################################################################


def test_dit_outputs_and_intermediates(dit, dio):
    taps: dict[str, torch.Tensor] = {}
    names = {
        "time_embed": dit.time_embed,
        "dit_proj": dit.dit_proj,
        "ln_pre_vid": dit.ln_pre_vid,
        "input_proj": dit.input_proj,
        "ln_pre": dit.ln_pre,
        "backbone.resblocks.0": dit.backbone.resblocks[0],
        "backbone.resblocks.1": dit.backbone.resblocks[1],
    }
    hooks = [m.register_forward_hook(lambda _m, _i, o, n=n: taps.__setitem__(n, o)) for n, m in names.items()]
    try:
        with torch.no_grad():
            close(timestep_embedding(dio["in.t"], 32), dio["out.t_freq_embed"])
            close(dit(dio["in.x"], dio["in.t"], dio["in.vid_embed"]), dio["out.out"])
            for n in names:
                close(taps[n], dio[f"out.tap.{n}"])
            close(dit(dio["in.x"], dio["in.t"], torch.zeros_like(dio["in.vid_embed"])), dio["out.out_null"])
    finally:
        for h in hooks:
            h.remove()


def test_dit_context_cache_equals_direct(dit, dio):
    with torch.no_grad():
        ctx = dit.video_context(dio["in.vid_embed"])
        assert torch.equal(
            dit(dio["in.x"], dio["in.t"], context=ctx), dit(dio["in.x"], dio["in.t"], dio["in.vid_embed"])
        )


#################################################################################
#                              Rectified flow                                   #
#################################################################################


def _stats(rio) -> flow.LatentStats:
    return flow.LatentStats.from_dict(
        {k: rio[f"in.{k}"] for k in ("f0_mean", "f0_std", "f1_mean", "f1_std", "ft_mean", "ft_std")}
    )


def test_rescale_round_trip(rio):
    stats = _stats(rio)
    scaled = stats.scale(rio["in.latent_static"])
    close(scaled, rio["out.x_start_scaled"])
    close(stats.unscale(rio["out.samples"]), rio["out.samples_unscaled"])
    close(stats.unscale(scaled), rio["in.latent_static"])


@pytest.mark.parametrize("fixed_jump", [False, True])
def test_cfg_midpoint_sampler(dit, dio, rio, fixed_jump):
    xs = rio["out.x_start_scaled"]
    res = flow.sample(
        dit,
        xs[..., :8],
        dio["in.vid_embed"][0:1],
        steps=4,
        guidance_scale=1.5,
        method="midpoint",
        x1=xs[..., 8:12] if fixed_jump else None,
        noise=rio["in.noise"],
    )
    assert torch.equal(torch.tensor(res.eval_times), rio["out.eval_times"])
    close(res.samples, rio["out.samples_fixed_x1" if fixed_jump else "out.samples"])


def test_sampled_animation_decodes(vae, dit, dio, rio, vio):
    res = flow.sample(
        dit,
        rio["out.x_start_scaled"][..., :8],
        dio["in.vid_embed"][0:1],
        steps=4,
        guidance_scale=1.5,
        noise=rio["in.noise"],
    )
    latent = _stats(rio).unscale(res.samples)
    close(latent, rio["out.samples_unscaled"])
    cond = vio["in.vertices"][0:1, 0]
    with torch.no_grad():
        _, e0 = vae.embed_condition(cond, NeighbourGraph(dense=vio["in.adj_nhops"][0:1].float()))
        close(vae.decode(latent, cond, e0).recon, rio["out.decoded"])


def test_training_loss_vectors(dit, dio, rio):
    with torch.no_grad():
        losses = flow.rf_training_loss(
            dit,
            rio["in.train_x_start"],
            dio["in.vid_embed"],
            8,
            4,
            noise=rio["in.train_noise"],
            u=rio["in.train_times"],
        )
    close(losses["mse_x1"], rio["out.train_mse_x1"])
    close(losses["mse_xt"], rio["out.train_mse_xt"])
    close(losses["loss"], rio["out.train_loss"])
