"""Generate motion for prepared clips with a trained model: the inference path of training and eval.

geometry encode (x0) -> video tokens -> CFG rectified-flow sample of [x1 | xt] -> unscale -> decode.
Everything runs in the normalised space of :func:`model.train.data.prepare_clip`.
"""

from __future__ import annotations

import torch

from model import flow
from model.config import ModelConfig
from model.dit import RDMeshDiT
from model.flow import LatentStats
from model.layers import NeighbourGraph
from model.vae import RDMeshVAE
from model.video import SilhouetteEncoder


@torch.no_grad()
def generate(
    cfg: ModelConfig,
    vae: RDMeshVAE,
    dit: RDMeshDiT,
    encoder: SilhouetteEncoder,
    stats: LatentStats,
    cond: torch.Tensor,
    valid_mask: torch.Tensor,
    graph: NeighbourGraph,
    video_tokens: torch.Tensor,
    *,
    steps: int | None = None,
    guidance_scale: float | None = None,
    method: str | None = None,
    seed: int = 0,
    noise_scale: float | None = None,
) -> torch.Tensor:
    """cond: (B, N, 3) normalised condition meshes, video_tokens: (B, L, V) from ``encoder`` ->
    generated sequences (B, T, N, 3) in the normalised space. Deterministic for a fixed ``seed``.

    Runs on the DiT's device (the inputs are moved there, the start noise drawn on the CPU) and returns
    on ``cond``'s."""
    s = cfg.sampler
    k = cfg.num_tokens(int(valid_mask.sum(-1).max()))
    home, dev = cond.device, next(dit.parameters()).device
    cond, valid_mask, video_tokens, stats = cond.to(dev), valid_mask.to(dev), video_tokens.to(dev), stats.to(dev)
    graph = NeighbourGraph(**{f: None if getattr(graph, f) is None else getattr(graph, f).to(dev)
                              for f in ("dense", "index", "weight")})
    x0_raw, e0, _ = vae.encode_geometry(cond, valid_mask, graph, k)
    x0 = (x0_raw - stats.f0_mean) / stats.f0_std  # (B, K, L) rescaled geometry latent
    gen = torch.Generator().manual_seed(seed)
    tau = s.noise_scale if noise_scale is None else noise_scale
    noise = (tau * torch.randn((cond.shape[0], k, dit.cfg.output_channels), generator=gen)).to(dev)
    res = flow.sample(
        dit,
        x0,
        video_tokens,
        steps=steps or s.steps,
        guidance_scale=s.guidance_scale if guidance_scale is None else guidance_scale,
        method=method or s.method,
        noise=noise,
    )
    latent = stats.unscale(res.samples)  # (B, K, C) raw latent
    latent = torch.cat([x0_raw, latent[..., x0_raw.shape[-1] :]], dim=-1)
    return vae.decode(latent, cond, e0).recon.to(home)
