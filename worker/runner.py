"""The model stages of a job: normalise → encode geometry → encode video → CFG sample → decode → denormalise.

This is the diffusers-style pipeline wiring of the networks (``model/``): the VAE, the DiT, the
rectified-flow sampler and a video encoder know nothing of each other; this module feeds each the
other's outputs. One :class:`ModelRunner` is built per process and reused across jobs.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from model import dmesh
from model.config import ModelConfig
from model.flow import LatentStats, sample
from model.layers import NeighbourGraph
from model.vae import RDMeshVAE, build_graph


class VideoEncoder(Protocol):
    """Turns framed silhouettes (B, T, S, S) in [0, 1] into video tokens (B, L, V)."""

    def __call__(self, masks: torch.Tensor) -> torch.Tensor: ...


@dataclass
class ModelOutput:
    """Frames of the animation in the model's (welded, rotated-into-view) vertex space."""

    frames: np.ndarray  # (T, N, 3) world units: frame 1 is the rectified pose
    frames_no_jump: np.ndarray  # (T, N, 3) the same trajectories with the jump offset forced to zero
    jump: np.ndarray  # (N, 3) predicted jump offset (world units)
    timings: dict[str, float] = field(default_factory=dict)
    num_tokens: int = 0


def native_bf16(device: torch.device) -> bool:
    """Whether bf16 autocast pays on ``device``: CUDA, or a CPU with AMX tiles or AVX512-BF16.

    torch exposes the CPU checks only as private helpers; when they are missing, say no (fp32 is
    always correct, bf16 is only an optimisation).
    """
    if device.type == "cuda":
        return True
    if device.type != "cpu":
        return False
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in checks)


class ModelRunner:
    """A loaded model (config, VAE, DiT, video encoder, latent statistics) ready to animate meshes."""

    def __init__(
        self,
        cfg: ModelConfig,
        vae: RDMeshVAE,
        dit: torch.nn.Module,
        video_encoder: VideoEncoder,
        stats: LatentStats,
        device: str = "cpu",
        *,
        autocast_bf16: bool = False,
    ) -> None:
        self.cfg = cfg
        self.vae = vae.eval()
        self.dit = dit.eval()
        self.video_encoder = video_encoder
        self.stats = stats
        self.device = torch.device(device)
        # bf16 only where the hardware computes it natively: emulated on an AVX2-only CPU it made the
        # small preset's 5k-vertex sample 3.6 s against fp32's (see native_bf16)
        self.autocast_bf16 = autocast_bf16 and native_bf16(self.device)
        self.lock = threading.Lock()  # one job at a time per loaded model

    @classmethod
    def from_bundle(cls, path: str | Path, device: str = "cpu") -> ModelRunner:
        """Load a bundled weights file (VAE + DiT + video encoder + statistics, model.train.bundle)."""
        from model.train.bundle import load_bundle

        b = load_bundle(path, device=device)
        return cls(
            b.config, b.vae, b.dit, b.video_encoder, b.stats, device, autocast_bf16=b.config.dit_autocast_bf16
        )

    @classmethod
    def untrained(cls, preset_name: str = "small", seed: int = 0, device: str = "cpu") -> ModelRunner:
        """The preset's architecture with freshly initialised weights and identity latent statistics.

        For timing and for tests of the job's plumbing only: its animations are meaningless.
        """
        from model.config import preset
        from model.dit import dit_from_config
        from model.vae import vae_from_config
        from model.video.silhouette_encoder import SilhouetteEncoder, silhouette_encoder_config

        torch.manual_seed(seed)
        cfg = preset(preset_name)
        encoder = SilhouetteEncoder(silhouette_encoder_config(cfg)).eval()
        stats = LatentStats.identity(cfg.vae.latent_dim, cfg.vae.latent_dim_x1)
        vae, dit = vae_from_config(cfg), dit_from_config(cfg)
        with torch.no_grad():  # zero-initialised output layers would make every output ignore the sample
            for module in (vae, dit, encoder):
                for p in module.parameters():
                    p.add_(0.02 * torch.randn_like(p))
        return cls(cfg, vae, dit, encoder, stats, device)

    @torch.no_grad()
    def animate(
        self,
        cond: np.ndarray,
        faces: np.ndarray,
        silhouettes: np.ndarray,
        *,
        steps: int | None = None,
        cfg_scale: float | None = None,
        seed: int = 0,
        video_rgb: np.ndarray | None = None,
    ) -> ModelOutput:
        """cond (N, 3) welded mesh, faces (F, 3), silhouettes (T, S, S) framed masks -> :class:`ModelOutput`.

        A Wan video encoder (``cfg.video_encoder == "wan"``, the official preset) takes the RGB frames
        ``video_rgb`` (>= T, H, W, 3) uint8 instead of the silhouettes.
        """
        import time

        cfg = self.cfg
        T = cfg.T
        if silhouettes.shape != (T, cfg.image_size, cfg.image_size):
            raise ValueError(f"silhouettes must be ({T}, {cfg.image_size}, {cfg.image_size}), got {silhouettes.shape}")
        timings: dict[str, float] = {}
        gen = torch.Generator().manual_seed(int(seed))
        with self.lock:
            t0 = time.perf_counter()
            norm = dmesh.fit_normalisation(torch.as_tensor(cond, dtype=torch.float32), variant=cfg.normalisation)
            cond_n = norm.apply_cond(torch.as_tensor(cond, dtype=torch.float32))[None].to(self.device)  # (1, N, 3)
            n = cond_n.shape[1]
            valid = torch.ones(1, n, dtype=torch.bool, device=self.device)
            graph = _to_device(
                build_graph([np.asarray(faces)], n, [n], cfg.vae.neighbour_mode, cfg.num_hops, cfg.alpha_hops),
                self.device,
            )
            k = cfg.num_tokens(n)
            x0, e0, _ = self.vae.encode_geometry(cond_n, valid, graph, k, generator=gen)  # (1, K, L), (1, N, D)
            L = cfg.vae.latent_dim
            x0s = self.stats.scale(torch.cat([x0, x0.new_zeros(1, x0.shape[1], cfg.vae.latent_channels - L)], -1))[
                ..., :L
            ]
            timings["encode_mesh"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            if cfg.video_encoder == "wan":
                if video_rgb is None:
                    raise ValueError("the Wan video encoder needs the RGB frames (video_rgb)")
                video = self.video_encoder(video_rgb).to(self.device)  # (1, L_v, V)
            else:
                masks = torch.as_tensor(silhouettes, dtype=torch.float32, device=self.device)[None]  # (1, T, S, S)
                cond_sil = None
                if self.video_encoder.cfg.cond_image:  # the mesh as posed, same framing
                    from model.video import condition_silhouette

                    cond_sil = torch.as_tensor(condition_silhouette(cond, faces, cfg.image_size),
                                               device=self.device)[None]  # (1, S, S)
                video = self.video_encoder(masks, cond_sil)  # (1, L_v, V)
            timings["encode_video"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            result = sample(
                self.dit,
                x0s,
                video,
                steps=steps or cfg.sampler.steps,
                guidance_scale=cfg.sampler.guidance_scale if cfg_scale is None else cfg_scale,
                method=cfg.sampler.method,
                generator=gen,
                noise_scale=cfg.sampler.noise_scale,
                autocast_dtype=torch.bfloat16 if self.autocast_bf16 else None,
            )
            timings["sample"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            latent = self.stats.unscale(result.samples)
            dec = self.vae.decode(latent, cond_n, e0)
            recon = dec.recon[0].float()  # (T, N, 3) normalised
            no_jump = (cond_n + dec.rel_xt)[0].float()  # trajectories applied to the unrectified pose
            frames = norm.invert_seq(recon).cpu().numpy().astype(np.float64)
            frames_nj = norm.invert_seq(no_jump).cpu().numpy().astype(np.float64)
            jump = ((dec.recon_x1[0] - cond_n[0]) * norm.v_max).cpu().numpy().astype(np.float64)
            timings["decode"] = time.perf_counter() - t0
        return ModelOutput(frames=frames, frames_no_jump=frames_nj, jump=jump, timings=timings, num_tokens=k)


def _to_device(graph: NeighbourGraph, device: torch.device) -> NeighbourGraph:
    def move(t: torch.Tensor | None) -> torch.Tensor | None:
        return None if t is None else t.to(device)

    return NeighbourGraph(dense=move(graph.dense), index=move(graph.index), weight=move(graph.weight))
