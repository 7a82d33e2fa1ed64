"""R-DMesh rectified-flow DiT: latent tokens cross-attend to video tokens, AdaLN-Zero-style blocks.

Parameter names equal the official state dict (official-format.md §4), so released checkpoints load
strictly. Quirks reproduced: the fused qkv / kv projections are split per head ([q|k|v] inside each
head's slice), the residual stream is re-normalised (``ln_x_pre``) at the start of every block, the
time embedding takes the raw t in [0, 1], and the AdaLN modulation is not zero-initialised.

Shapes: B batch, K latent tokens, C latent channels, W width, L video tokens, V video channels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from model.config import DiTConfig, ModelConfig

#################################################################################
#                     Embedding layers for timesteps and video                  #
#################################################################################


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of t used as given (no ×1000). t: (B,) -> (B, dim) = [cos | sin]."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t[:, None].float() * freqs[None]  # (B, half)
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


class MLP(nn.Module):
    """Linear -> exact GELU -> Linear, hidden width 4W."""

    def __init__(self, width: int, hidden: int | None = None):
        super().__init__()
        self.c_fc = nn.Linear(width, hidden or 4 * width)
        self.c_proj = nn.Linear(hidden or 4 * width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., W) -> (..., W)."""
        return self.c_proj(F.gelu(self.c_fc(x)))


#################################################################################
#                                 Attention                                     #
#################################################################################


class SelfAttention(nn.Module):
    """Multi-head self-attention with one fused projection split per head into [q | k | v]."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.c_qkv = nn.Linear(width, 3 * width)
        self.c_proj = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, K, W) -> (B, K, W)."""
        b, n, w = x.shape
        qkv = self.c_qkv(x).view(b, n, self.heads, -1).transpose(1, 2)  # (B, H, K, 3·W/H)
        q, k, v = qkv.split(w // self.heads, dim=-1)  # (B, H, K, W/H) each
        o = F.scaled_dot_product_attention(q, k, v)
        return self.c_proj(o.transpose(1, 2).reshape(b, n, w))


class VideoCrossAttention(nn.Module):
    """Multi-head cross-attention from latent tokens to video tokens; kv fused and split per head."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.c_q = nn.Linear(width, width)
        self.c_kv = nn.Linear(width, 2 * width)
        self.c_proj = nn.Linear(width, width)

    def project_context(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ctx: (B, L, W) -> k, v: (B, H, L, W/H) each (cacheable across sampler steps)."""
        b, n, w = ctx.shape
        kv = self.c_kv(ctx).view(b, n, self.heads, -1).transpose(1, 2)  # (B, H, L, 2·W/H)
        k, v = kv.split(w // self.heads, dim=-1)
        return k, v

    def forward(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """x: (B, K, W), kv from :meth:`project_context` -> (B, K, W)."""
        b, n, w = x.shape
        q = self.c_q(x).view(b, n, self.heads, -1).transpose(1, 2)  # (B, H, K, W/H)
        o = F.scaled_dot_product_attention(q, kv[0], kv[1])
        return self.c_proj(o.transpose(1, 2).reshape(b, n, w))


#################################################################################
#                                 Core DiT block                                #
#################################################################################


class AdaLNModulation(nn.Module):
    """SiLU -> Linear(W -> 6W): shift/scale/gate for attention and MLP; owns an affine-free LN (eps 1e-6)."""

    def __init__(self, width: int):
        super().__init__()
        self.linear = nn.Linear(width, 6 * width)
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)

    def forward(self, c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """c: (B, W) -> six (B, 1, W): shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp."""
        return self.linear(F.silu(c))[:, None].chunk(6, dim=-1)


class DiTBlock(nn.Module):
    """Video cross-attention, then AdaLN-modulated self-attention and MLP, each gated."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.ln_x_pre = nn.LayerNorm(width)
        self.attn_vid = VideoCrossAttention(width, heads)
        self.adaln_x = AdaLNModulation(width)
        self.attn = SelfAttention(width, heads)
        self.ln_x = nn.LayerNorm(width)
        self.mlp = MLP(width)

    def forward(
        self, h: torch.Tensor, c: torch.Tensor, vid_kv: tuple[torch.Tensor, torch.Tensor]
    ) -> torch.Tensor:
        """h: (B, K, W), c: (B, W) conditioning, vid_kv: this block's video keys/values -> (B, K, W)."""
        h = self.ln_x_pre(h)  # the residual stream itself is re-normalised, as released
        h = h + self.attn_vid(h, vid_kv)
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = self.adaln_x(c)
        h = h + gate_msa * self.attn(self.adaln_x.norm(h) * (1 + scale_msa) + shift_msa)
        h = h + gate_mlp * self.mlp(self.ln_x(h) * (1 + scale_mlp) + shift_mlp)
        return h


class Backbone(nn.Module):
    """The stack of DiT blocks (``backbone.resblocks.i`` in the release)."""

    def __init__(self, width: int, layers: int, heads: int):
        super().__init__()
        self.resblocks = nn.ModuleList([DiTBlock(width, heads) for _ in range(layers)])


@dataclass
class VideoContext:
    """Per-block video keys/values, computed once per clip and reused by every sampler step."""

    kv: list[tuple[torch.Tensor, torch.Tensor]]  # per block: (B, H, L, W/H) keys and values

    @staticmethod
    def cat(parts: list[VideoContext]) -> VideoContext:
        """Concatenate contexts on the batch axis (e.g. conditional then null for CFG)."""
        return VideoContext(
            [
                (torch.cat([p.kv[i][0] for p in parts]), torch.cat([p.kv[i][1] for p in parts]))
                for i in range(len(parts[0].kv))
            ]
        )


#################################################################################
#                                 The DiT                                       #
#################################################################################


class RDMeshDiT(nn.Module):
    """Rectified-flow transformer over latent tokens conditioned on flow time and video tokens."""

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.time_embed = MLP(w)
        self.input_proj = nn.Linear(cfg.input_channels, w)
        self.ln_pre = nn.LayerNorm(w)
        self.ln_post = nn.LayerNorm(w)
        self.ln_pre_vid = nn.LayerNorm(w)
        self.dit_proj = nn.Linear(cfg.video_channels, w)
        self.output_proj = nn.Linear(w, cfg.output_channels)
        self.backbone = Backbone(w, cfg.layers, cfg.heads)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """The release's init: N(0, (init_scale/√W)²) for the time MLP and every attention / MLP layer of
        the blocks, zero biases; ``output_proj`` zero so the first prediction is 0; the AdaLN linear
        and the input / video projections keep PyTorch's default init (the release does not zero them).
        ``video_init_scale``, when set, replaces ``init_scale`` for the video cross-attention's three
        linears (the cross-attention has no gate: at 0.25 it stayed near zero in CPU-length training)."""
        std = self.cfg.init_scale * math.sqrt(1.0 / self.cfg.width)
        vs = self.cfg.init_scale if self.cfg.video_init_scale is None else self.cfg.video_init_scale
        std_vid = vs * math.sqrt(1.0 / self.cfg.width)
        linears = [(self.time_embed.c_fc, std), (self.time_embed.c_proj, std)]
        for blk in self.backbone.resblocks:
            linears += [(blk.attn_vid.c_q, std_vid), (blk.attn_vid.c_kv, std_vid), (blk.attn_vid.c_proj, std_vid)]
            linears += [(blk.attn.c_qkv, std), (blk.attn.c_proj, std), (blk.mlp.c_fc, std), (blk.mlp.c_proj, std)]
        for lin, s in linears:
            nn.init.normal_(lin.weight, std=s)
            nn.init.zeros_(lin.bias)
        nn.init.zeros_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def video_context(self, vid_embed: torch.Tensor) -> VideoContext:
        """vid_embed: (B, L, V) -> per-block keys/values of ``ln_pre_vid(dit_proj(vid_embed))``."""
        v = self.ln_pre_vid(self.dit_proj(vid_embed))  # (B, L, W)
        return VideoContext([blk.attn_vid.project_context(v) for blk in self.backbone.resblocks])

    def forward(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        vid_embed: torch.Tensor | None = None,
        context: VideoContext | None = None,
    ) -> torch.Tensor:
        """x: (B, K, C_in), t: (B,) flow time in [0, 1], vid_embed: (B, L, V) -> velocity (B, K, C_out).

        Pass ``context`` (from :meth:`video_context`) instead of ``vid_embed`` to reuse it across calls.
        """
        if context is None:
            if vid_embed is None:
                raise ValueError("RDMeshDiT needs vid_embed or a precomputed context")
            context = self.video_context(vid_embed)
        c = self.time_embed(timestep_embedding(t, self.cfg.width))  # (B, W)
        h = self.ln_pre(self.input_proj(x))  # (B, K, W)
        for blk, kv in zip(self.backbone.resblocks, context.kv, strict=True):
            h = blk(h, c, kv)
        return self.output_proj(self.ln_post(h))  # (B, K, C_out)


#################################################################################
#                                  Presets                                      #
#################################################################################


def dit_from_config(cfg: ModelConfig | DiTConfig) -> RDMeshDiT:
    """Build the DiT of a model config (or a bare DiT config)."""
    return RDMeshDiT(cfg.dit if isinstance(cfg, ModelConfig) else cfg)


def RDMeshDiT_official() -> RDMeshDiT:  # noqa: N802 - preset constructor, DiT style
    """The released ``40m`` DiT: width 512, 12 layers, 8 heads, 144 channels (73.2 M parameters)."""
    from model.config import official

    return RDMeshDiT(official().dit)


def RDMeshDiT_small() -> RDMeshDiT:  # noqa: N802
    """The CPU default DiT."""
    from model.config import small

    return RDMeshDiT(small().dit)
