"""Benchmark of the R-DMesh networks (issue 3): parameter counts, FLOPs and CPU latency.

For each preset and mesh size N it times, in fp32 and under bf16 autocast: building the neighbour
graph, the static VAE encode (geometry stream only, what inference needs; and the full three-stream
encode), one DiT call (a CFG batch of 2), a full CFG sample with the preset's sampler, and the VAE
decode of T frames; plus the neighbour attention alone at N = 50,000 and farthest point sampling
N = 8,192 -> K = 1,024. The video tokens are random
stand-ins of the preset's width (the video encoder is benchmarked elsewhere).

    .venv/bin/python bench/bench_model.py [--presets small official] [--sizes 1000 5000 8000]
        [--threads 2] [--full-official]

The official sampler (64-point midpoint grid: 126 DiT calls) takes minutes on 2 CPU cores; unless
``--full-official`` its full-sample time is extrapolated from the measured DiT call (marked "~").
Budget (issue 3): ``small`` CFG sample of a 5k-vertex mesh at T = 64 (encode + sample + decode) ≤ 3 s.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

RUNS = 3  # timed runs per measurement (after a warm-up)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model import dmesh, flow  # noqa: E402
from model.config import ModelConfig, preset  # noqa: E402
from model.dit import RDMeshDiT  # noqa: E402
from model.fps import farthest_point_sampling  # noqa: E402
from model.layers import NeighbourAttention, NeighbourGraph  # noqa: E402
from model.vae import RDMeshVAE, build_graph  # noqa: E402


def grid_mesh(n: int, seed: int = 0) -> tuple[torch.Tensor, np.ndarray]:
    """A bumpy rectangular grid with about n vertices: (vertices (N, 3), faces (F, 3))."""
    rows = max(2, int(round((n / 1.5) ** 0.5)))
    cols = max(2, n // rows)
    y, x = torch.meshgrid(torch.linspace(-0.6, 0.6, rows), torch.linspace(-0.9, 0.9, cols), indexing="ij")
    z = 0.15 * torch.sin(4 * x) * torch.cos(3 * y) + 0.002 * torch.randn(
        rows, cols, generator=torch.Generator().manual_seed(seed)
    )
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    return torch.stack([x, y, z], -1).reshape(-1, 3), faces


def timed(fn, runs: int = 3) -> tuple[float, object]:
    """Best wall time of ``runs`` calls after one warm-up; returns (seconds, last result).

    The best, not the median: on a CPU shared with other jobs the slower runs measure the neighbours.
    """
    out = fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def flops_of(fn) -> float:
    """GFLOPs that torch's flop counter sees (dense matmuls and attention; sparse ops are not counted)."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def neighbour_gflops(cfg: ModelConfig, n: int, graph: NeighbourGraph) -> float:
    """Neighbour-attention GFLOPs of all layers: q/k/v/out projections plus scores and mixing."""
    d, inner = cfg.vae.dim, 2 * cfg.vae.dim
    pairs = n * n if graph.dense is not None else int((graph.index >= 0).sum())
    per_layer = 2 * n * d * inner * 4 + 2 * 2 * pairs * inner
    return cfg.vae.n_layers * per_layer / 1e9


def autocast(bf16: bool):
    return torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()


def bench_preset(cfg: ModelConfig, sizes: list[int], full_sample: bool, video_tokens: int) -> None:
    torch.manual_seed(0)
    vae, dit = RDMeshVAE(cfg.vae).eval(), RDMeshDiT(cfg.dit).eval()
    n_vae = sum(p.numel() for p in vae.parameters())
    n_dit = sum(p.numel() for p in dit.parameters())
    s = cfg.sampler
    evals = flow.evaluations_per_sample(s.method, s.steps)
    print(
        f"\n== preset {cfg.name}: VAE {n_vae / 1e6:.2f} M params, DiT {n_dit / 1e6:.2f} M params "
        f"({(n_vae + n_dit) * 2 / 2**20:.1f} MiB as fp16); sampler {s.method}, {s.steps} grid points = "
        f"{evals} DiT calls of batch 2 (CFG); neighbour attention {cfg.vae.neighbour_mode}, "
        f"{cfg.num_hops} hops"
    )
    header = (
        f"{'N':>6} {'K':>5} {'prec':>5} {'graph':>7} {'enc x0':>7} {'enc all':>8} {'dit call':>9} "
        f"{'sample':>8} {'decode':>7} {'total':>7}   GFLOP enc/call/sample/dec"
    )
    print(header)
    vid = torch.randn(1, video_tokens, cfg.dit.video_channels)
    for n_req in sizes:
        bench_size(cfg, vae, dit, vid, n_req, full_sample)


def bench_size(cfg: ModelConfig, vae: RDMeshVAE, dit: RDMeshDiT, vid: torch.Tensor, n_req: int, full: bool) -> None:
    """One row per precision for a mesh of about ``n_req`` vertices, then the preset's own mix."""
    s = cfg.sampler
    evals = flow.evaluations_per_sample(s.method, s.steps)
    verts, faces = grid_mesh(n_req)
    n = verts.shape[0]
    k = cfg.num_tokens(n)
    cond = dmesh.normalise(verts, variant="inference")[0][None]  # (1, N, 3)
    mask = torch.ones(1, n, dtype=torch.bool)
    t_graph, graph = timed(
        lambda: build_graph([faces], n, [n], cfg.vae.neighbour_mode, cfg.num_hops, cfg.alpha_hops), runs=RUNS
    )
    pc = cond[:, None].expand(-1, cfg.T + 1, -1, -1)
    ctx = dit.video_context(torch.cat([vid, torch.zeros_like(vid)]))
    xin = torch.randn(2, k, cfg.dit.input_channels)
    tt = torch.full((2,), 0.5)
    run_sample = full or cfg.name != "official"
    parts: dict[bool, tuple[float, float, float]] = {}
    for bf16 in (False, True):
        with torch.no_grad(), autocast(bf16):
            t_x0, (x0, e0, _) = timed(lambda: vae.encode_geometry(cond, mask, graph, k), runs=RUNS)
            t_all, _ = timed(lambda: vae.encode(pc, mask, graph, k, sample_posterior=False), runs=RUNS)
            t_call, _ = timed(lambda: dit(xin, tt, context=ctx), runs=3)
        x0s = x0[..., : cfg.vae.latent_dim].float()
        if run_sample:
            t_sample, res = timed(
                lambda x0s=x0s, bf16=bf16: flow.sample(
                    dit,
                    x0s,
                    vid,
                    steps=s.steps,
                    guidance_scale=s.guidance_scale,
                    method=s.method,
                    autocast_dtype=torch.bfloat16 if bf16 else None,
                ),
                runs=RUNS,
            )
            lat = res.samples
        else:
            t_sample, lat = t_call * evals, torch.randn(1, k, cfg.dit.output_channels)
        with torch.no_grad(), autocast(bf16):
            t_dec, _ = timed(lambda lat=lat, e0=e0: vae.decode(lat, cond, e0), runs=RUNS)
        parts[bf16] = (t_x0, t_sample, t_dec)
        flop_txt = ""
        if not bf16:
            with torch.no_grad():
                # the counter books sparse CSR products as dense: count the neighbour layers by hand
                f_enc = flops_of(lambda: vae.encode_geometry(cond, mask, None, k)) + neighbour_gflops(cfg, n, graph)
                f_call = flops_of(lambda: dit(xin, tt, context=ctx))
                f_dec = flops_of(lambda lat=lat, e0=e0: vae.decode(lat, cond, e0))
            flop_txt = f"{f_enc:.1f}/{f_call:.1f}/{f_call * evals:.0f}/{f_dec:.1f}"
        mark = "" if run_sample else "~"
        total = t_x0 + t_sample + t_dec
        print(
            f"{n:>6} {k:>5} {'bf16' if bf16 else 'fp32':>5} {t_graph:>7.3f} {t_x0:>7.3f} {t_all:>8.3f} "
            f"{t_call:>9.4f} {mark + f'{t_sample:.3f}':>8} {t_dec:>7.3f} {mark + f'{total:.3f}':>7}"
            f"   {flop_txt}"
        )
    sample_bf16 = cfg.dit_autocast_bf16
    t_mix = parts[False][0] + parts[sample_bf16][1] + parts[False][2]
    print(
        f"       -> as configured (VAE fp32, DiT {'bf16' if sample_bf16 else 'fp32'}): "
        "encode + sample + decode "
        f"{'' if run_sample else '~'}{t_mix:.3f} s"
    )


def bench_neighbour_50k(cfg: ModelConfig) -> None:
    import resource

    verts, faces = grid_mesh(50_000)
    n = verts.shape[0]
    t = time.perf_counter()
    idx, w = dmesh.neighbour_lists(faces, n, cfg.num_hops, cfg.alpha_hops)
    t_lists = time.perf_counter() - t
    g = NeighbourGraph(index=torch.from_numpy(idx)[None], weight=torch.from_numpy(w)[None])
    layer = NeighbourAttention(cfg.vae.dim).eval()
    e = torch.randn(1, n, cfg.vae.dim)
    mode = "sparse"  # the release's exact semantics at this size need O(N²) time (mode sparse_official)
    with torch.no_grad():
        t_attn, _ = timed(lambda: layer(e, g, mode=mode), runs=RUNS)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"neighbour attention {cfg.name}: N={n} D={cfg.vae.dim} hops={cfg.num_hops} k={idx.shape[1]} "
        f"lists {t_lists:.2f} s, one layer ({mode}) {t_attn:.2f} s, process peak RSS {rss:.0f} MB"
    )


def vae_embeddings(name: str, n: int = 8192) -> torch.Tensor:
    """The frame-0 embeddings e0 (n, D) that the VAE of preset ``name`` runs FPS on, for a bumpy grid of
    n vertices: the bundled weights for ``small`` when present, else (and for ``official``) the
    preset's initialisation."""
    cfg = preset(name)
    vae = RDMeshVAE(cfg.vae).eval()
    bundled = Path(__file__).resolve().parents[1] / "model" / "weights" / "small.safetensors"
    if name == "small" and bundled.is_file():
        from model.train.bundle import load_bundle

        vae = load_bundle(bundled).vae.eval()
    v, f = grid_mesh(n + 200)  # the grid rounds its count: take exactly n of its vertices
    v = v[:n]
    f = f[(f < n).all(1)]
    graph = build_graph([f], n, [n], cfg.vae.neighbour_mode, cfg.num_hops, cfg.alpha_hops)
    with torch.no_grad():
        _, e0 = vae.embed_condition(v[None], graph, torch.ones(1, n, dtype=torch.bool))
    return e0.float()


def bench_fps(n: int = 8192, k: int = 1024, presets: tuple[str, ...] = ("small", "official")) -> None:
    """FPS latency N -> K (median and best of 5 after a warm-up), plain and pruned kernels (same indices):
    xyz, Gaussian features of several widths, and the VAE embeddings the presets run FPS on."""
    cases = [("xyz of a grid mesh", grid_mesh(n + 200)[0][:n][None])]
    cases += [(f"Gaussian {c}-d", torch.randn(1, n, c, generator=torch.Generator().manual_seed(c))) for c in (32, 256)]
    cases += [(f"{p} VAE e0 ({preset(p).vae.dim}-d)", vae_embeddings(p, n)) for p in presets]
    for label, x in cases:
        times, outs = {}, {}
        for prune in (False, True):
            outs[prune] = farthest_point_sampling(x, None, k, prune=prune)
            ts = []
            for _ in range(5):
                t = time.perf_counter()
                farthest_point_sampling(x, None, k, prune=prune)
                ts.append(time.perf_counter() - t)
            times[prune] = ts
        same = "same indices" if torch.equal(outs[False], outs[True]) else "INDICES DIFFER"
        plain, pruned = (statistics.median(times[p]) * 1e3 for p in (False, True))
        print(
            f"FPS N={n} -> K={k}, {label}: plain median {plain:.1f} ms (best {min(times[False]) * 1e3:.1f}), "
            f"pruned median {pruned:.1f} ms (best {min(times[True]) * 1e3:.1f}), ratio {plain / pruned:.2f}x, "
            f"{same} (one thread)"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["small", "official"])
    ap.add_argument("--sizes", nargs="+", type=int, default=[1000, 5000, 8000])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--video-tokens", type=int, default=0, help="0: 1088 for official, 256 for small")
    ap.add_argument("--full-official", action="store_true", help="run the official 126-call sample in full")
    ap.add_argument("--skip-50k", action="store_true")
    ap.add_argument("--fps-only", action="store_true", help="only the farthest point sampling figures")
    ap.add_argument("--runs", type=int, default=3, help="timed runs per measurement (best is printed)")
    args = ap.parse_args()
    global RUNS
    RUNS = args.runs
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    if args.fps_only:
        bench_fps(presets=tuple(args.presets))
        return
    for name in args.presets:
        cfg = preset(name)
        vt = args.video_tokens or (1088 if cfg.video_encoder == "wan" else 256)
        bench_preset(cfg, args.sizes, args.full_official, vt)
    print()
    bench_fps(presets=tuple(args.presets))
    if not args.skip_50k:
        print()
        for name in args.presets:
            bench_neighbour_50k(preset(name))


if __name__ == "__main__":
    main()
