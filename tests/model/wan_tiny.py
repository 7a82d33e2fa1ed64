"""A tiny random Wan2.2-layout model (2 blocks, small widths) written with ``save_pretrained``.

Same classes and the same folder layout as Wan2.2-TI2V-5B-Diffusers (``transformer/``, ``vae/``), so
tests load it through :func:`model.video.wan.load_wan` exactly as the real one. Needs diffusers.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from model.video.wan import TI2V_5B_TRANSFORMER, TI2V_5B_VAE

#: 2 blocks, 2 heads × 16 = 32 wide; the real text width (4096) so the release's null context fits.
TINY_TRANSFORMER: dict[str, Any] = {
    **TI2V_5B_TRANSFORMER,
    "num_attention_heads": 2,
    "attention_head_dim": 16,
    "ffn_dim": 48,
    "num_layers": 2,
}
#: The Wan2.2 VAE layout (residual, 2×2 patchify, z 48, temporal down-sampling [F, T, T]) at base width 8.
TINY_VAE: dict[str, Any] = {**TI2V_5B_VAE, "base_dim": 8, "decoder_base_dim": 8, "num_res_blocks": 1}


def build_tiny_wan(directory: Path, seed: int = 0) -> Path:
    """Random tiny transformer + VAE saved under ``directory`` (``transformer/``, ``vae/``)."""
    from diffusers import AutoencoderKLWan, WanTransformer3DModel

    torch.manual_seed(seed)
    transformer = WanTransformer3DModel(**TINY_TRANSFORMER)
    g = torch.Generator().manual_seed(seed + 1)
    stats = {
        "latents_mean": (torch.randn(48, generator=g) * 0.5).tolist(),
        "latents_std": (torch.rand(48, generator=g) + 0.5).tolist(),
    }
    vae = AutoencoderKLWan(**TINY_VAE, **stats)
    with torch.no_grad():  # RMS norms start at one and biases at zero: make every parameter matter
        for module in (transformer, vae):
            for p in module.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=g))
    transformer.save_pretrained(directory / "transformer")
    vae.save_pretrained(directory / "vae")
    return directory
