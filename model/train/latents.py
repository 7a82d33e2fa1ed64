"""Latent extraction with a trained VAE and the per-part statistics the DiT is trained on.

Each clip's latent is the posterior mean [x0 | mean_x1 | mean_xt] (K, 2L+L1); the statistics are the
per-channel mean and standard deviation over every token of every training clip (the release's
factors json), so :meth:`model.flow.LatentStats.scale` maps latents to roughly unit variance.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from model.config import ModelConfig
from model.flow import LatentStats
from model.train.data import PreparedClip, collate
from model.train.device import batch_to
from model.vae import RDMeshVAE


@torch.no_grad()
def extract_latents(
    vae: RDMeshVAE, cfg: ModelConfig, clips: Sequence[PreparedClip], batch_size: int = 8
) -> torch.Tensor:
    """Posterior-mean latents of ``clips``: (n, K, 2L+L1) float32 on the CPU (K tokens, fixed per preset),
    computed on the VAE's device."""
    vae.eval()
    dev = next(vae.parameters()).device
    out = []
    for i in range(0, len(clips), batch_size):
        items = clips[i : i + batch_size]
        # token count per clip, as at inference (one mesh at a time): K depends on N only via the rule
        for n_group in _group_by_tokens(items, cfg):
            b = batch_to(collate(n_group), dev)
            k = cfg.num_tokens(int(b.valid_mask.sum(-1).max()))
            enc = vae.encode(b.pc, b.valid_mask, b.graph, k, sample_posterior=False)
            out.extend(torch.cat([enc.x0, enc.mean_x1, enc.mean_xt], dim=-1).cpu().unbind(0))
    return torch.stack(out)


def _group_by_tokens(items: Sequence[PreparedClip], cfg: ModelConfig) -> list[list[PreparedClip]]:
    """Consecutive runs of clips sharing a token count, so a batch's K is every clip's own K."""
    groups: list[list[PreparedClip]] = []
    last = None
    for it in items:
        k = cfg.num_tokens(it.n_vertices)
        if groups and k == last:
            groups[-1].append(it)
        else:
            groups.append([it])
            last = k
    return groups


def latent_stats(latents: torch.Tensor, cfg: ModelConfig, min_std: float = 1e-4) -> LatentStats:
    """Per-channel mean / std over (clips, tokens) of (n, K, 2L+L1) latents, split into the three parts."""
    flat = latents.reshape(-1, latents.shape[-1]).double()
    mean, std = flat.mean(0).float(), flat.std(0).clamp_min(min_std).float()
    L, L1 = cfg.vae.latent_dim, cfg.vae.latent_dim_x1
    return LatentStats(
        f0_mean=mean[:L], f0_std=std[:L],
        f1_mean=mean[L : L + L1], f1_std=std[L : L + L1],
        ft_mean=mean[L + L1 :], ft_std=std[L + L1 :],
    )
