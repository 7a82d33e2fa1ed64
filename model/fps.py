"""Farthest point sampling with pytorch3d's semantics, and the release's token-index replacement.

Semantics (official-format.md §3.3 step 4): start at index 0 of every batch element; candidates are
the first ``lengths[b]`` points; distance is the squared Euclidean distance in float32 in the given
feature space (the VAE passes its D-wide frame-0 embedding), accumulated feature by feature; every
step keeps each point's minimum distance to the selected set and takes the arg-max, ties to the
lowest index; output (B, K) is −1 past ``min(K, lengths[b])``.

Wide features (the VAE's 96- or 256-d embeddings) make the plain kernel memory-bound: every step
streams all N·C floats (8 MB at N = 8,192, C = 256). The pruned kernel first bounds each point's new
distance from below in a PCA subspace of r ≪ C dimensions plus the residual norms (exact maths: the
projected distance plus the squared difference of residual norms never exceeds the full distance)
and computes the exact C-wide distance only for points whose bound does not already exceed their
running minimum. Those exact distances are accumulated in the same order as the plain kernel, so the
indices are identical (tested against a brute force); measured on real VAE embeddings of an 8,192-
vertex mesh, 1–3 % of the points need the exact distance per step, and ``bench/bench_model.py``
prints both kernels. Data without low-dimensional structure (random Gaussians) prune nothing; the
kernel then notices after a few steps and finishes with the plain loop.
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
def _add_squared_distances(rows, length, last, acc):  # pragma: no cover - jit compiled
    """acc[p] += Σ_c (rows[c, p] − rows[c, last])² for p < length, feature by feature (pytorch3d's order)."""
    for c in range(rows.shape[0]):
        y = rows[c, last]
        row = rows[c]
        for p in range(length):
            d = row[p] - y
            acc[p] += d * d


@numba.njit(cache=True, nogil=True)
def _plain_step(xt, length, last, best, dist):  # pragma: no cover - jit compiled
    """One step over every point: distances to point ``last``, running minima ``best`` updated in
    place; returns the arg-max of ``best`` (ties to the lowest index). ``dist``: (N,) scratch."""
    for p in range(length):
        dist[p] = np.float32(0.0)
    _add_squared_distances(xt, length, last, dist)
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
    return arg


@numba.njit(cache=True, nogil=True)
def _fps_kernel(xt, length, k, out):  # pragma: no cover - jit compiled
    """xt: (C, N) float32 feature-major; writes min(k, length) indices into out (k,)."""
    m = min(k, length)
    if m <= 0:
        return
    best = np.full(length, np.inf, np.float32)
    dist = np.empty(length, np.float32)
    last = 0
    out[0] = 0
    for i in range(1, m):
        last = _plain_step(xt, length, last, best, dist)
        out[i] = last


@numba.njit(cache=True, nogil=True)
def _fps_kernel_pruned(xt, xr, pt, res, length, k, out, rel, abs_tol):  # pragma: no cover - jit compiled
    """Same result as :func:`_fps_kernel`, computing exact distances only where a lower bound allows.

    xt: (C, N) and xr: (N, C) the float32 features (feature- and point-major); pt: (r, N) their
    centred PCA coordinates; res: (N,) the norms of the residuals off that subspace. A point is
    skipped when ``lb > best·rel + abs_tol`` (float32 error margins, see :func:`_pruning_margins`),
    i.e. when its exact distance cannot be below its running minimum. Returns the exact-distance count.
    """
    c_dim = xt.shape[0]
    m = min(k, length)
    if m <= 0:
        return 0
    best = np.full(length, np.inf, np.float32)
    work = np.empty(length, np.float32)
    last = 0
    out[0] = 0
    n_exact = 0
    pruning = True
    for i in range(1, m):
        if pruning and i == 16 and n_exact > 0.25 * 15 * length:
            pruning = False  # no low-dimensional structure: the bounds cost more than they save
        arg = 0
        top = np.float32(-1.0)
        if pruning:
            rc = res[last]
            for p in range(length):
                t = res[p] - rc
                work[p] = t * t
            _add_squared_distances(pt, length, last, work)  # plus the distance in the PCA subspace
            xl = xr[last]
            for p in range(length):
                v = best[p]
                if work[p] <= v * rel + abs_tol:
                    n_exact += 1
                    xp = xr[p]
                    dp = np.float32(0.0)
                    for c in range(c_dim):  # the plain kernel's order: feature by feature
                        d = xp[c] - xl[c]
                        dp += d * d
                    if dp < v:
                        v = dp
                        best[p] = v
                if v > top:
                    top = v
                    arg = p
        else:
            arg = _plain_step(xt, length, last, best, work)
            n_exact += length
        out[i] = arg
        last = arg
    return n_exact


PRUNE_MIN_FEATURES = 24  # below this width the plain kernel is already cheap
PRUNE_MIN_POINTS = 2048
PRUNE_RANK = 32
_F32_EPS = float(np.finfo(np.float32).eps)


def _pruning_margins(c_dim: int, r_dim: int, max_sq_norm: float) -> tuple[np.float32, np.float32]:
    """(rel, abs_tol) so that ``lb > best·rel + abs_tol`` proves the exact float32 distance ≥ best.

    The exact distance (C squares summed in float32) is at least (1 − (C+2)ε) of the real one; the
    float32 projection and residual norms put an error of at most ~√r·(C+2)ε·(‖x‖ + ‖c‖) on each
    bound coordinate, i.e. ≤ a·(lb + M) with a = 2√r·(C+2)ε and M the largest centred squared norm
    (AM-GM). Both margins are taken 4× larger than these first-order bounds.
    """
    a = 2.0 * np.sqrt(r_dim) * (c_dim + 2) * _F32_EPS
    rel = 1.0 + 4.0 * ((c_dim + 2) * _F32_EPS + a)
    return np.float32(rel), np.float32(4.0 * a * max_sq_norm)


def _fps_one(x: torch.Tensor, k: int, out: np.ndarray, prune: bool | None = None) -> int:
    """FPS of one cloud x: (length, C) float32 into out (k,); returns the number of exact distances."""
    length, c_dim = x.shape
    xt = np.ascontiguousarray(x.numpy().T)  # (C, length)
    if prune is None:
        prune = c_dim >= PRUNE_MIN_FEATURES and length >= PRUNE_MIN_POINTS and k > 16
    if not prune or length == 0:
        _fps_kernel(xt, length, k, out)
        return max(min(k, length) - 1, 0) * length
    r_dim = min(PRUNE_RANK, c_dim - 1)
    # The margins assume float32 arithmetic: a caller's bf16 autocast (the VAE's inference path on
    # CPUs with bf16 units) must not turn these products into bf16 ones.
    with torch.autocast("cpu", enabled=False):
        xc = x - x.mean(0)
        sub = xc[torch.linspace(0, length - 1, min(length, 1024)).long()]  # basis from a subsample: cheap
        basis = torch.linalg.eigh(sub.T @ sub).eigenvectors[:, -r_dim:]  # (C, r), orthonormal columns
        proj = xc @ basis  # (length, r)
        res = (xc - proj @ basis.T).norm(dim=1)  # (length,)
    rel, abs_tol = _pruning_margins(c_dim, r_dim, float((xc * xc).sum(1).max()))
    return _fps_kernel_pruned(
        xt, np.ascontiguousarray(x.numpy()), np.ascontiguousarray(proj.numpy().T), res.numpy(), length, k, out,
        rel, abs_tol,
    )


def farthest_point_sampling(
    points: torch.Tensor, lengths: torch.Tensor | None, k: int, prune: bool | None = None
) -> torch.Tensor:
    """Farthest point sampling. points: (B, N, C), lengths: (B,) or None (all N) -> (B, k) int64.

    Runs a compiled CPU kernel (feature-major, vectorised over points; the pruned variant for wide
    features, ``prune=None`` choosing by width and size); exact same indices as
    :func:`farthest_point_sampling_torch`, the readable reference.
    """
    b, n, _ = points.shape
    lens = [n] * b if lengths is None else [int(x) for x in lengths.reshape(-1).tolist()]
    x = points.detach().to("cpu", torch.float32)
    out = np.full((b, k), -1, dtype=np.int64)
    for i in range(b):
        _fps_one(x[i, : lens[i]].contiguous(), k, out[i], prune)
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
