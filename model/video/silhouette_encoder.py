"""The built-in silhouette video encoder of the ``small`` preset: a spatio-temporal patch transformer.

Framed silhouettes (DESIGN.md §3) are area-averaged down by ``pool``, cut into tubelets of
``tubelet`` frames × ``patch``² pixels, embedded linearly with factorised (time + space) learned
positions, mixed by a few pre-norm transformer blocks over all tubelets, and projected to the
DiT's video width. It is trained together with the DiT (issue 5); the DiT's null condition for
classifier-free guidance is the all-zero token set, applied after this encoder.

With ``frame_tokens`` the encoder also makes one token per frame from a descriptor of that frame's
pooled mask: its row and column profiles (the mask's marginals), area, centroid, second moments and
box, and the centroid / size relative to frame 0. Tubelets blur time over 4 frames and a patch
embedding must learn to find a centroid; the descriptor hands the subject's travel and coarse
articulation to the transformer at full frame rate (measured for issue 5: the patch-only encoder
trained with the DiT left the flow loss with and without the video equal within 0.007).

With ``cond_image`` the encoder is also given the condition mesh's own framed silhouette
(:func:`condition_silhouette`, the same camera and framing rule as the video). Its patches are embedded
and added to the tubelet tokens of the same spatial slot at every time slot, and its descriptor to every
frame token, so each token holds what the video shows there and what the mesh, as posed, would show:
the pose rectification (the jump offset) is the difference between the two. Both embeddings start at
zero, so a trained encoder warm-starts exactly.

Shapes: B batch, T frames, S silhouette side, s = S / pool, Lt = T / tubelet time slots,
Ls = (s / patch)² spatial slots, L = Lt·Ls patch tokens (+ T frame tokens), W width, V output
(video) width, D = 2s + 14 descriptor features per frame.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from model.config import ModelConfig

#################################################################################
#                                   Config                                      #
#################################################################################


@dataclass(frozen=True)
class SilhouetteEncoderConfig:
    """Dimensions of :class:`SilhouetteEncoder` (stored as JSON beside the weights)."""

    frames: int = 64  # T
    image_size: int = 128  # S
    pool: int = 2  # area-average factor before patching
    patch: int = 16  # spatial patch side on the pooled image
    tubelet: int = 4  # frames per token
    width: int = 256
    depth: int = 2
    heads: int = 4
    out_dim: int = 256  # V: the DiT's ``video_dim``
    frame_tokens: bool = False  # one extra token per frame from the frame's mask descriptor
    cond_image: bool = False  # the condition mesh's own framed silhouette is an input too (render and compare)

    def __post_init__(self) -> None:
        if self.image_size % self.pool or (self.image_size // self.pool) % self.patch:
            raise ValueError("image_size must be divisible by pool · patch")
        if self.frames % self.tubelet:
            raise ValueError("frames must be divisible by tubelet")
        if self.width % self.heads:
            raise ValueError("width must be divisible by heads")

    @property
    def pooled_size(self) -> int:
        """s: side of the pooled silhouettes."""
        return self.image_size // self.pool

    @property
    def time_slots(self) -> int:
        """Lt = T / tubelet."""
        return self.frames // self.tubelet

    @property
    def space_slots(self) -> int:
        """Ls = (s / patch)²."""
        return (self.pooled_size // self.patch) ** 2

    @property
    def num_patch_tokens(self) -> int:
        """Lt · Ls tubelet tokens."""
        return self.time_slots * self.space_slots

    @property
    def num_tokens(self) -> int:
        """L: the tubelet tokens, plus T frame tokens with ``frame_tokens``."""
        return self.num_patch_tokens + (self.frames if self.frame_tokens else 0)

    @property
    def descriptor_dim(self) -> int:
        """D: row and column profiles (2s) and 14 scalar features per frame."""
        return 2 * self.pooled_size + 14

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, s: str) -> SilhouetteEncoderConfig:
        return cls(**json.loads(s))


def silhouette_encoder_config(cfg: ModelConfig, **overrides) -> SilhouetteEncoderConfig:
    """The encoder config matching a model preset (T, S and the DiT's video width)."""
    base = SilhouetteEncoderConfig(
        frames=cfg.T, image_size=cfg.image_size, out_dim=cfg.dit.video_dim, frame_tokens=True
    )
    return dataclasses.replace(base, **overrides)


#################################################################################
#                              Frame descriptors                                #
#################################################################################


def frame_descriptors(pooled: torch.Tensor) -> torch.Tensor:
    """pooled: (B, T, s, s) masks in [0, 1] -> (B, T, 2s + 14) per-frame descriptors.

    Features (image coordinates in [-1, 1], y down): column profile (s) and row profile (s) as
    fractions of the side; sqrt of the area fraction; centroid (2); the square roots of the second
    central moments xx, yy and their correlation (3); the box of pixels above 0.5 (4); centroid and
    sqrt-area minus frame 0's (3). An empty frame gives zeros for its centroid, moments and box.
    """
    b, t, h, w = pooled.shape
    p = pooled.float()
    ys = torch.linspace(-1, 1, h, device=p.device)
    xs = torch.linspace(-1, 1, w, device=p.device)
    col = p.mean(dim=2)  # (B, T, s): profile over x
    row = p.mean(dim=3)  # (B, T, s): profile over y
    mass = p.sum(dim=(2, 3))  # (B, T)
    safe = mass.clamp_min(1e-6)
    cx = (col * w * xs).sum(-1) / safe
    cy = (row * h * ys).sum(-1) / safe
    sxx = ((col * w * (xs - cx[..., None]) ** 2).sum(-1) / safe).clamp_min(0)
    syy = ((row * h * (ys - cy[..., None]) ** 2).sum(-1) / safe).clamp_min(0)
    xy = (p * (xs[None, None, None, :] - cx[..., None, None]) * (ys[None, None, :, None] - cy[..., None, None]))
    sxy = xy.sum(dim=(2, 3)) / safe
    corr = sxy / (sxx.sqrt() * syy.sqrt()).clamp_min(1e-6)
    on = p > 0.5
    any_x, any_y = on.any(dim=2), on.any(dim=3)  # (B, T, s) columns / rows holding the subject

    def extent(anyv: torch.Tensor, coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        big = torch.full_like(coords, 2.0)
        lo = torch.where(anyv, coords, big).amin(-1)
        hi = torch.where(anyv, coords, -big).amax(-1)
        present = anyv.any(-1)
        return torch.where(present, lo, 0.0), torch.where(present, hi, 0.0)

    x0, x1 = extent(any_x, xs)
    y0, y1 = extent(any_y, ys)
    area = (mass / (h * w)).sqrt()
    present = (mass > 1e-6).float()
    cx, cy, corr = cx * present, cy * present, corr * present
    sxx, syy = sxx.sqrt() * present, syy.sqrt() * present
    scalars = torch.stack(
        [area, cx, cy, sxx, syy, corr, x0, x1, y0, y1,
         cx - cx[:, :1], cy - cy[:, :1], area - area[:, :1], present],
        dim=-1,
    )  # (B, T, 14)
    return torch.cat([col, row, scalars], dim=-1)


#################################################################################
#                                   Blocks                                      #
#################################################################################


class EncoderBlock(nn.Module):
    """Pre-norm transformer block: multi-head self-attention and a GELU MLP, both residual."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, 4 * width)
        self.fc2 = nn.Linear(4 * width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, L, W) -> (B, L, W)."""
        b, n, w = x.shape
        qkv = self.qkv(self.norm1(x)).view(b, n, 3, self.heads, w // self.heads)  # (B, L, 3, H, W/H)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # (B, H, L, W/H) each
        o = F.scaled_dot_product_attention(q, k, v)  # (B, H, L, W/H)
        x = x + self.proj(o.transpose(1, 2).reshape(b, n, w))
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x))))


#################################################################################
#                                  Encoder                                      #
#################################################################################


ADDED_PREFIX = "cond_"  # module names of the added inputs' embeddings


class SilhouetteEncoder(nn.Module):
    """Spatio-temporal patch transformer: framed silhouettes (B, T, S, S) -> video tokens (B, L, V)."""

    def __init__(self, cfg: SilhouetteEncoderConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.patch_embed = nn.Linear(cfg.tubelet * cfg.patch * cfg.patch, w)
        self.pos_time = nn.Parameter(torch.zeros(cfg.time_slots, w))
        self.pos_space = nn.Parameter(torch.zeros(cfg.space_slots, w))
        if cfg.frame_tokens:
            self.frame_embed = nn.Sequential(
                nn.Linear(cfg.descriptor_dim, w), nn.GELU(), nn.Linear(w, w)
            )
            self.pos_frame = nn.Parameter(torch.zeros(cfg.frames, w))
        if cfg.cond_image:
            self.cond_patch_embed = nn.Linear(cfg.patch * cfg.patch, w)
            if cfg.frame_tokens:
                self.cond_frame_embed = nn.Linear(cfg.descriptor_dim, w)
        self.blocks = nn.ModuleList([EncoderBlock(w, cfg.heads) for _ in range(cfg.depth)])
        self.norm_out = nn.LayerNorm(w)
        self.out_proj = nn.Linear(w, cfg.out_dim)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """Xavier-uniform linears with zero biases (ViT practice); positions N(0, 0.02²). Nothing starts
        at zero: the DiT's own gates and zero output layer already make the untrained model a no-op, and
        a zero output here would leave the encoder without gradient at the first steps."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        for m in self.added_inputs():  # zero: the condition image starts as no input (exact warm start)
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)
        nn.init.normal_(self.pos_time, std=0.02)
        nn.init.normal_(self.pos_space, std=0.02)
        if self.cfg.frame_tokens:
            nn.init.normal_(self.pos_frame, std=0.02)

    def added_inputs(self) -> list[nn.Linear]:
        """The embeddings of the inputs added to the base encoder (``cond_image``), zero at initialisation:
        what a warm start from an encoder without them leaves unset."""
        return [m for n, m in self.named_children() if n.startswith(ADDED_PREFIX)]

    def pool(self, silhouettes: torch.Tensor) -> torch.Tensor:
        """Area averaging: (B, T, S, S) in [0, 1] -> (B, T, s, s). Exact, so training may cache it."""
        s = silhouettes.float()
        if self.cfg.pool == 1:
            return s
        return F.avg_pool2d(s, self.cfg.pool)

    def patchify(self, pooled: torch.Tensor) -> torch.Tensor:
        """(B, T, s, s) -> tubelets (B, Lt·Ls, tubelet·patch²), time-major."""
        c = self.cfg
        b, t, h, w = pooled.shape
        if (t, h, w) != (c.frames, c.pooled_size, c.pooled_size):
            raise ValueError(
                f"expected pooled silhouettes (B, {c.frames}, {c.pooled_size}, {c.pooled_size}), "
                f"got {tuple(pooled.shape)}"
            )
        g = h // c.patch
        x = pooled.reshape(b, t // c.tubelet, c.tubelet, g, c.patch, g, c.patch)
        x = x.permute(0, 1, 3, 5, 2, 4, 6)  # (B, Lt, g, g, tubelet, p, p)
        return x.reshape(b, c.num_patch_tokens, c.tubelet * c.patch * c.patch)

    def forward_pooled(self, pooled: torch.Tensor, cond_pooled: torch.Tensor | None = None) -> torch.Tensor:
        """pooled: (B, T, s, s), cond_pooled: (B, s, s) the condition's silhouette (``cond_image``) -> (B, L, V)."""
        c = self.cfg
        if c.cond_image and (cond_pooled is None or cond_pooled.shape != (pooled.shape[0], *pooled.shape[2:])):
            raise ValueError("this encoder needs the condition mesh's pooled silhouette (B, s, s) as well")
        x = self.patch_embed(self.patchify(pooled))  # (B, L, W)
        pos = (self.pos_time[:, None, :] + self.pos_space[None, :, :]).reshape(c.num_patch_tokens, c.width)
        x = x + pos  # (B, Lt·Ls, W)
        if c.cond_image:
            g = c.pooled_size // c.patch
            cp = cond_pooled.float().reshape(-1, g, c.patch, g, c.patch).permute(0, 1, 3, 2, 4)
            ce = self.cond_patch_embed(cp.reshape(-1, c.space_slots, c.patch * c.patch))  # (B, Ls, W)
            x = (x.reshape(-1, c.time_slots, c.space_slots, c.width) + ce[:, None]).reshape(x.shape)
        if c.frame_tokens:
            f = self.frame_embed(frame_descriptors(pooled)) + self.pos_frame  # (B, T, W)
            if c.cond_image:
                f = f + self.cond_frame_embed(frame_descriptors(cond_pooled.float()[:, None]))  # (B, 1, W) added
            x = torch.cat([x, f.to(x.dtype)], dim=1)  # (B, L, W)
        for blk in self.blocks:
            x = blk(x)
        return self.out_proj(self.norm_out(x))  # (B, L, V)

    def forward(self, silhouettes: torch.Tensor, cond_silhouette: torch.Tensor | None = None) -> torch.Tensor:
        """silhouettes: (B, T, S, S) framed masks in [0, 1], cond_silhouette: (B, S, S) the condition mesh's
        (:func:`condition_silhouette`; ``cond_image`` only) -> video tokens (B, L, V)."""
        cp = None if cond_silhouette is None else self.pool(cond_silhouette[:, None])[:, 0]
        return self.forward_pooled(self.pool(silhouettes), cp)


def condition_silhouette(cond: np.ndarray, faces: np.ndarray, size: int) -> np.ndarray:
    """The condition mesh's own framed silhouette (S, S) float32: ``cond`` (N, 3) seen as a one-frame video by
    the camera and framing rule of the video silhouettes (DESIGN.md §3; the training-data recipe). Framing
    does not depend on the mesh's scale or position, so the normalised and the raw mesh give the same image."""
    from model.silhouette import render_framed_silhouettes

    return render_framed_silhouettes(np.asarray(cond, dtype=np.float64)[None], np.asarray(faces), size).masks[0]


def SilhouetteEncoder_small() -> SilhouetteEncoder:  # noqa: N802 - preset constructor, DiT style
    """The ``small`` preset's encoder: 320 tokens (256 tubelets, 64 frames) of width 256 from 64 × 128² masks."""
    from model.config import small

    return SilhouetteEncoder(silhouette_encoder_config(small()))
