"""The ``official`` preset's video encoder: features of block 10 of Wan2.2-TI2V-5B (official-format.md §8).

Built on diffusers' :class:`WanTransformer3DModel` and :class:`AutoencoderKLWan`; diffusers is an
optional extra (``pip install .[wan]``) and is imported only inside the functions that need it, so
importing this module costs nothing and the API never loads it.

What the release does, and this module reproduces:

1. Frames (§8.1): the first ``num_t`` frames, each centre-cropped to a square of side min(w, h)
   (torchvision's rounded offsets), resized to 256² with PIL LANCZOS, mapped to [-1, 1]; the first
   frame is prepended once more → ``num_t + 1`` frames, (3, F, S, S).
2. Latents (§8.2): the Wan2.2 VAE encodes the **whole clip in one pass** (not stock Wan's causal
   chunks): every causal convolution zero-pads the past, and every temporal down-sampling
   convolution sees two zero frames before the clip, so its first output is ``conv(0, 0, f0)``.
   ``mu`` (first 48 of 96 channels) is normalised per channel, ``(mu − mean_c) / std_c``:
   (B, 48, F', S/16, S/16) with F' = (F − 1)/4 + 1.
3. Features (§8.3): patch-embedded tokens (B, F'·(S/32)², 3072) in (frame, row, col) order, the
   timestep 1 (Wan's 0–1000 scale) for every token, the null text context (one bf16 token of 4096,
   zero-padded to 512 tokens) and the hidden state after block index ``block`` (default 10, the
   release's ``layer_10``); the forward stops there (a hook raises after that block, later blocks
   never run). The output goes through float16 and back to float32, as the release stores it.

For T = 64 frames at 256²: 65 frames → latent (1, 48, 17, 16, 16) → 1,088 tokens × 3,072.

Shapes: B batch, F frames, S side, C = 48 latent channels, L tokens, D = 3072 transformer width.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

#: The null text context of the release (a copy of the parity fixture; (1, 4096) bfloat16).
CONTEXT_NULL = Path(__file__).resolve().parent / "wan_context_null.safetensors"
#: ``layer_10`` of the release = the output of block index 10 (the 11th of 30).
DEFAULT_BLOCK = 10
TEXT_LEN = 512  # Wan's text_len: the context is zero-padded to this many tokens
TIMESTEP = 1  # on Wan's 0–1000 scale: almost clean

#: diffusers ``WanTransformer3DModel`` arguments of Wan2.2-TI2V-5B (the class defaults are Wan 2.1 14B).
TI2V_5B_TRANSFORMER: dict[str, Any] = {
    "patch_size": [1, 2, 2],
    "num_attention_heads": 24,
    "attention_head_dim": 128,
    "in_channels": 48,
    "out_channels": 48,
    "text_dim": 4096,
    "freq_dim": 256,
    "ffn_dim": 14336,
    "num_layers": 30,
    "cross_attn_norm": True,
    "qk_norm": "rms_norm_across_heads",
    "eps": 1e-6,
    "image_dim": None,
    "added_kv_proj_dim": None,
    "rope_max_seq_len": 1024,
    "pos_embed_seq_len": None,
}
#: diffusers ``AutoencoderKLWan`` architecture of the Wan2.2 VAE (z 48, base 160, stride 4×16×16, 2×2
#: patchify). The 48 latent means/stds are data of the checkpoint: read from its config (checked: 48 each).
TI2V_5B_VAE: dict[str, Any] = {
    "base_dim": 160,
    "decoder_base_dim": 256,
    "z_dim": 48,
    "dim_mult": [1, 2, 4, 4],
    "num_res_blocks": 2,
    "attn_scales": [],
    "temperal_downsample": [False, True, True],
    "dropout": 0.0,
    "is_residual": True,
    "in_channels": 12,
    "out_channels": 12,
    "patch_size": 2,
    "scale_factor_temporal": 4,
    "scale_factor_spatial": 16,
}


class WanUnavailable(RuntimeError):
    """diffusers is not installed, or the Wan directory is missing or does not hold TI2V-5B."""


def _diffusers() -> Any:
    try:
        import diffusers
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise WanUnavailable("the official preset needs the optional extra: pip install '.[wan]'") from exc
    return diffusers


#################################################################################
#                              Frame preprocessing                              #
#################################################################################


def center_crop_box(height: int, width: int) -> tuple[int, int, int]:
    """(top, left, side) of the square centre crop, with torchvision's offsets ``int(round(d / 2))``.

    Python's ``round`` rounds half to even, so an odd difference of 1 gives offset 0 and 3 gives 2.
    """
    side = min(height, width)
    return int(round((height - side) / 2.0)), int(round((width - side) / 2.0)), side


def preprocess_frames(frames: np.ndarray, num_frames: int = 64, size: int = 256) -> torch.Tensor:
    """RGB frames (F, H, W, 3) uint8 → the release's clip (3, num_frames + 1, size, size) in [-1, 1].

    The first ``num_frames`` frames, square centre crop, PIL LANCZOS resize, ``(x/255 − 0.5)/0.5``,
    and the first frame prepended once more. Fewer frames than ``num_frames`` raise ValueError.
    """
    from PIL import Image

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 (F, H, W, 3), got {frames.dtype} {frames.shape}")
    if frames.shape[0] < num_frames:
        raise ValueError(f"the clip has {frames.shape[0]} frames; {num_frames} are needed")
    top, left, side = center_crop_box(frames.shape[1], frames.shape[2])
    out = np.empty((num_frames, size, size, 3), dtype=np.float32)
    for i in range(num_frames):
        crop = Image.fromarray(frames[i, top : top + side, left : left + side])
        out[i] = np.asarray(crop.resize((size, size), Image.Resampling.LANCZOS), dtype=np.float32)
    clip = torch.from_numpy((out / 255.0 - 0.5) / 0.5).permute(3, 0, 1, 2)  # (3, F, S, S)
    return torch.cat([clip[:, :1], clip], dim=1).contiguous()


def token_count(num_frames: int, size: int = 256) -> int:
    """Tokens of a clip of ``num_frames`` (before the duplicated first frame) at ``size``²: 1,088 for 64 at 256."""
    return (num_frames // 4 + 1) * (size // 32) ** 2


#################################################################################
#                         The release's whole-clip VAE encode                   #
#################################################################################


def _temporal_downsamplers(vae: torch.nn.Module) -> list[torch.nn.Module]:
    return [m for m in vae.encoder.modules() if getattr(m, "mode", None) == "downsample3d"]


@contextmanager
def _zero_padded_time_conv(vae: torch.nn.Module) -> Iterator[None]:
    """During a cache-free encoder pass, run each temporal down-sampling conv on [0, 0, x].

    Without a feature cache diffusers' ``WanResample`` does only its spatial part; this hook adds the
    time convolution (kernel 3, stride 2) over the clip with two zero frames in front, as the release.
    """

    def hook(module: torch.nn.Module, _args: Any, _kwargs: dict[str, Any], out: torch.Tensor) -> torch.Tensor:
        b, c, _, h, w = out.shape
        return module.time_conv(torch.cat([out.new_zeros(b, c, 2, h, w), out], dim=2))

    handles = [m.register_forward_hook(hook, with_kwargs=True) for m in _temporal_downsamplers(vae)]
    try:
        yield
    finally:
        for h in handles:
            h.remove()


def encode_latents(vae: torch.nn.Module, video: torch.Tensor) -> torch.Tensor:
    """video (B, 3, F, S, S) in [-1, 1], F = 4k + 1 → normalised latent mean (B, 48, k + 1, S/16, S/16).

    The release's variant (whole clip in one pass, zero-padded temporal down-sampling), not
    ``vae.encode``'s chunked causal encode.
    """
    from diffusers.models.autoencoders.autoencoder_kl_wan import patchify

    if video.ndim != 5 or (video.shape[2] - 1) % 4:
        raise ValueError(f"video must be (B, 3, 4k+1, S, S), got {tuple(video.shape)}")
    cfg = vae.config
    x = patchify(video, patch_size=cfg.patch_size) if cfg.patch_size else video
    with _zero_padded_time_conv(vae):
        h = vae.encoder(x)  # no feature cache: every causal conv zero-pads the past
    mu = vae.quant_conv(h)[:, : cfg.z_dim]
    mean = torch.tensor(cfg.latents_mean, dtype=mu.dtype, device=mu.device).view(1, -1, 1, 1, 1)
    std = torch.tensor(cfg.latents_std, dtype=mu.dtype, device=mu.device).view(1, -1, 1, 1, 1)
    return (mu - mean) / std


#################################################################################
#                      Transformer features, stopped at a block                 #
#################################################################################


class _Stop(Exception):
    """Raised by the capture hook after the configured block: nothing later runs."""


def block_features(
    transformer: torch.nn.Module, latents: torch.Tensor, context: torch.Tensor, block: int = DEFAULT_BLOCK
) -> torch.Tensor:
    """Hidden state after ``transformer.blocks[block]``: latents (B, C, F', H', W') → (B, F'·H'/2·W'/2, D).

    ``context`` (B, TEXT_LEN, text_dim); the timestep is ``TIMESTEP`` for every sample (and token).
    """
    blocks = transformer.blocks
    if not 0 <= block < len(blocks):
        raise ValueError(f"block {block} outside the transformer's {len(blocks)} blocks")
    captured: list[torch.Tensor] = []

    def hook(_module: torch.nn.Module, _args: Any, out: torch.Tensor) -> None:
        captured.append(out)
        raise _Stop

    handle = blocks[block].register_forward_hook(hook)
    t = torch.full((latents.shape[0],), TIMESTEP, dtype=torch.long, device=latents.device)
    try:
        transformer(hidden_states=latents, timestep=t, encoder_hidden_states=context, return_dict=False)
    except _Stop:
        pass
    finally:
        handle.remove()
    if not captured:
        raise RuntimeError(f"block {block} never ran")
    return captured[0]


def load_context_null(path: str | Path = CONTEXT_NULL) -> torch.Tensor:
    """The release's null text context: (1, 4096) bfloat16."""
    from safetensors.torch import load_file

    ctx = load_file(str(path))["context_null"]
    if ctx.ndim != 2:
        raise ValueError(f"{path}: context_null must be (tokens, dim), got {tuple(ctx.shape)}")
    return ctx


def pad_context(ctx: torch.Tensor, text_len: int = TEXT_LEN) -> torch.Tensor:
    """(n, dim) → (1, text_len, dim), zero-padded as Wan's text embedding input."""
    out = ctx.new_zeros(1, text_len, ctx.shape[1])
    out[0, : ctx.shape[0]] = ctx
    return out


#################################################################################
#                                 The encoder                                   #
#################################################################################


@dataclass
class WanModels:
    """The two diffusers models of a Wan directory, loaded (eval, no grad)."""

    transformer: torch.nn.Module
    vae: torch.nn.Module


def _subfolder(directory: Path, name: str) -> Path:
    sub = directory / name
    if not (sub / "config.json").is_file():
        raise WanUnavailable(
            f"{directory}: no {name}/config.json. Point the setting at the diffusers-format "
            "Wan2.2-TI2V-5B folder (Wan-AI/Wan2.2-TI2V-5B-Diffusers: transformer/ and vae/), downloaded beforehand"
        )
    return sub


def _check_config(path: Path, expected: dict[str, Any], what: str) -> dict[str, Any]:
    """The folder's config must agree with the explicit one on every architecture key."""
    stored = json.loads((path / "config.json").read_text())
    wrong = {k: (stored.get(k), v) for k, v in expected.items() if k in stored and _norm(stored[k]) != _norm(v)}
    if wrong:
        raise WanUnavailable(f"{path}: the {what} is not the expected one (stored, expected): {wrong}")
    return stored


def _norm(v: Any) -> Any:
    return list(v) if isinstance(v, tuple | list) else v


def load_wan(
    directory: str | Path,
    *,
    device: str | torch.device = "cpu",
    dtype: torch.dtype | None = None,
    transformer_config: dict[str, Any] | None = None,
    vae_config: dict[str, Any] | None = None,
) -> WanModels:
    """Load ``transformer/`` and ``vae/`` of a local diffusers-format Wan directory, offline.

    The architecture is given explicitly (default: Wan2.2-TI2V-5B) and checked against the folder's
    configs; nothing is downloaded (``HF_HUB_OFFLINE=1``, ``local_files_only``). The transformer is
    loaded in ``dtype`` (default bfloat16 on CUDA, float32 elsewhere; diffusers keeps its time
    embedding and modulation in float32), the VAE in float32.
    """
    os.environ["HF_HUB_OFFLINE"] = "1"
    diffusers = _diffusers()
    directory = Path(directory)
    if not directory.is_dir():
        raise WanUnavailable(f"Wan directory {directory} does not exist")
    t_cfg = dict(TI2V_5B_TRANSFORMER if transformer_config is None else transformer_config)
    v_cfg = dict(TI2V_5B_VAE if vae_config is None else vae_config)
    t_dir, v_dir = _subfolder(directory, "transformer"), _subfolder(directory, "vae")
    _check_config(t_dir, t_cfg, "transformer")
    stored_vae = _check_config(v_dir, v_cfg, "VAE")
    for key in ("latents_mean", "latents_std"):
        if len(stored_vae.get(key) or []) != v_cfg["z_dim"]:
            raise WanUnavailable(f"{v_dir}: {key} must have {v_cfg['z_dim']} values")
    device = torch.device(device)
    if dtype is None:
        dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    transformer = diffusers.WanTransformer3DModel.from_pretrained(
        str(t_dir), torch_dtype=dtype, local_files_only=True, **t_cfg
    )
    vae = diffusers.AutoencoderKLWan.from_pretrained(
        str(v_dir), torch_dtype=torch.float32, local_files_only=True, **v_cfg
    )
    transformer = transformer.to(device).eval().requires_grad_(False)
    vae = vae.to(device).eval().requires_grad_(False)
    return WanModels(transformer=transformer, vae=vae)


class WanVideoEncoder:
    """RGB frames → Wan block features, the ``official`` preset's video tokens (B, L, D) float32.

    ``num_frames`` is the model's T (the clip gets T + 1 frames); ``block`` the transformer block
    whose output is taken (10 = the release's ``layer_10``).
    """

    def __init__(
        self,
        models: WanModels,
        *,
        num_frames: int = 64,
        size: int = 256,
        block: int = DEFAULT_BLOCK,
        context: torch.Tensor | None = None,
    ) -> None:
        self.models = models
        self.num_frames = num_frames
        self.size = size
        if not 0 <= block < len(models.transformer.blocks):
            raise WanUnavailable(f"block {block} outside the Wan transformer's {len(models.transformer.blocks)} blocks")
        self.block = block
        ctx = load_context_null() if context is None else context
        p = models.transformer.patch_embedding.weight  # bf16 on the GPU (diffusers keeps a few modules fp32)
        self.context = pad_context(ctx).to(device=p.device, dtype=p.dtype)  # (1, TEXT_LEN, text_dim)

    @property
    def device(self) -> torch.device:
        return self.models.transformer.patch_embedding.weight.device

    @property
    def width(self) -> int:
        """D: feature width (3072 for TI2V-5B)."""
        cfg = self.models.transformer.config
        return int(cfg.num_attention_heads * cfg.attention_head_dim)

    @torch.no_grad()
    def encode_clip(self, clip: torch.Tensor) -> torch.Tensor:
        """clip (B, 3, T + 1, S, S) in [-1, 1] → features (B, L, D) float32 (float16 round trip)."""
        latents = encode_latents(self.models.vae, clip.to(self.device, torch.float32))
        latents = latents.to(self.models.transformer.patch_embedding.weight.dtype)
        ctx = self.context.expand(latents.shape[0], -1, -1)
        feats = block_features(self.models.transformer, latents, ctx, self.block)
        return feats.float().cpu().to(torch.float16).float()

    def __call__(self, frames: np.ndarray) -> torch.Tensor:
        """frames (F ≥ T, H, W, 3) uint8 RGB → (1, L, D) float32 on the CPU."""
        clip = preprocess_frames(frames, self.num_frames, self.size)[None]
        return self.encode_clip(clip)
