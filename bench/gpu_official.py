"""GPU benchmark of the ``official`` preset with random weights at full size (no checkpoints needed).

Builds Wan2.2-TI2V-5B (diffusers ``WanTransformer3DModel`` on the meta device, materialised on the
GPU in bfloat16 with diffusers' float32 modules kept in float32; the Wan2.2 VAE in float32) and the
released R-DMesh architecture (VAE 256-d 8+8 blocks, DiT 512 × 12, float32), all with random
weights, and times on one 64-frame clip (65 frames with the duplicated first one) at 256²:

- Wan feature extraction (release preprocessing on the CPU, whole-clip VAE encode, blocks 0..10),
- the R-DMesh static mesh encode (neighbour graph + geometry stream + FPS),
- DiT sampling: 64-point midpoint grid (126 calls) with classifier-free guidance (batch 2),
- the R-DMesh VAE decode of T = 64 frames,

each cold (first call) and warm (second call), with the peak GPU memory of each stage and overall.
Random weights give meaningless animations; the timings and memory are those of the real sizes.

    python bench/gpu_official.py [--vertices 8192] [--wan-layers 30] [--device cuda]
    python bench/gpu_official.py --tiny        # CPU smoke test: tiny Wan + fixture-size R-DMesh

``--wan-layers`` builds fewer Wan blocks (≥ 11 keeps the result identical: extraction stops after
block 10) when memory is short. Needs the ``[wan]`` extra.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model import dmesh, flow  # noqa: E402
from model.config import fixture, official  # noqa: E402
from model.dit import RDMeshDiT  # noqa: E402
from model.layers import NeighbourGraph  # noqa: E402
from model.vae import RDMeshVAE, build_graph  # noqa: E402
from model.video import wan  # noqa: E402

#: --tiny: a 2-block, 32-wide Wan with the Wan2.2 VAE layout at base width 8 (as tests/model/wan_tiny.py).
TINY_TRANSFORMER = {**wan.TI2V_5B_TRANSFORMER, "num_attention_heads": 2, "attention_head_dim": 16,
                    "ffn_dim": 48, "num_layers": 2}
TINY_VAE = {**wan.TI2V_5B_VAE, "base_dim": 8, "decoder_base_dim": 8, "num_res_blocks": 1}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_reset(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def _peak_gib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None


@torch.no_grad()
def _init_(module: torch.nn.Module, gen: torch.Generator) -> None:
    """Random weights in place: matrices/convs N(0, 0.02), norm scales 1, vectors N(0, 0.02)."""
    for name, p in module.named_parameters():
        if p.ndim == 1 and "norm" in name:
            p.fill_(1.0)
        else:
            p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float32).to(p.device, p.dtype) * 0.02)


def build_wan(t_cfg: dict[str, Any], v_cfg: dict[str, Any], device: torch.device, dtype: torch.dtype) -> wan.WanModels:
    """Random-weight Wan models of the given diffusers configs: built on meta, materialised on ``device``."""
    from diffusers import AutoencoderKLWan, WanTransformer3DModel

    gen = torch.Generator().manual_seed(0)
    with torch.device("meta"):
        transformer = WanTransformer3DModel(**t_cfg)
    transformer = transformer.to_empty(device=device)
    _init_(transformer, gen)
    # the rotary tables are buffers computed at construction: rebuild them for real
    rope = type(transformer.rope)(t_cfg["attention_head_dim"], tuple(t_cfg["patch_size"]), t_cfg["rope_max_seq_len"])
    transformer.rope = rope.to(device)
    # bf16 except what diffusers keeps in float32 (time embedding, modulation tables, norms, rotary tables)
    keep = set(WanTransformer3DModel._keep_in_fp32_modules or ())
    with torch.no_grad():
        for name, t in [*transformer.named_parameters(), *transformer.named_buffers()]:
            t.data = t.data.to(torch.float32 if keep & set(name.split(".")) else dtype)
    stats = {"latents_mean": [0.0] * v_cfg["z_dim"], "latents_std": [1.0] * v_cfg["z_dim"]}
    with torch.device("meta"):
        vae = AutoencoderKLWan(**v_cfg, **stats)
    vae = vae.to_empty(device=device)
    _init_(vae, gen)
    return wan.WanModels(transformer=transformer.eval().requires_grad_(False), vae=vae.eval().requires_grad_(False))


def _mesh(n_target: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed UV sphere with about ``n_target`` welded vertices: (N, 3) float64, (F, 3) int64."""
    import trimesh

    a = max(4, int(round(np.sqrt(n_target / 4))))
    m = trimesh.creation.uv_sphere(radius=0.5, count=[a, 2 * a])
    m.merge_vertices()
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _to(t: torch.Tensor | None, device: torch.device) -> torch.Tensor | None:
    return None if t is None else t.to(device)


def _timed(device: torch.device, fn: Any) -> tuple[Any, float, float | None]:
    _sync(device)
    _peak_reset(device)
    t0 = time.perf_counter()
    out = fn()
    _sync(device)
    return out, time.perf_counter() - t0, _peak_gib(device)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tiny", action="store_true", help="tiny models on the CPU (smoke test)")
    ap.add_argument("--device", default=None, help="default: cuda, or cpu with --tiny")
    ap.add_argument("--vertices", type=int, default=None, help="mesh size (default 8192; 200 --tiny)")
    ap.add_argument("--wan-layers", type=int, default=None, help="Wan blocks to build (default: all)")
    ap.add_argument("--steps", type=int, default=None, help="sampler grid points (default: the preset's 64)")
    ap.add_argument("--guidance", type=float, default=1.5, help="CFG scale (the batch is 2 either way)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)

    device = torch.device(args.device or ("cpu" if args.tiny else "cuda"))
    if device.type == "cuda" and not torch.cuda.is_available():
        print("no CUDA device: run with --tiny for the CPU smoke test", file=sys.stderr)
        return 2
    torch.backends.cuda.matmul.allow_tf32 = False  # the release's DiT/VAE run in float32
    cfg = fixture() if args.tiny else official()
    t_cfg = dict(TINY_TRANSFORMER if args.tiny else wan.TI2V_5B_TRANSFORMER)
    v_cfg = dict(TINY_VAE if args.tiny else wan.TI2V_5B_VAE)
    if args.wan_layers:
        t_cfg["num_layers"] = args.wan_layers
    block = 1 if args.tiny else wan.DEFAULT_BLOCK
    T, S = cfg.T, cfg.image_size
    steps = args.steps or cfg.sampler.steps
    wan_dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    figures: dict[str, Any] = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "tiny": args.tiny,
        "frames": T + 1,
        "image_size": S,
        "wan_layers_built": t_cfg["num_layers"],
        "wan_block": block,
        "steps": steps,
        "guidance": args.guidance,
    }

    t0 = time.perf_counter()
    models = build_wan(t_cfg, v_cfg, device, wan_dtype)
    torch.manual_seed(0)
    video_dim = t_cfg["num_attention_heads"] * t_cfg["attention_head_dim"]
    dit_cfg = dataclasses.replace(cfg.dit, video_dim=video_dim)
    vae = RDMeshVAE(cfg.vae).to(device).eval()
    dit = RDMeshDiT(dit_cfg).to(device).eval()
    with torch.no_grad():  # zero-initialised output layers would hide the work of the sampler
        for p in dit.parameters():
            p.add_(0.02 * torch.randn_like(p))
    _sync(device)
    figures["build_s"] = round(time.perf_counter() - t0, 2)
    figures["wan_params_b"] = round(sum(p.numel() for p in models.transformer.parameters()) / 1e9, 3)
    figures["memory_after_build_gib"] = _peak_gib(device)
    encoder = wan.WanVideoEncoder(models, num_frames=T, size=S, block=block)

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(T, 360, 480, 3), dtype=np.uint8)
    verts, faces = _mesh(args.vertices or (200 if args.tiny else 8192))
    n = verts.shape[0]
    k = cfg.num_tokens(n)
    figures.update(vertices=n, tokens=k)

    with torch.no_grad():
        for run in ("cold", "warm"):
            clip, t_pre, _ = _timed(device, lambda: wan.preprocess_frames(frames, T, S)[None])
            feats, t_wan, m_wan = _timed(device, lambda clip=clip: encoder.encode_clip(clip))
            video = feats.to(device)

            def encode_mesh() -> tuple[torch.Tensor, torch.Tensor]:
                c = torch.as_tensor(verts, dtype=torch.float32)
                norm = dmesh.fit_normalisation(c, variant=cfg.normalisation)
                cond = norm.apply_cond(c)[None].to(device)
                graph = build_graph([faces], n, [n], cfg.vae.neighbour_mode, cfg.num_hops, cfg.alpha_hops)
                graph = NeighbourGraph(
                    **{f.name: _to(getattr(graph, f.name), device) for f in dataclasses.fields(graph)}
                )
                valid = torch.ones(1, n, dtype=torch.bool, device=device)
                x0, e0, _ = vae.encode_geometry(cond, valid, graph, k, generator=torch.Generator().manual_seed(0))
                return x0, e0, cond

            (x0, e0, cond), t_enc, m_enc = _timed(device, encode_mesh)
            res, t_dit, m_dit = _timed(
                device,
                lambda x0=x0, video=video: flow.sample(
                    dit, x0, video, steps=steps, guidance_scale=args.guidance, method="midpoint",
                    generator=torch.Generator().manual_seed(0),
                ),
            )
            dec, t_dec, m_dec = _timed(device, lambda res=res, cond=cond, e0=e0: vae.decode(res.samples, cond, e0))
            figures[run] = {
                "preprocess_s": round(t_pre, 3),
                "wan_features_s": round(t_wan, 3),
                "wan_peak_gib": m_wan,
                "mesh_encode_s": round(t_enc, 3),
                "mesh_encode_peak_gib": m_enc,
                "dit_sample_s": round(t_dit, 3),
                "dit_calls": 2 * (steps - 1),
                "dit_peak_gib": m_dit,
                "vae_decode_s": round(t_dec, 3),
                "vae_decode_peak_gib": m_dec,
            }
    figures["video_tokens"] = list(feats.shape)
    figures["decoded"] = list(dec.recon.shape)
    figures["finite"] = bool(torch.isfinite(feats).all() and torch.isfinite(dec.recon).all())
    if device.type == "cuda":
        figures["peak_gib_overall"] = round(torch.cuda.max_memory_reserved(device) / 2**30, 2)

    w = figures["warm"]
    print(f"device {figures['device']}  torch {figures['torch']}  (random weights{', TINY' if args.tiny else ''})")
    print(f"Wan: {figures['wan_params_b']} B params, {t_cfg['num_layers']} blocks built, block {block} taken; "
          f"clip {T + 1} × {S}² → tokens {figures['video_tokens']}")
    print(f"mesh: {n} vertices, K = {k} tokens; DiT {cfg.dit.width} × {cfg.dit.layers}, {steps}-point midpoint "
          f"+ CFG = {w['dit_calls']} calls of batch 2")
    for run in ("cold", "warm"):
        r = figures[run]
        print(f"{run:>5}: preprocess {r['preprocess_s']:.3f} s | Wan features {r['wan_features_s']:.3f} s "
              f"(peak {r['wan_peak_gib']}) | mesh encode {r['mesh_encode_s']:.3f} s | DiT sampling "
              f"{r['dit_sample_s']:.3f} s (peak {r['dit_peak_gib']}) | VAE decode {r['vae_decode_s']:.3f} s "
              f"(peak {r['vae_decode_peak_gib']})")
    if device.type == "cuda":
        print(f"peak GPU memory: {figures['peak_gib_overall']} GiB reserved; build {figures['build_s']} s")
    print(f"outputs finite: {figures['finite']}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return 0 if figures["finite"] else 1


if __name__ == "__main__":
    sys.exit(main())
