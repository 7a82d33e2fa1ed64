"""Network behaviour beyond parity: sparse neighbour attention, FPS, padding neutrality, init, sampler."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from model import dmesh, flow
from model.config import ModelConfig, VAEConfig, fixture, official, preset, small
from model.dit import RDMeshDiT
from model.fps import farthest_point_sampling, farthest_point_sampling_torch, fill_unfilled_cyclic
from model.layers import (
    HOP_BIAS_EPS,
    NeighbourAttention,
    NeighbourGraph,
    attention,
    sparse_neighbour_attention,
)
from model.vae import RDMeshVAE, build_graph


def grid_faces(rows: int, cols: int) -> np.ndarray:
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    return np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)


def grid_vertices(rows: int, cols: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.linspace(-0.8, 0.8, rows), torch.linspace(-0.9, 0.9, cols), indexing="ij")
    z = 0.2 * torch.sin(3 * x) * torch.cos(2 * y) + 0.01 * torch.randn(rows, cols, generator=g)
    return torch.stack([x, y, z], -1).reshape(-1, 3)


def perturb(module: torch.nn.Module, seed: int = 0, scale: float = 0.02) -> torch.nn.Module:
    """Like the fixtures: every parameter += scale·N(0, 1), so zero-initialised layers are not trivial."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))
    return module.eval()


def dense_listed_reference(q, k, v, index, weight, n):
    """The dense masked form: bias ln(w + 1e-9) on listed keys, −inf elsewhere."""
    w = dmesh.neighbour_lists_to_dense(index, weight, n)
    listed = torch.zeros(index.shape[0], n, n + 1, dtype=torch.bool)
    listed.scatter_(2, torch.where(index < 0, n, index), True)
    bias = torch.log(w + HOP_BIAS_EPS).masked_fill(~listed[..., :n], float("-inf"))
    out = attention(q[:, None], k[:, None], v[:, None], bias=bias[:, None])[:, 0]
    return torch.nan_to_num(out)


#################################################################################
#                         Sparse neighbour attention                            #
#################################################################################


def _batch_lists(sizes, num_hops=4, alpha=0.5):
    lists = [dmesh.neighbour_lists(grid_faces(r, c), r * c, num_hops, alpha) for r, c in sizes]
    n_max = max(r * c for r, c in sizes)
    return dmesh.pad_neighbour_lists(lists, n_max=n_max), n_max


def test_sparse_equals_dense_masked_form():
    torch.manual_seed(0)
    (index, weight), n = _batch_lists([(12, 15), (7, 9)])  # second mesh padded from 63 to 180 rows
    q, k, v = (torch.randn(2, n, 48) for _ in range(3))
    ref = dense_listed_reference(q, k, v, index, weight, n)
    out = sparse_neighbour_attention(q, k, v, index, weight)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=0)
    assert torch.all(out[1, 63:] == 0)  # padded rows have no neighbours: zero, not NaN


def test_sparse_official_equals_dense_release_semantics():
    torch.manual_seed(1)
    faces = grid_faces(14, 16)
    n = 14 * 16
    index, weight = (torch.from_numpy(x)[None] for x in dmesh.neighbour_lists(faces, n, 4, 0.5))
    dense = dmesh.neighbour_lists_to_dense(index, weight, n)
    q, k, v = (torch.randn(1, n, 64, dtype=torch.float64) * f for f in (2, 2, 1))
    k[0, -1] = 2.0 * q[0, 0]  # a far key that vertex 0 matches strongly: the release lets it leak in
    s = q @ k.transpose(1, 2) / 8.0 + torch.log(dense.double() + HOP_BIAS_EPS)
    ref = torch.softmax(s, -1) @ v  # float64 ground truth of the release's dense form
    qf, kf, vf = q.float(), k.float(), v.float()
    out = sparse_neighbour_attention(qf, kf, vf, index, weight, background=True, chunk_bytes=1 << 16)
    assert float((out.double() - ref).abs().max()) <= 1e-5
    masked = sparse_neighbour_attention(qf, kf, vf, index, weight)
    assert float((masked[0, 0].double() - ref[0, 0]).abs().max()) > 0.1  # the masked form excludes it


def test_neighbour_layer_modes_agree_on_fixture_mesh():
    torch.manual_seed(2)
    faces = grid_faces(10, 12)
    n = 120
    layer = perturb(NeighbourAttention(32), seed=3)
    e = torch.randn(1, n, 32)
    dense_w = dmesh.hop_matrix_dense(dmesh.adjacency_dense(faces[None], n, torch.tensor([n])), 4, 0.5)
    index, weight = (torch.from_numpy(x)[None] for x in dmesh.neighbour_lists(faces, n, 4, 0.5))
    g = NeighbourGraph(dense=dense_w, index=index, weight=weight)
    with torch.no_grad():
        a = layer(e, g, mode="dense")
        b = layer(e, g, mode="sparse_official")
        c = layer(e, g, mode="sparse")
        q, k, v = layer.project(e, e, e)
        ref_masked = e + layer.fn.to_out(dense_listed_reference(q, k, v, index, weight, n))
    torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(c, ref_masked, atol=1e-5, rtol=1e-4)
    lists_only = NeighbourGraph(index=index, weight=weight)  # dense mode falls back to the exact lists form
    with torch.no_grad():
        torch.testing.assert_close(layer(e, lists_only, mode="dense"), a, atol=1e-5, rtol=1e-4)
    big = build_graph([faces], n, [n], "dense", 4, 0.5, dense_limit=100)
    assert big.dense is None and torch.equal(big.index, index)


def test_sparse_attention_gradients_match_dense_form():
    torch.manual_seed(4)
    (index, weight), n = _batch_lists([(6, 7)], num_hops=3)
    base = [torch.randn(1, n, 16, dtype=torch.float32) for _ in range(3)]
    xs = [x.clone().requires_grad_() for x in base]
    ys = [x.clone().requires_grad_() for x in base]
    (sparse_neighbour_attention(*xs, index, weight) ** 2).sum().backward()
    (dense_listed_reference(*ys, index, weight, n) ** 2).sum().backward()
    for a, b in zip(xs, ys, strict=True):
        torch.testing.assert_close(a.grad, b.grad, atol=1e-4, rtol=1e-4)


@pytest.mark.slow
def test_sparse_attention_50k_vertices_within_4gb():
    import resource
    import subprocess
    import sys

    code = (
        "import resource, torch, numpy as np\n"
        "from model import dmesh\n"
        "from model.layers import NeighbourAttention, NeighbourGraph\n"
        "from tests.model.test_networks import grid_faces\n"
        "n = 224 * 224\n"
        "i, w = dmesh.neighbour_lists(grid_faces(224, 224), n, 4, 0.5)\n"
        "g = NeighbourGraph(index=torch.from_numpy(i)[None], weight=torch.from_numpy(w)[None])\n"
        "with torch.no_grad():\n"
        "    out = NeighbourAttention(256)(torch.randn(1, n, 256), g, mode='sparse')\n"
        "assert torch.isfinite(out).all()\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n"
    )
    del resource
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True
    )
    peak_mb = int(res.stdout.strip().splitlines()[-1]) / 1024
    assert peak_mb < 4096, f"peak RSS {peak_mb:.0f} MB"


#################################################################################
#                         Farthest point sampling                               #
#################################################################################


def brute_force_fps(x: torch.Tensor, length: int, k: int) -> list[int]:
    """Recompute every point's distance to the whole selected set at each step (no running minimum)."""
    pts = x[:length].double()
    sel = [0]
    while len(sel) < min(k, length):
        d = ((pts[:, None, :] - pts[sel][None]) ** 2).sum(-1).min(dim=1).values
        sel.append(int(torch.argmax(d)))
    return sel + [-1] * (k - len(sel))


@pytest.mark.parametrize("prune", [False, True])
@pytest.mark.parametrize("c", [3, 17])
def test_fps_equals_brute_force(c, prune):
    g = torch.Generator().manual_seed(c)
    x = torch.randint(-20, 20, (2, 150, c), generator=g).float() / 4  # exact in float32 and float64
    x[0, 40:60] = x[0, 10]  # duplicates and ties: first index wins
    lengths = torch.tensor([150, 90])
    fast = farthest_point_sampling(x, lengths, 120, prune=prune)
    assert torch.equal(fast, farthest_point_sampling_torch(x, lengths, 120))
    for b in range(2):
        assert fast[b].tolist() == brute_force_fps(x[b], int(lengths[b]), 120)
    assert torch.all(fast[1, 90:] == -1)


def _embedded_surface(n: int, width: int, seed: int) -> torch.Tensor:
    """Points of a wavy surface lifted to ``width`` dims by Fourier features and a random projection,
    like the VAE's embeddings: (n, width) float32 with low intrinsic dimension."""
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(n, 2, generator=g)
    xyz = torch.cat([uv, 0.2 * torch.sin(6 * uv[:, :1]) * torch.cos(4 * uv[:, 1:])], 1)
    freqs = 2.0 ** torch.arange(6) * torch.pi
    feats = torch.cat([(xyz[..., None] * freqs).flatten(1).sin(), (xyz[..., None] * freqs).flatten(1).cos(), xyz], 1)
    return feats @ torch.randn(feats.shape[1], width, generator=g) / feats.shape[1] ** 0.5


@pytest.mark.parametrize("width", [32, 96])
def test_fps_pruned_kernel_equals_plain_on_embeddings(width):
    """The pruned kernel (PCA lower bounds) gives the plain kernel's indices, and prunes most points."""
    from model.fps import _fps_one

    x = _embedded_surface(3000, width, width)
    plain, pruned = np.full(400, -1, np.int64), np.full(400, -1, np.int64)
    _fps_one(x, 400, plain, prune=False)
    n_exact = _fps_one(x, 400, pruned, prune=True)
    assert pruned.tolist() == plain.tolist()
    assert n_exact < 0.5 * 399 * 3000  # it really prunes (measured: a few % of the points per step)
    ref = farthest_point_sampling_torch(x[None], None, 400)[0]
    assert ref.tolist() == plain.tolist()


def test_fps_under_bf16_autocast_is_unchanged():
    """A caller's bf16 autocast (the VAE's CPU inference path) neither breaks nor changes FPS."""
    x = _embedded_surface(3000, 96, 96)
    ref = farthest_point_sampling(x[None], None, 400, prune=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = farthest_point_sampling(x[None], None, 400, prune=True)
    assert got.tolist() == ref.tolist()


def test_fps_pruned_kernel_falls_back_on_unstructured_data():
    """Gaussian noise has no low-dimensional structure: same indices, via the plain loop after 16 steps."""
    from model.fps import _fps_one

    x = torch.randn(2500, 64, generator=torch.Generator().manual_seed(1))
    plain, pruned = np.full(200, -1, np.int64), np.full(200, -1, np.int64)
    _fps_one(x, 200, plain, prune=False)
    _fps_one(x, 200, pruned, prune=True)
    assert pruned.tolist() == plain.tolist()


def test_fill_unfilled_cyclic():
    idx = torch.tensor([[0, 5, 2, -1, -1, -1, -1], [0, 3, 1, 4, 6, 2, 5]])
    out = fill_unfilled_cyclic(idx, torch.tensor([3, 7]))
    assert out.tolist() == [[0, 5, 2, 0, 5, 2, 0], idx[1].tolist()]


#################################################################################
#                             Padding neutrality                                #
#################################################################################


def _small_test_cfg(mask_padding: bool, mode: str) -> VAEConfig:
    return dataclasses.replace(
        small().vae,
        dim=32,
        heads=2,
        dim_head=16,
        T=8,
        num_traj=48,
        enc_depth=2,
        dec_depth=2,
        mask_padding=mask_padding,
        neighbour_mode=mode,
    )


def _padded_outputs(vae: RDMeshVAE, mode: str, pad: int, num_hops: int = 3):
    rows, cols, t = 15, 20, vae.cfg.T
    n = rows * cols
    g = torch.Generator().manual_seed(5)
    cond = grid_vertices(rows, cols)
    seq = cond + 0.05 * torch.cumsum(torch.randn(t, n, 3, generator=g), 0)
    pc = torch.cat([cond[None], seq])[None]  # (1, T+1, N, 3)
    pcs, mask = dmesh.pad_vertices([pc[0]], n + pad)
    faces = dmesh.pad_faces([grid_faces(rows, cols)], 2 * len(grid_faces(rows, cols)) + 10)
    graph = build_graph(faces, n + pad, torch.tensor([n]), mode, num_hops, 0.5)
    eps1 = torch.randn(1, vae.cfg.num_traj, vae.cfg.latent_dim_x1, generator=g)
    epst = torch.randn(1, vae.cfg.num_traj, vae.cfg.latent_dim, generator=g)
    with torch.no_grad():
        enc = vae.encode(pcs, mask, graph, eps_x1=eps1, eps_xt=epst)
        dec = vae.decode(enc.latent, pcs[:, 0], enc.e0)
    return enc, dec, n


@pytest.mark.parametrize("mode", ["sparse", "dense"])
def test_mask_padding_1000_padded_vertices_change_nothing(mode):
    vae = perturb(RDMeshVAE(_small_test_cfg(True, mode)), seed=6)
    enc_a, dec_a, n = _padded_outputs(vae, mode, pad=0)
    enc_b, dec_b, _ = _padded_outputs(vae, mode, pad=1000)
    assert torch.equal(enc_a.idx, enc_b.idx)
    for a, b in (
        (enc_a.latent, enc_b.latent),
        (enc_a.kl_x1, enc_b.kl_x1),
        (enc_a.kl_xt, enc_b.kl_xt),
        (enc_a.e0, enc_b.e0[:, :n]),
        (dec_a.recon, dec_b.recon[:, :, :n]),
        (dec_a.recon_x1, dec_b.recon_x1[:, :n]),
    ):
        assert (a - b).abs().max() <= 1e-6


def test_official_semantics_leak_padding():
    """The release does not mask padding (official-format.md §2.4); the same test must then fail."""
    vae = perturb(RDMeshVAE(_small_test_cfg(False, "dense")), seed=6)
    vae.cfg = dataclasses.replace(vae.cfg, fps_random_start=False)  # same tokens; isolate the attention leak
    enc_a, _, _ = _padded_outputs(vae, "dense", pad=0)
    enc_b, _, _ = _padded_outputs(vae, "dense", pad=1000)
    assert (enc_a.latent - enc_b.latent).abs().max() > 1e-3


def test_encode_geometry_equals_encode_x0_sparse():
    vae = perturb(RDMeshVAE(_small_test_cfg(True, "sparse")), seed=7)
    enc, _, _ = _padded_outputs(vae, "sparse", pad=30)
    rows, cols = 15, 20
    pcs, mask = dmesh.pad_vertices([grid_vertices(rows, cols)], rows * cols + 30)
    graph = build_graph([grid_faces(rows, cols)], rows * cols + 30, [rows * cols], "sparse", 3, 0.5)
    with torch.no_grad():
        x0, _, idx = vae.encode_geometry(pcs, mask, graph)
    assert torch.equal(idx, enc.idx)
    torch.testing.assert_close(x0, enc.x0, atol=1e-6, rtol=0)


#################################################################################
#                     Initialisation, presets and sampler                       #
#################################################################################


def test_initialize_weights_release_rules():
    torch.manual_seed(0)
    vae = RDMeshVAE(fixture().vae)
    w = vae.point_embed.mlp.weight
    assert (
        torch.equal(w[:, :32], torch.eye(32))
        and torch.all(w[:, 32:] == 0)
        and torch.all(vae.point_embed.mlp.bias == 0)
    )
    to_out = vae.neighbor_layers[0].fn.to_out.weight  # (D, 2D): identity on the first D columns
    assert torch.equal(to_out[:, :32], torch.eye(32)) and torch.all(to_out[:, 32:] == 0)
    assert torch.all(vae.decoder_final_ca_xt.fn.to_out.weight == 0)
    dit = RDMeshDiT(fixture().dit)
    assert (
        torch.all(dit.output_proj.weight == 0)
        and dit.backbone.resblocks[0].adaln_x.linear.weight.abs().sum() > 0
    )
    std = float(dit.backbone.resblocks[0].mlp.c_fc.weight.detach().std())
    assert abs(std - 0.25 / math.sqrt(32)) < 0.01
    out = dit(torch.randn(2, 5, 20), torch.rand(2), torch.randn(2, 3, 3072))
    assert torch.all(out == 0)  # zero-initialised output projection


def test_video_init_scale_sets_only_the_cross_attention():
    """``DiTConfig.video_init_scale`` scales the video cross-attention's init; the rest keeps init_scale."""
    cfg = dataclasses.replace(small().dit, video_init_scale=1.0)
    torch.manual_seed(0)
    dit = RDMeshDiT(cfg)
    blk = dit.backbone.resblocks[0]
    w = cfg.width
    for lin in (blk.attn_vid.c_q, blk.attn_vid.c_kv, blk.attn_vid.c_proj):
        assert abs(float(lin.weight.detach().std()) - 1.0 / math.sqrt(w)) < 0.1 / math.sqrt(w)
    for lin in (blk.attn.c_qkv, blk.mlp.c_fc):
        assert abs(float(lin.weight.detach().std()) - 0.25 / math.sqrt(w)) < 0.025 / math.sqrt(w)
    release = RDMeshDiT(dataclasses.replace(small().dit, video_init_scale=None))  # None: the release's one scale
    kv = release.backbone.resblocks[0].attn_vid.c_kv.weight
    assert abs(float(kv.detach().std()) - 0.25 / math.sqrt(w)) < 0.025 / math.sqrt(w)


def test_presets_dimensions_and_token_rule():
    off = official()
    assert off.vae.latent_channels == 144 == off.dit.input_channels
    assert off.num_tokens(3000) == 512 and off.num_tokens(8192) == 1024
    assert small().num_tokens(50_000) == small().max_tokens
    vae = RDMeshVAE(off.vae)
    assert sum(p.numel() for p in vae.parameters()) == 54_536_099  # official-format.md §1.2
    dit = RDMeshDiT(off.dit)
    assert sum(p.numel() for p in dit.parameters()) == 73_171_600
    cfg = preset("small")
    assert ModelConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError):
        preset("nope")


def test_sampler_euler_counts_and_clamps():
    torch.manual_seed(0)
    dit = perturb(RDMeshDiT(fixture().dit), seed=1)
    x0 = torch.randn(1, 16, 8)
    vid = torch.randn(1, 4, 3072)
    res = flow.sample(dit, x0, vid, steps=5, guidance_scale=2.0, method="euler", noise=torch.randn(1, 16, 20))
    assert res.eval_times == [0.0, 0.25, 0.5, 0.75]
    assert len(res.eval_times) == flow.evaluations_per_sample("euler", 5)
    assert torch.equal(res.samples[..., :8], x0)
    # guidance 1 is the conditional flow alone
    one = flow.sample(dit, x0, vid, steps=3, guidance_scale=1.0, method="euler", noise=torch.zeros(1, 16, 20))
    x = torch.zeros(1, 16, 20)
    for t0 in (0.0, 0.5):
        xin = torch.cat([x0, x[..., 8:]], -1)
        with torch.no_grad():
            x = x + 0.5 * dit(xin, torch.tensor([t0]), vid)
    torch.testing.assert_close(one.samples[..., 8:], x[..., 8:], atol=1e-6, rtol=1e-5)


def test_sampler_noise_scale_scales_the_start_state():
    """noise_scale multiplies the drawn start noise: 1 is the release's sampler, 0 starts at the centre."""
    dit = perturb(RDMeshDiT(fixture().dit), seed=1)
    x0, vid = torch.randn(1, 16, 8), torch.randn(1, 4, 3072)

    def run(seed: int, **kw) -> torch.Tensor:
        g = torch.Generator().manual_seed(seed)
        return flow.sample(dit, x0, vid, steps=4, guidance_scale=2.0, method="euler", generator=g, **kw).samples

    drawn = torch.randn((1, 16, 20), generator=torch.Generator().manual_seed(5))
    explicit = flow.sample(dit, x0, vid, steps=4, guidance_scale=2.0, method="euler", noise=0.5 * drawn).samples
    torch.testing.assert_close(run(5, noise_scale=0.5), explicit)
    torch.testing.assert_close(run(5), run(5, noise_scale=1.0))
    assert torch.equal(run(1, noise_scale=0.0), run(2, noise_scale=0.0))  # no noise: the seed plays no part
    assert not torch.equal(run(1), run(2))


def test_sampler_bf16_autocast_close_to_fp32():
    torch.manual_seed(0)
    cfg = small()
    dit = perturb(RDMeshDiT(dataclasses.replace(cfg.dit, layers=2)), seed=2)
    x0 = torch.randn(1, 64, cfg.vae.latent_dim)
    vid = torch.randn(1, 32, cfg.dit.video_dim)
    noise = torch.randn(1, 64, cfg.vae.latent_channels)
    a = flow.sample(dit, x0, vid, steps=5, guidance_scale=2.0, method="euler", noise=noise).samples
    b = flow.sample(
        dit, x0, vid, steps=5, guidance_scale=2.0, method="euler", noise=noise, autocast_dtype=torch.bfloat16
    ).samples
    rel = (a - b).norm() / a.norm()
    assert 0 < rel < 0.02, float(rel)


def test_seeded_generators_are_deterministic_and_context_path_equal():
    dit = perturb(RDMeshDiT(fixture().dit), seed=3)
    x0, vid = torch.randn(1, 16, 8), torch.randn(1, 4, 3072)

    def run(seed):
        return flow.sample(
            dit,
            x0,
            vid,
            steps=3,
            method="euler",
            guidance_scale=1.5,
            generator=torch.Generator().manual_seed(seed),
        ).samples

    assert torch.equal(run(5), run(5)) and not torch.equal(run(5), run(6))
    noise = torch.randn(1, 16, 20)
    with torch.no_grad():
        cond_ctx, null_ctx = dit.video_context(vid), dit.video_context(torch.zeros_like(vid))
    a = flow.sample(dit, x0, vid, steps=3, noise=noise).samples
    b = flow.sample(dit, x0, cond_ctx, null_video=null_ctx, steps=3, noise=noise).samples
    torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)
    vae = perturb(RDMeshVAE(fixture().vae), seed=4)  # the release's random FPS start, seeded
    pts = grid_vertices(8, 10)[None]
    mask = torch.ones(1, 80, dtype=torch.bool)
    with torch.no_grad():
        i1 = vae.encode_geometry(pts, mask, None, 32, generator=torch.Generator().manual_seed(1))[2]
        i2 = vae.encode_geometry(pts, mask, None, 32, generator=torch.Generator().manual_seed(1))[2]
    assert torch.equal(i1, i2) and i1[0, 0] != 0  # slot 0 (always vertex 0) was replaced at random
