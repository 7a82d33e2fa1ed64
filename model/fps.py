"""Farthest point sampling with pytorch3d's semantics, and the release's token-index replacement.

Semantics (official-format.md §3.3 step 4): start at index 0 of every batch element; candidates are
the first ``lengths[b]`` points; distance is the squared Euclidean distance in float32 in the given
feature space (the VAE passes its D-wide frame-0 embedding), accumulated feature by feature; every
step keeps each point's minimum distance to the selected set and takes the arg-max, ties to the
lowest index; output (B, K) is −1 past ``min(K, lengths[b])``.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

__all__ = [
    "farthest_point_sampling",
    "farthest_point_sampling_torch",
    "fill_unfilled_cyclic",
    "replace_nonpositive",
]


#################################################################################
#                               Fast kernel (numba)                             #
#################################################################################


@numba.njit(cache=True, nogil=True)
def _fps_kernel(xt, length, k, out):  # pragma: no cover - jit compiled
    """xt: (C, N) float32 feature-major; writes min(k, length) indices into out (k,)."""
    c_dim = xt.shape[0]
    m = min(k, length)
    if m <= 0:
        return
    best = np.full(length, np.inf, np.float32)
    dist = np.empty(length, np.float32)
    last = 0
    out[0] = 0
    for i in range(1, m):
        for p in range(length):
            dist[p] = np.float32(0.0)
        for c in range(c_dim):  # feature by feature, as pytorch3d accumulates
            y = xt[c, last]
            row = xt[c]
            for p in range(length):
                d = row[p] - y
                dist[p] += d * d
        arg = 0
        top = np.float32(-1.0)
        for p in range(length):
            v = best[p]
            dp = dist[p]
            if dp < v:
                v = dp
                best[p] = v
            if v > top:
                top = v
                arg = p
        out[i] = arg
        last = arg


def farthest_point_sampling(points: torch.Tensor, lengths: torch.Tensor | None, k: int) -> torch.Tensor:
    """Farthest point sampling. points: (B, N, C), lengths: (B,) or None (all N) -> (B, k) int64.

    Runs a compiled CPU kernel (feature-major, vectorised over points); exact same indices as
    :func:`farthest_point_sampling_torch`, the readable reference.
    """
    b, n, _ = points.shape
    lens = [n] * b if lengths is None else [int(x) for x in lengths.reshape(-1).tolist()]
    x = points.detach().to("cpu", torch.float32)
    out = np.full((b, k), -1, dtype=np.int64)
    for i in range(b):
        xt = np.ascontiguousarray(x[i, : lens[i]].numpy().T)  # (C, length)
        _fps_kernel(xt, lens[i], k, out[i])
    return torch.from_numpy(out).to(points.device)


#################################################################################
#                                 Torch reference                               #
#################################################################################


def farthest_point_sampling_torch(points: torch.Tensor, lengths: torch.Tensor | None, k: int) -> torch.Tensor:
    """Readable reference of :func:`farthest_point_sampling`: (B, N, C), (B,) -> (B, k) int64."""
    b, n, c = points.shape
    lens = [n] * b if lengths is None else [int(x) for x in lengths.reshape(-1).tolist()]
    out = torch.full((b, k), -1, dtype=torch.long, device=points.device)
    for i in range(b):
        m = min(k, lens[i])
        if m <= 0:
            continue
        x = points[i, : lens[i]].float()
        best = torch.full((lens[i],), float("inf"), device=points.device)
        last = 0
        out[i, 0] = 0
        for j in range(1, m):
            d = torch.zeros(lens[i], device=points.device)
            for f in range(c):  # feature-by-feature accumulation fixes the float32 rounding
                diff = x[:, f] - x[last, f]
                d = d + diff * diff
            best = torch.minimum(best, d)
            last = int(torch.argmax(best))  # first maximal index
            out[i, j] = last
    return out


#################################################################################
#                               Index post-processing                           #
#################################################################################


def replace_nonpositive(
    idx: torch.Tensor,
    lengths: torch.Tensor,
    u: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """The release's ``replace_negative_indices``: every index ≤ 0 becomes ``floor(u · length)``.

    idx: (B, K); lengths: (B,); u: (B, K) uniform draws in [0, 1) (drawn with ``torch.rand(B, K)`` on
    idx's device — the release's single call — when not given). So the first pick (always 0) and
    the unfilled slots become random vertices.
    """
    if u is None:  # with a generator, draw on its device (the release draws on idx's device)
        device = idx.device if generator is None else generator.device
        u = torch.rand(idx.shape, generator=generator, device=device)
    rand_idx = (u * lengths.reshape(-1, 1).to(u.device)).long()
    return torch.where(idx <= 0, rand_idx.to(idx.device), idx)


def fill_unfilled_cyclic(idx: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Deterministic alternative for our presets: slots past ``min(K, length)`` repeat the picks cyclically.

    idx: (B, K) with −1 past the filled count -> (B, K).
    """
    out = idx.clone()
    k = idx.shape[1]
    for i, n in enumerate(lengths.reshape(-1).tolist()):
        m = min(k, int(n))
        if 0 < m < k:
            out[i, m:] = idx[i, torch.arange(m, k) % m]
    return out
