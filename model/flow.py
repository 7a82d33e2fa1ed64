"""Rectified flow for R-DMesh latents: per-part rescaling, training loss and the CFG ODE sampler.

The sampler knows nothing of the network beyond "a callable returning a velocity" (diffusers'
split): any ``model(x (B, K, C), t (B,), context=...) -> (B, K, C)`` works, and the DiT's
:class:`~model.dit.VideoContext` lets it reuse the video keys/values across steps.

Time convention (official-format.md §5): t = 0 is noise, t = 1 is data; velocity target
``x_data − noise``. Latent tokens are [x0 (L) | x1 (L1) | xt (L)]; x0 (the geometry of the condition
mesh) is given and clamped, never generated.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from model.dit import RDMeshDiT, VideoContext

#################################################################################
#                              Latent statistics                                #
#################################################################################

_STAT_KEYS = ("f0_mean", "f0_std", "f1_mean", "f1_std", "ft_mean", "ft_std")


@dataclass
class LatentStats:
    """Per-channel mean/std of the three latent parts (the release's factors json)."""

    f0_mean: torch.Tensor  # (L,) x0 part
    f0_std: torch.Tensor
    f1_mean: torch.Tensor  # (L1,) jump part
    f1_std: torch.Tensor
    ft_mean: torch.Tensor  # (L,) trajectory part
    ft_std: torch.Tensor

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LatentStats:
        return cls(**{k: torch.as_tensor(d[k], dtype=torch.float32).reshape(-1) for k in _STAT_KEYS})

    @classmethod
    def from_json(cls, path: str | Path) -> LatentStats:
        return cls.from_dict(json.loads(Path(path).read_text()))

    @classmethod
    def identity(cls, latent_dim: int, latent_dim_x1: int) -> LatentStats:
        z, o = torch.zeros, torch.ones
        return cls(
            z(latent_dim), o(latent_dim), z(latent_dim_x1), o(latent_dim_x1), z(latent_dim), o(latent_dim)
        )

    def to_dict(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in _STAT_KEYS}

    def to(self, device: torch.device | str) -> LatentStats:
        """The same statistics on ``device`` (``self`` when they are already there)."""
        if self.f0_mean.device == torch.device(device):
            return self
        return LatentStats(**{k: getattr(self, k).to(device) for k in _STAT_KEYS})

    def _parts(self, x: torch.Tensor):
        L = self.f0_mean.numel()
        L1 = self.f1_mean.numel()
        return x[..., :L], x[..., L : L + L1], x[..., L + L1 :]

    def scale(self, x: torch.Tensor) -> torch.Tensor:
        """(..., 2L+L1) raw latent -> rescaled ``(x − mean) / std`` per part."""
        a, b, c = self._parts(x)
        return torch.cat(
            [
                (a - self.f0_mean) / self.f0_std,
                (b - self.f1_mean) / self.f1_std,
                (c - self.ft_mean) / self.ft_std,
            ],
            dim=-1,
        )

    def unscale(self, x: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`scale`: ``x·std + mean`` per part."""
        a, b, c = self._parts(x)
        return torch.cat(
            [a * self.f0_std + self.f0_mean, b * self.f1_std + self.f1_mean, c * self.ft_std + self.ft_mean],
            dim=-1,
        )


#################################################################################
#                                 Training loss                                 #
#################################################################################


def cosmap(u: torch.Tensor) -> torch.Tensor:
    """The release's time warp of the interpolation coefficient: ``1 − 1/(tan(π·u/2) + 1)``."""
    return 1 - 1 / (torch.tan(math.pi / 2 * u) + 1)


def rf_training_loss(
    model: Callable[..., torch.Tensor],
    x_start: torch.Tensor,
    vid_embed: torch.Tensor,
    latent_dim: int,
    latent_dim_x1: int,
    *,
    noise: torch.Tensor | None = None,
    u: torch.Tensor | None = None,
    drop_video: torch.Tensor | None = None,
    warped_time_input: bool = False,
    generator: torch.Generator | None = None,
    jump_weight: float = 1.0,
) -> dict[str, torch.Tensor]:
    """Rectified-flow loss on the jump and trajectory channels (x0 is given, never supervised).

    x_start: (B, K, C) rescaled data latents; vid_embed: (B, L, V). ``u`` (B,) uniform times (else
    ``torch.rand``), ``noise`` like x_start (else ``torch.randn``). ``x_s = s·x_start + (1 − s)·noise`` with
    ``s = cosmap(u)`` and the clean x0 channels; the network sees time ``u`` as released, or ``s`` with
    ``warped_time_input`` (consistent with the sampler's grid). ``drop_video`` (B,) bool zeroes those
    samples' video features (the CFG null condition). Returns per-sample ``mse_x1``, ``mse_xt``,
    ``loss = jump_weight · mse_x1 + mse_xt`` (B,; 1: the released sum); average ``loss`` over the batch to train.
    """
    b = x_start.shape[0]
    L, L1 = latent_dim, latent_dim_x1
    if noise is None:
        noise = torch.randn(x_start.shape, generator=generator).to(x_start)
    if u is None:
        u = torch.rand(b, generator=generator).to(x_start.device)
    s = cosmap(u)
    sv = s[:, None, None]
    x_s = sv * x_start + (1 - sv) * noise
    x_s = torch.cat([x_start[..., :L], x_s[..., L:]], dim=-1)
    if drop_video is not None:
        vid_embed = vid_embed * (~drop_video).to(vid_embed.dtype)[:, None, None]
    pred = model(x_s, s if warped_time_input else u, vid_embed)
    target = x_start - noise
    mse_x1 = ((pred[..., L : L + L1] - target[..., L : L + L1]) ** 2).mean(dim=(1, 2))
    mse_xt = ((pred[..., -L:] - target[..., -L:]) ** 2).mean(dim=(1, 2))
    return {"mse_x1": mse_x1, "mse_xt": mse_xt, "loss": jump_weight * mse_x1 + mse_xt}


#################################################################################
#                                    Sampler                                    #
#################################################################################


@dataclass
class SampleResult:
    """Sampler output: rescaled latents and the flow times at which the network was called."""

    samples: torch.Tensor  # (B, K, C)
    eval_times: list[float] = field(default_factory=list)


@torch.no_grad()
def sample(
    model: RDMeshDiT,
    x0: torch.Tensor,
    video: torch.Tensor | VideoContext,
    *,
    steps: int = 64,
    guidance_scale: float = 1.0,
    method: str = "midpoint",
    x1: torch.Tensor | None = None,
    noise: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    null_video: torch.Tensor | VideoContext | None = None,
    autocast_dtype: torch.dtype | None = None,
    noise_scale: float = 1.0,
) -> SampleResult:
    """Classifier-free-guidance ODE sampler of the release (``rf_sample_vc_misalign``).

    x0: (B, K, L) clean rescaled geometry latent; video: (B, L_v, V) features or a precomputed
    :class:`VideoContext`; x1: optional (B, K, L1) jump latent held fixed (the ``--no_jump`` mode).
    The state starts at ``noise`` (B, K, C) (else ``noise_scale · torch.randn``) and is integrated over
    ``linspace(0, 1, steps)`` with ``midpoint`` (as released; 2 calls per interval) or ``euler``
    (1 call). Each call evaluates [conditional; null] as one batch of 2B, the null condition being
    all-zero video features (or ``null_video``), with x0 (and x1) clamped, and mixes
    ``uncond + g·(cond − uncond)``. The output has x0 (and x1) clamped too.
    """
    if steps < 2:
        raise ValueError("steps must be >= 2 (grid points of linspace(0, 1, steps))")
    b, k, L = x0.shape
    c = model.cfg.output_channels
    L1 = c - 2 * L
    if isinstance(video, VideoContext):
        if not isinstance(null_video, VideoContext):
            raise ValueError("pass null_video as a VideoContext when video is one")
        ctx = VideoContext.cat([video, null_video])
    else:
        nv = torch.zeros_like(video) if null_video is None else null_video
        ctx = model.video_context(torch.cat([video, nv]))  # one batch of 2B, as released
    x = noise.clone() if noise is not None else noise_scale * torch.randn((b, k, c), generator=generator).to(x0.device)
    x0_2 = torch.cat([x0, x0])
    x1_2 = None if x1 is None else torch.cat([x1, x1])
    times: list[float] = []

    def clamp(y: torch.Tensor, fixed0: torch.Tensor, fixed1: torch.Tensor | None) -> torch.Tensor:
        parts = [fixed0, y[..., L : L + L1] if fixed1 is None else fixed1, y[..., L + L1 :]]
        return torch.cat(parts, dim=-1)

    def velocity(t: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        times.append(float(t))
        yy = clamp(torch.cat([y, y]), x0_2, x1_2)  # (2B, K, C)
        tt = t.reshape(1).expand(2 * b)
        with torch.autocast(
            "cpu", dtype=autocast_dtype or torch.bfloat16, enabled=autocast_dtype is not None
        ):
            out = model(yy, tt, context=ctx)
        cond, uncond = out.float().chunk(2)
        return uncond + guidance_scale * (cond - uncond)

    grid = torch.linspace(0, 1, steps, device=x0.device)
    for t0, t1 in zip(grid[:-1], grid[1:], strict=True):
        dt = t1 - t0
        if method == "midpoint":
            half_dt = 0.5 * dt
            f0 = velocity(t0, x)
            x = x + dt * velocity(t0 + half_dt, x + f0 * half_dt)
        elif method == "euler":
            x = x + dt * velocity(t0, x)
        else:
            raise ValueError(f"unknown sampler method {method!r}")
    return SampleResult(clamp(x, x0, x1), times)


def evaluations_per_sample(method: str, steps: int) -> int:
    """Network calls (each of batch 2B) of one :func:`sample`."""
    return (steps - 1) * (2 if method == "midpoint" else 1)
