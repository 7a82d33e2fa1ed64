"""EucD, the paper's motion error (DESIGN.md §3, issue 5).

EucD is the mean per-vertex Euclidean distance over frames between a predicted and a reference
sequence after normalising both by the condition mesh's scale (the largest absolute coordinate of
the centred condition mesh, as the dual-centre normalisation), each sequence centred on the
centroid of its own first frame. The first-frame EucD is the same distance at frame 0 only (the
pose rectification); the static baseline predicts the condition mesh at every frame.
"""

from __future__ import annotations

import torch


def cond_scale(cond: torch.Tensor, valid_mask: torch.Tensor | None = None) -> torch.Tensor:
    """cond: (B, N, 3) -> (B,) largest absolute coordinate of the centred (valid) condition mesh."""
    m = _mask(cond, valid_mask)  # (B, N)
    centre = (cond * m[..., None]).sum(1) / m.sum(1)[:, None]  # (B, 3)
    dev = (cond - centre[:, None]).abs().amax(-1) * m  # (B, N)
    return dev.amax(-1).clamp_min(1e-8)


def _mask(x: torch.Tensor, valid_mask: torch.Tensor | None) -> torch.Tensor:
    if valid_mask is None:
        return torch.ones(x.shape[0], x.shape[-2], dtype=x.dtype, device=x.device)
    return valid_mask.to(x.dtype)


def _centre_first_frame(seq: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """seq: (B, T, N, 3) -> seq minus the (valid) centroid of its frame 0."""
    c0 = (seq[:, 0] * m[..., None]).sum(1) / m.sum(1)[:, None]  # (B, 3)
    return seq - c0[:, None, None]


def eucd_per_frame(
    pred: torch.Tensor, target: torch.Tensor, cond: torch.Tensor, valid_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """pred, target: (B, T, N, 3), cond: (B, N, 3) -> (B, T) mean vertex distance of each frame."""
    pred, target, cond = pred.double(), target.double(), cond.double()
    m = _mask(cond, valid_mask)
    s = cond_scale(cond, valid_mask)[:, None, None, None]
    p = _centre_first_frame(pred, m) / s
    g = _centre_first_frame(target, m) / s
    d = (p - g).norm(dim=-1)  # (B, T, N)
    return (d * m[:, None]).sum(-1) / m.sum(-1)[:, None]


def eucd(
    pred: torch.Tensor, target: torch.Tensor, cond: torch.Tensor, valid_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """(B,) EucD over all frames; shapes as :func:`eucd_per_frame`."""
    return eucd_per_frame(pred, target, cond, valid_mask).mean(-1)


def first_frame_eucd(
    pred: torch.Tensor, target: torch.Tensor, cond: torch.Tensor, valid_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """(B,) EucD of frame 0 only: the pose rectification error."""
    return eucd_per_frame(pred[:, :1], target[:, :1], cond, valid_mask)[:, 0]


def jump_alignment(
    pred: torch.Tensor, target: torch.Tensor, cond: torch.Tensor, valid_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """(B,) cosine between the predicted and the true jump offset, frame 0 minus the condition mesh, each pose
    centred on its own (valid) centroid as EucD centres them: 1 is the true direction, 0 a jump unrelated to it
    (then any step along it costs EucD), −1 the opposite. A zero jump on either side gives 0."""
    m = _mask(cond, valid_mask)

    def centred(pose: torch.Tensor) -> torch.Tensor:  # (B, N, 3), padded vertices zeroed
        return _centre_first_frame(pose[:, None], m)[:, 0] * m[..., None]

    c = centred(cond)
    jp, jt = centred(pred[:, 0]) - c, centred(target[:, 0]) - c
    num = (jp * jt).sum((1, 2))
    den = jp.norm(dim=(1, 2)) * jt.norm(dim=(1, 2))
    return torch.where(den > 0, num / den.clamp_min(1e-30), torch.zeros_like(num))


def static_baseline(cond: torch.Tensor, frames: int) -> torch.Tensor:
    """The condition mesh repeated: (B, N, 3) -> (B, T, N, 3)."""
    return cond[:, None].expand(-1, frames, -1, -1)
