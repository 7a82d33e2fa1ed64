"""The bundled model file: VAE + DiT + silhouette encoder + latent statistics in one safetensors file.

The layout is :mod:`model.weights`' (``vae.*``, ``dit.*``, ``stats.*``, the ModelConfig in the header),
extended by ``video.*`` (the :class:`~model.video.SilhouetteEncoder` state dict) and the header key
``video_config`` (its :class:`~model.video.SilhouetteEncoderConfig` as JSON). ``model.weights.load_model``
still reads such a file (it ignores ``video.*``); :func:`load_bundle` reads all of it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from model import weights
from model.config import ModelConfig
from model.dit import RDMeshDiT
from model.flow import LatentStats
from model.vae import RDMeshVAE
from model.video import SilhouetteEncoder, SilhouetteEncoderConfig


@dataclass
class Bundle:
    """A loaded bundle: config, networks in eval mode (float32) and latent statistics."""

    config: ModelConfig
    vae: RDMeshVAE
    dit: RDMeshDiT
    video_encoder: SilhouetteEncoder
    stats: LatentStats
    video_config: SilhouetteEncoderConfig
    metadata: dict[str, str] = field(default_factory=dict)


def _tensors(prefix: str, module: torch.nn.Module, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    buffers = {name for name, _ in module.named_buffers()}
    out = {}
    for k, v in module.state_dict().items():
        t = v.detach().cpu()
        if k not in buffers and t.is_floating_point():
            t = t.to(dtype)
        out[f"{prefix}.{k}"] = t.contiguous()
    return out


def save_bundle(
    path: str | Path,
    config: ModelConfig,
    vae: RDMeshVAE,
    dit: RDMeshDiT,
    video_encoder: SilhouetteEncoder,
    stats: LatentStats,
    *,
    dtype: torch.dtype = torch.float16,
    source: dict[str, Any] | None = None,
) -> Path:
    """Write the bundle (parameters as ``dtype``, buffers and statistics float32)."""
    tensors = {**_tensors("vae", vae, dtype), **_tensors("dit", dit, dtype),
               **_tensors("video", video_encoder, dtype)}
    for k, v in stats.to_dict().items():
        tensors[f"stats.{k}"] = torch.tensor(v, dtype=torch.float32)
    meta = {
        "format": weights.FORMAT,
        "format_version": weights.FORMAT_VERSION,
        "config": config.to_json(),
        "video_config": video_encoder.cfg.to_json(),
        "source": json.dumps(source or {}, sort_keys=True),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata=meta)
    return path


def load_bundle(path: str | Path = weights.BUNDLED_SMALL, device: str | torch.device = "cpu") -> Bundle:
    """Load a bundle written by :func:`save_bundle` (default: the bundled ``small`` model)."""
    path = Path(path)
    loaded = weights.load_model(path, device)
    if loaded.vae is None or loaded.dit is None or loaded.stats is None:
        raise ValueError(f"{path} lacks the VAE, the DiT or the latent statistics")
    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata() or {})
        video_sd = {k[len("video.") :]: f.get_tensor(k).float() for k in f.keys() if k.startswith("video.")}  # noqa: SIM118
    if "video_config" not in meta or not video_sd:
        raise ValueError(f"{path} holds no silhouette video encoder (video.* / video_config)")
    vcfg = SilhouetteEncoderConfig.from_json(meta["video_config"])
    enc = SilhouetteEncoder(vcfg)
    enc.load_state_dict(video_sd, strict=True)
    return Bundle(loaded.config, loaded.vae, loaded.dit, enc.to(device).eval(), loaded.stats, vcfg, meta)
