"""Model configurations: plain dataclasses, stored as JSON beside the weights, and named presets.

A preset fixes every dimension of the VAE and the DiT, the frame count T, the silhouette size S,
the graph weighting and the sampler. ``official`` is the released architecture with every quirk of
the release (official-format.md); ``small`` is the CPU default. The field names of
:class:`VAEConfig` and :class:`DiTConfig` that also exist in the official ``training_config.json``
have the official meaning, so an official json maps onto them one to one
(:func:`from_official_training_config`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal

NeighbourMode = Literal["dense", "sparse", "sparse_official"]
SamplerMethod = Literal["midpoint", "euler"]

#################################################################################
#                                   VAE                                         #
#################################################################################


@dataclass(frozen=True)
class VAEConfig:
    """R-DMesh VAE dimensions and behaviour switches (official names where the release has them)."""

    enc_depth: int = 8
    dec_depth: int = 8
    dim: int = 256
    latent_dim: int = 64  # L: geometry (x0) and trajectory (xt) latent width
    latent_dim_x1: int = 16  # L1: jump latent width
    T: int = 64
    num_traj: int = 512  # K used when no token count is passed
    n_layers: int = 2  # neighbour-attention layers
    heads: int = 8  # decoder Triflow heads (the official json does not store these two)
    dim_head: int = 64
    # --- switches that are ours (the official values reproduce the release) ---
    mask_padding: bool = False  # mask padded vertices out of every attention
    neighbour_mode: NeighbourMode = "dense"  # dense (B,N,N) hop matrix, or sparse neighbour lists
    neighbour_chunk: int = 2048  # query rows per chunk of the sparse neighbour attention
    fps_random_start: bool = True  # replace FPS indices <= 0 by random vertices, as released
    traj_freqs: int = 10  # octaves of the trajectory embedding's NeRF features (the release: 10)

    @property
    def output_dim(self) -> int:
        """3T: trajectory values per vertex."""
        return 3 * self.T

    @property
    def latent_channels(self) -> int:
        """2L + L1: channels of a token of the latent [x0 | x1 | xt]."""
        return 2 * self.latent_dim + self.latent_dim_x1


#################################################################################
#                                   DiT                                         #
#################################################################################


@dataclass(frozen=True)
class DiTConfig:
    """Rectified-flow DiT dimensions (official ``rf_config`` names)."""

    width: int = 512
    layers: int = 12
    heads: int = 8
    input_channels: int = 144
    output_channels: int = 144
    dit_layers: int = 1  # number of Wan layers concatenated on the feature axis
    video_dim: int = 3072  # feature width of one video layer (Wan2.2-TI2V-5B: 3072)
    init_scale: float = 0.25
    # Init scale of the video cross-attention's linears (None: ``init_scale``, the release). See
    # model/weights/README.md, session 9: at 0.25 the small preset's cross-attention stayed uniform
    # and added ~1 % to the residual stream after 4,000 CPU steps.
    video_init_scale: float | None = None

    @property
    def video_channels(self) -> int:
        """Width of the video tokens the DiT projects: ``video_dim · dit_layers``."""
        return self.video_dim * self.dit_layers


#################################################################################
#                                 Sampler                                       #
#################################################################################


@dataclass(frozen=True)
class SamplerConfig:
    """Classifier-free-guidance ODE sampler settings (job parameters may override them)."""

    method: SamplerMethod = "midpoint"
    steps: int = 64  # grid points of linspace(0, 1, steps): steps-1 intervals
    guidance_scale: float = 1.0
    # The start state is noise_scale · N(0, I) (1: the release). Below 1 the ODE starts nearer the
    # noise distribution's centre: samples move toward the conditional mean (a temperature).
    noise_scale: float = 1.0


#################################################################################
#                                  Model                                        #
#################################################################################


@dataclass(frozen=True)
class ModelConfig:
    """Everything a preset fixes: networks, sampler, graph weighting, token rule, frames and framing."""

    name: str
    vae: VAEConfig
    dit: DiTConfig
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    num_hops: int = 4
    alpha_hops: float = 0.5
    min_tokens: int = 512  # official token rule K = max(min_tokens, N // tokens_per_vertex) ...
    tokens_per_vertex: int = 8
    max_tokens: int | None = None  # ... capped by a preset if set
    normalisation: Literal["training", "inference", "extraction"] = "inference"
    image_size: int = 256  # S: silhouette / video frame side
    framing: Literal["union_box", "official"] = "official"
    video_encoder: Literal["wan", "silhouette"] = "wan"
    # bf16 autocast for the DiT calls of the sampler (CPU AMX). The VAE stays float32: FPS on bf16
    # embeddings picks other tokens, and a bf16 decode costs ~1e-3 in vertex positions for little time.
    dit_autocast_bf16: bool = False

    @property
    def T(self) -> int:  # noqa: N802 - the paper's symbol
        """Frames generated per clip."""
        return self.vae.T

    def num_tokens(self, n_vertices: int) -> int:
        """Latent tokens K for a mesh of ``n_vertices`` welded vertices."""
        k = max(self.min_tokens, n_vertices // self.tokens_per_vertex)
        return k if self.max_tokens is None else min(k, self.max_tokens)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        d = dict(d)
        d["vae"] = VAEConfig(**d["vae"])
        d["dit"] = DiTConfig(**d["dit"])
        d["sampler"] = SamplerConfig(**d.get("sampler", {}))
        return cls(**d)

    @classmethod
    def from_json(cls, s: str) -> ModelConfig:
        return cls.from_dict(json.loads(s))


#################################################################################
#                                  Presets                                      #
#################################################################################


def official() -> ModelConfig:
    """The released architecture: VAE 256-d, 8+8 Triflow blocks, latents 64/16/64, T 64; DiT 512 × 12."""
    return ModelConfig(
        name="official",
        vae=VAEConfig(
            enc_depth=8,
            dec_depth=8,
            dim=256,
            latent_dim=64,
            latent_dim_x1=16,
            T=64,
            num_traj=512,
            n_layers=2,
            heads=8,
            dim_head=64,
            mask_padding=False,
            neighbour_mode="dense",
            fps_random_start=True,
        ),
        dit=DiTConfig(width=512, layers=12, heads=8, input_channels=144, output_channels=144, dit_layers=1),
        sampler=SamplerConfig(method="midpoint", steps=64, guidance_scale=1.0),
        num_hops=4,
        alpha_hops=0.5,
        min_tokens=512,
        tokens_per_vertex=8,
        max_tokens=None,
        normalisation="inference",
        image_size=256,
        framing="official",
        video_encoder="wan",
    )


def small() -> ModelConfig:
    """The CPU default: padding-neutral, sparse neighbour attention, 3-step Euler sampling.

    Sized for a CFG sample of a 5k-vertex mesh at T = 64 in well under 3 s on 2 cores and for
    bundled weights of ≤ 30 MB (bench/bench_model.py prints the parameter count and latency).
    """
    return ModelConfig(
        name="small",
        vae=VAEConfig(
            enc_depth=3,
            dec_depth=3,
            dim=96,
            latent_dim=32,
            latent_dim_x1=8,
            T=64,
            num_traj=256,
            n_layers=1,
            heads=4,
            dim_head=24,
            mask_padding=True,
            neighbour_mode="sparse",
            neighbour_chunk=2048,
            fps_random_start=False,
            traj_freqs=0,
        ),
        dit=DiTConfig(
            width=192,
            layers=6,
            heads=6,
            input_channels=72,
            output_channels=72,
            dit_layers=1,
            video_dim=256,
            video_init_scale=1.0,  # the cross-attention is read only with this init (model card, session 9)
        ),
        # 4 grid points (3 Euler steps), guidance 1, start noise 0.25: the best of a sweep on the 32
        # validation clips (model card, session 9)
        sampler=SamplerConfig(method="euler", steps=4, guidance_scale=1.0, noise_scale=0.25),
        num_hops=3,
        alpha_hops=0.5,
        min_tokens=256,
        tokens_per_vertex=8,
        max_tokens=256,
        normalisation="training",
        image_size=128,
        framing="union_box",
        video_encoder="silhouette",
        dit_autocast_bf16=True,
    )


def base() -> ModelConfig:
    """The GPU-trained preset (issue 5): ``small``'s design and inputs, about 1.8× its parameters.

    Same token rule, frames, framing, silhouette encoder and sampler as :func:`small`, so the two are
    trained by the same entry point (``rdmesh train … --preset base --device cuda``, tools/train_gpu.sh)
    and served by the same pipeline. Wider and deeper where small is short: the VAE (0.129 reconstruction
    EucD on the held-out split, model/weights/README.md) gets dim 128, 4+4 blocks and 48/12/48 latents,
    the DiT width 256 over 6 layers. 17.9 M parameters, 35.7 MB in fp16 (small: 10.2 M, 20.4 MB).
    """
    s = small()
    vae = dataclasses.replace(s.vae, dim=128, enc_depth=4, dec_depth=4, latent_dim=48, latent_dim_x1=12,
                              heads=4, dim_head=32)
    dit = dataclasses.replace(s.dit, width=256, layers=6, heads=8, input_channels=vae.latent_channels,
                              output_channels=vae.latent_channels)
    return dataclasses.replace(s, name="base", vae=vae, dit=dit)


def fixture() -> ModelConfig:
    """The tiny configuration of the official parity fixtures (tests/fixtures/official/configs.json)."""
    return ModelConfig(
        name="fixture",
        vae=VAEConfig(
            enc_depth=2,
            dec_depth=2,
            dim=32,
            latent_dim=8,
            latent_dim_x1=4,
            T=8,
            num_traj=64,
            n_layers=1,
            heads=2,
            dim_head=16,
        ),
        dit=DiTConfig(width=32, layers=2, heads=2, input_channels=20, output_channels=20, dit_layers=1),
        sampler=SamplerConfig(method="midpoint", steps=4, guidance_scale=1.5),
        num_hops=4,
        alpha_hops=0.5,
        min_tokens=64,
        max_tokens=64,
    )


PRESETS = {"official": official, "small": small, "base": base, "fixture": fixture}


def preset(name: str) -> ModelConfig:
    """A named preset: ``official``, ``small``, ``base`` or ``fixture``."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}") from None


#################################################################################
#                       Official training_config.json                           #
#################################################################################

_VAE_OFFICIAL_KEYS = (
    "enc_depth",
    "dec_depth",
    "dim",
    "latent_dim",
    "latent_dim_x1",
    "T",
    "num_traj",
    "n_layers",
)
_DIT_OFFICIAL_KEYS = ("width", "layers", "heads", "input_channels", "output_channels", "dit_layers")


def from_official_training_config(cfg: dict[str, Any], num_t: int = -1) -> ModelConfig:
    """Map an official ``training_config.json`` (official-format.md §1.2) onto the ``official`` preset.

    ``heads``/``dim_head`` are not stored officially and keep the constructor defaults 8 / 64 unless the
    json has them; ``num_t >= 0`` replaces T as the inference script's ``--num_t`` does.
    """
    base = official()
    vae_cfg = dict(cfg["vae_config"])
    if "output_dim" in vae_cfg and int(vae_cfg["output_dim"]) != 3 * int(vae_cfg.get("T", base.vae.T)):
        raise ValueError(f"vae_config output_dim {vae_cfg['output_dim']} != 3·T ({vae_cfg.get('T')})")
    vae_kw = {k: int(vae_cfg[k]) for k in _VAE_OFFICIAL_KEYS if k in vae_cfg}
    vae_kw.update({k: int(vae_cfg[k]) for k in ("heads", "dim_head") if k in vae_cfg})
    if num_t >= 0:
        vae_kw["T"] = num_t
    rf_cfg = dict(cfg["rf_config"])
    dit_kw = {k: int(rf_cfg[k]) for k in _DIT_OFFICIAL_KEYS if k in rf_cfg}
    vae = dataclasses.replace(base.vae, **vae_kw)
    dit = dataclasses.replace(base.dit, **dit_kw)
    if dit.input_channels != vae.latent_channels or dit.output_channels != vae.latent_channels:
        raise ValueError(
            f"DiT channels {dit.input_channels}/{dit.output_channels} != "
            f"VAE latent width {vae.latent_channels}"
        )
    return dataclasses.replace(base, vae=vae, dit=dit)
