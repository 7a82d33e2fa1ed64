"""Dynamic mesh (DMesh) preprocessing: welding, normalisation, decomposition, mesh graph, padding.

Everything that turns a user's mesh (and, for training, its motion) into the model's input lives here,
so training and inference share one code path (DESIGN.md §3 "Dynamic mesh (DMesh) decomposition").

Conventions
-----------
* ``cond``: (N, 3) the condition mesh (the user's mesh, any pose).
* ``seq``:  (T, N, 3) a target sequence sharing ``cond``'s topology.
* ``jump_offset = seq[0] - cond`` (N, 3) and ``relative_trajectories = seq - seq[0]`` (T, N, 3);
  :func:`flatten_trajectories` gives the model's (N, 3T) layout (frame-major, then xyz).
* The official release calls the concatenation ``[cond, seq]`` (T+1, N, 3) its ``pc``.

The mesh-graph part computes the official multi-hop weights (official-format.md §2.5-2.6) twice:
dense (B, N, N) reference builders that reproduce the release bit for bit, and sparse padded
neighbour lists (N, k) built by breadth-first search, whose memory grows as N·k.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np
import torch

from model.weld import non_degenerate, weld  # noqa: F401 - weld is re-exported

__all__ = [
    "Normalisation",
    "NormalisationVariant",
    "adjacency_dense",
    "compose",
    "decompose",
    "fit_normalisation",
    "flatten_trajectories",
    "hop_matrix_dense",
    "hop_weight",
    "max_hop_distance",
    "merge_identical_vertices_official",
    "neighbour_lists",
    "neighbour_lists_to_dense",
    "normalise",
    "official_valid_mask",
    "pad_faces",
    "pad_neighbour_lists",
    "pad_vertices",
    "unflatten_trajectories",
    "valid_mask_from_lengths",
    "weld",
]

Array = np.ndarray | torch.Tensor


def _as_tensor(x: Array) -> tuple[torch.Tensor, bool]:
    """Return ``x`` as a tensor and whether it came in as a numpy array."""
    if isinstance(x, torch.Tensor):
        return x, False
    return torch.from_numpy(np.ascontiguousarray(x)), True


def _like(x: torch.Tensor, was_numpy: bool) -> Array:
    return x.numpy() if was_numpy else x


#################################################################################
#                               Vertex welding                                  #
#################################################################################


def merge_identical_vertices_official(
    vertex_list: Sequence[np.ndarray], face_list: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """The release's vertex merge (official-format.md §2.2), reproduced exactly.

    vertex_list: per object (N_i, 3) float; face_list: per object (F_i, 3) int in *global* indices
    (already offset by the vertex counts of the objects before). Returns
    ``(vertices (M, 3) sorted lexicographically, faces (F', 3) each row sorted ascending, unique rows in
    lexicographic order, [per-object (N_i,) index maps])``. Orientation is lost, as in the release.
    """
    v = np.concatenate([np.asarray(x) for x in vertex_list], axis=0)
    faces = [np.asarray(x, dtype=np.int64).reshape(-1, 3) for x in face_list]
    f = np.concatenate(faces, axis=0) if faces else np.zeros((0, 3), dtype=np.int64)
    uniq, inverse = np.unique(v, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1).astype(np.int64)
    merged = inverse[f]
    merged = np.sort(merged[non_degenerate(merged)], axis=1)
    merged = np.unique(merged, axis=0) if merged.shape[0] else merged
    bounds = np.cumsum([len(x) for x in vertex_list])[:-1]
    return uniq, merged, list(np.split(inverse, bounds))


#################################################################################
#                         Dual-centre normalisation                             #
#################################################################################

NormalisationVariant = Literal["training", "inference", "extraction"]


@dataclass(frozen=True)
class Normalisation:
    """Dual-centre normalisation as an affine map: ``(x - centre) / divisor``, back ``x·v_max + centre``.

    ``cond_centre`` / ``seq_centre``: (3,) tensors. ``divisor`` equals ``v_max`` except for the official
    inference variant, which divides by ``v_max + 1e-8`` but maps back with ``v_max``.
    """

    cond_centre: torch.Tensor
    seq_centre: torch.Tensor
    v_max: float
    divisor: float

    def apply_cond(self, cond: Array) -> Array:
        """cond: (..., N, 3) world -> normalised."""
        x, was_np = _as_tensor(cond)
        return _like((x - self.cond_centre.to(x.dtype)) / self.divisor, was_np)

    def apply_seq(self, seq: Array) -> Array:
        """seq: (..., T, N, 3) world -> normalised."""
        x, was_np = _as_tensor(seq)
        return _like((x - self.seq_centre.to(x.dtype)) / self.divisor, was_np)

    def invert_cond(self, cond_n: Array) -> Array:
        """cond_n: (..., N, 3) normalised -> world."""
        x, was_np = _as_tensor(cond_n)
        return _like(x * self.v_max + self.cond_centre.to(x.dtype), was_np)

    def invert_seq(self, seq_n: Array) -> Array:
        """seq_n: (..., T, N, 3) normalised -> world."""
        x, was_np = _as_tensor(seq_n)
        return _like(x * self.v_max + self.seq_centre.to(x.dtype), was_np)


def fit_normalisation(
    cond: Array, seq: Array | None = None, variant: NormalisationVariant = "training"
) -> Normalisation:
    """Fit dual-centre normalisation on ``cond`` (N, 3) and optionally ``seq`` (T, N, 3).

    ``cond`` is centred on its own centroid, ``seq`` on the centroid of its first frame (on
    ``cond``'s centroid when no sequence is given, as at inference); both share the scale ``v_max``,
    the largest absolute coordinate of the centred ``cond``, floored as the release does:

    * ``training`` (VAE training, statistics): ``v_max = max(0.1, m + 1e-8)``, divide by ``v_max``;
    * ``inference`` (static mesh): ``v_max = max(0.1, m)``, divide by ``v_max + 1e-8``;
    * ``extraction`` (latent extraction script): ``v_max = max(0.1, m)``, divide by ``v_max``.

    Centroids are torch means in the input dtype, which is what makes the release's float32
    numbers come out bit for bit.
    """
    c, _ = _as_tensor(cond)
    if c.ndim != 2 or c.shape[-1] != 3 or c.shape[0] == 0:
        raise ValueError(f"cond must have shape (N, 3) with N > 0, got {tuple(c.shape)}")
    cond_centre = c.mean(0)
    m = (c - cond_centre).abs().max()
    if variant == "training":
        v_max = float(max(0.1, m + 1e-8))
        divisor = v_max
    elif variant == "inference":
        v_max = float(max(0.1, m))
        divisor = v_max + 1e-8
    elif variant == "extraction":
        v_max = float(max(0.1, m))
        divisor = v_max
    else:
        raise ValueError(f"unknown normalisation variant {variant!r}")
    if seq is None:
        seq_centre = cond_centre
    else:
        s, _ = _as_tensor(seq)
        if s.ndim != 3 or s.shape[1:] != c.shape:
            raise ValueError(f"seq must have shape (T, {c.shape[0]}, 3), got {tuple(s.shape)}")
        seq_centre = s[0].mean(0)
    return Normalisation(cond_centre, seq_centre, v_max, divisor)


def normalise(
    cond: Array, seq: Array | None = None, variant: NormalisationVariant = "training"
) -> tuple[Array, Array | None, Normalisation]:
    """Dual-centre normalisation: returns ``(cond_n (N, 3), seq_n (T, N, 3) or None, normalisation)``."""
    norm = fit_normalisation(cond, seq, variant)
    seq_n = None if seq is None else norm.apply_seq(seq)
    return norm.apply_cond(cond), seq_n, norm


#################################################################################
#                               Decomposition                                   #
#################################################################################


def decompose(cond: Array, seq: Array) -> tuple[Array, Array]:
    """Split a sequence into ``(jump_offset (..., N, 3), relative_trajectories (..., T, N, 3))``.

    cond: (..., N, 3); seq: (..., T, N, 3). ``jump_offset = seq[0] - cond`` (the rectification from
    the condition pose to the first frame), ``relative_trajectories = seq - seq[0]`` (its frame 0 is
    zero). Works on numpy arrays and tensors alike.
    """
    first = seq[..., 0:1, :, :]
    return first[..., 0, :, :] - cond, seq - first


def compose(cond: Array, jump_offset: Array, relative_trajectories: Array) -> Array:
    """Inverse of :func:`decompose`: ``seq (..., T, N, 3) = cond + jump_offset + relative_trajectories``."""
    return (cond + jump_offset)[..., None, :, :] + relative_trajectories


def flatten_trajectories(relative_trajectories: Array) -> Array:
    """(..., T, N, 3) -> (..., N, 3T), frame-major then xyz (the VAE's trajectory feature layout)."""
    x = relative_trajectories
    t, n = x.shape[-3], x.shape[-2]
    lead = tuple(x.shape[:-3])
    if isinstance(x, torch.Tensor):
        return x.movedim(-3, -2).reshape(*lead, n, 3 * t)
    return np.moveaxis(x, -3, -2).reshape(*lead, n, 3 * t)


def unflatten_trajectories(features: Array, T: int) -> Array:
    """(..., N, 3T) -> (..., T, N, 3); inverse of :func:`flatten_trajectories`."""
    n = features.shape[-2]
    lead = tuple(features.shape[:-2])
    if isinstance(features, torch.Tensor):
        return features.reshape(*lead, n, T, 3).movedim(-2, -3)
    return np.moveaxis(features.reshape(*lead, n, T, 3), -2, -3)


#################################################################################
#                     Adjacency and multi-hop weights (dense)                   #
#################################################################################


def adjacency_dense(faces: Array, n_vertices: int, valid_length: Array) -> torch.Tensor:
    """The release's ``get_adjacency_matrix``: (B, N, N) bool adjacency of padded meshes.

    faces: (B, M, 3) int, rows with any negative index are padding; valid_length: (B,).
    Edges (f0,f1), (f1,f2), (f2,f0) are symmetrised and restricted to the valid block; the diagonal is
    kept (non-zero only for faces with a repeated index).
    """
    f, _ = _as_tensor(faces)
    f = f.long()
    lengths, _ = _as_tensor(valid_length)
    lengths = lengths.long().reshape(-1)
    b = f.shape[0]
    adj = torch.zeros(b, n_vertices, n_vertices, dtype=torch.bool)
    for i in range(b):
        fi = f[i][(f[i] >= 0).all(-1)]
        src = torch.cat([fi[:, 0], fi[:, 1], fi[:, 2]])
        dst = torch.cat([fi[:, 1], fi[:, 2], fi[:, 0]])
        adj[i, src, dst] = True
    adj = adj | adj.transpose(1, 2)
    valid = torch.arange(n_vertices)[None, :] < lengths[:, None]  # (B, N)
    return adj & valid[:, :, None] & valid[:, None, :]


def hop_weight(level: int, alpha: float) -> float:
    """Weight of hop band ``level`` (1-based): 1 for level 1, ``alpha**(level-1)`` after, as float32."""
    return float(np.float32(alpha ** (level - 1)))


def max_hop_distance(num_hops: int) -> int:
    """The farthest graph distance that still gets a weight: ``2**(num_hops-1)`` (bands double)."""
    if num_hops < 1:
        raise ValueError(f"num_hops must be >= 1, got {num_hops}")
    return 2 ** (num_hops - 1)


def hop_matrix_dense(adj: Array, num_hops: int, alpha: float, no_norm: bool = True) -> torch.Tensor:
    """The release's ``calc_n_hops``: (B, N, N) float32 multi-hop weights from a bool adjacency.

    Reachability is *squared* at each level, so band ``s`` covers graph distances
    ``(2**(s-2), 2**(s-1)]`` with weight ``alpha**(s-1)`` (d=1 → 1, d=2 → α, d∈{3,4} → α², ...);
    the diagonal and farther vertices get 0. ``no_norm=False`` divides rows by ``row sum + 1e-12``.
    """
    a, _ = _as_tensor(adj)
    squeeze = a.ndim == 2
    if squeeze:
        a = a[None]
    eye = torch.eye(a.shape[-1], dtype=torch.bool)
    w = (a.bool() & ~eye).float()
    reach = w > 0
    for level in range(2, num_hops + 1):
        rf = reach.float()
        nxt = (reach | (torch.bmm(rf, rf) > 0)) & ~eye
        band = nxt & ~reach
        w = w + hop_weight(level, alpha) * band.float()
        reach = nxt
    if not no_norm:
        w = w / (w.sum(-1, keepdim=True) + 1e-12)
    return w[0] if squeeze else w


#################################################################################
#                  Multi-hop weights as sparse neighbour lists                  #
#################################################################################


def _csr_adjacency(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric, self-loop-free CSR (indptr, indices) of the edges of ``faces`` inside ``[0, n)``."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    f = f[(f >= 0).all(1)]
    src = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    dst = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    keep = (src < n_vertices) & (dst < n_vertices) & (src != dst)
    key = np.unique(src[keep] * n_vertices + dst[keep])
    src, dst = key // n_vertices, key % n_vertices
    indptr = np.zeros(n_vertices + 1, dtype=np.int64)
    np.cumsum(np.bincount(src, minlength=n_vertices), out=indptr[1:])
    return indptr, dst.astype(np.int64)


@numba.njit(cache=True)
def _bfs_lists(indptr, indices, n, max_depth):  # pragma: no cover - jit compiled
    """Breadth-first search to ``max_depth`` from every vertex, one pass.

    Returns CSR rows ``(row_ptr (n+1,), nbr (nnz,), dist (nnz,))``, each row in ascending vertex order.
    """
    stamp = np.full(n, -1, np.int64)
    dist = np.zeros(n, np.int64)
    queue = np.empty(n, np.int64)
    row_ptr = np.zeros(n + 1, np.int64)
    cap = max(16 * n, 16)
    nbr = np.empty(cap, np.int64)
    nd = np.empty(cap, np.int64)
    pos = 0
    for s in range(n):
        head = 0
        tail = 1
        queue[0] = s
        stamp[s] = s
        dist[s] = 0
        while head < tail:
            u = queue[head]
            head += 1
            du = dist[u]
            if du == max_depth:
                continue
            for e in range(indptr[u], indptr[u + 1]):
                v = indices[e]
                if stamp[v] != s:
                    stamp[v] = s
                    dist[v] = du + 1
                    queue[tail] = v
                    tail += 1
        cnt = tail - 1
        if pos + cnt > cap:
            cap = max(2 * cap, pos + cnt)
            nbr2 = np.empty(cap, np.int64)
            nd2 = np.empty(cap, np.int64)
            nbr2[:pos] = nbr[:pos]
            nd2[:pos] = nd[:pos]
            nbr = nbr2
            nd = nd2
        found = np.sort(queue[1:tail])
        for j in range(cnt):
            nbr[pos + j] = found[j]
            nd[pos + j] = dist[found[j]]
        pos += cnt
        row_ptr[s + 1] = pos
    return row_ptr, nbr[:pos], nd[:pos]


def neighbour_lists(
    faces: np.ndarray,
    n_vertices: int,
    num_hops: int,
    alpha: float,
    *,
    include_self: bool = False,
    self_weight: float = 1.0,
    no_norm: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Multi-hop weights of one mesh as padded neighbour lists, memory O(N·k).

    faces: (F, 3) int (rows with a negative index and edges leaving ``[0, n_vertices)`` are ignored).
    Returns ``(index (N, k_max) int64, weight (N, k_max) float32)``: the vertices within graph distance
    ``2**(num_hops-1)`` of each vertex, in ascending index order, weighted as :func:`hop_matrix_dense`
    (d=1 → 1, d=2 → α, d∈{3,4} → α², d∈{5..8} → α³, ...), padded with index −1 / weight 0. The
    release gives a vertex no weight on itself; ``include_self`` adds it (first in its row) with
    ``self_weight``, so that no row is empty. ``no_norm=False`` divides rows by ``row sum + 1e-12``.
    """
    max_depth = max_hop_distance(num_hops)
    indptr, indices = _csr_adjacency(faces, n_vertices)
    row_ptr, nbr, nbr_dist = _bfs_lists(indptr, indices, n_vertices, max_depth)
    counts = np.diff(row_ptr)
    k = int(counts.max()) if n_vertices else 0
    rows = np.repeat(np.arange(n_vertices), counts)
    cols = np.arange(nbr.shape[0]) - np.repeat(row_ptr[:-1], counts)
    idx = np.full((n_vertices, k), -1, dtype=np.int64)
    dist = np.zeros((n_vertices, k), dtype=np.int64)
    idx[rows, cols] = nbr
    dist[rows, cols] = nbr_dist
    # band level of distance d: 1 for d = 1, else ceil(log2 d) + 1
    table = np.zeros(max_depth + 1, dtype=np.float32)
    for d in range(1, max_depth + 1):
        table[d] = hop_weight(1 if d == 1 else math.ceil(math.log2(d)) + 1, alpha)
    weight = np.where(idx >= 0, table[dist], np.float32(0)).astype(np.float32)
    if include_self:
        idx = np.concatenate([np.arange(n_vertices, dtype=np.int64)[:, None], idx], axis=1)
        weight = np.concatenate([np.full((n_vertices, 1), self_weight, np.float32), weight], axis=1)
    if not no_norm:
        weight = (weight / (weight.sum(-1, keepdims=True) + np.float32(1e-12))).astype(np.float32)
    return idx, weight


def neighbour_lists_to_dense(index: Array, weight: Array, n_vertices: int | None = None) -> torch.Tensor:
    """Scatter neighbour lists (..., N, k) back to a dense (..., N, N) float32 weight matrix."""
    idx, _ = _as_tensor(index)
    w, _ = _as_tensor(weight)
    n = idx.shape[-2] if n_vertices is None else n_vertices
    lead = idx.shape[:-2]
    idx2 = idx.reshape(math.prod(lead), idx.shape[-2], idx.shape[-1]).long()
    w2 = w.reshape(idx2.shape).float()
    out = torch.zeros(idx2.shape[0], idx2.shape[1], n + 1, dtype=torch.float32)
    out.scatter_(2, torch.where(idx2 < 0, n, idx2), w2)  # padding lands in the spare column
    return out[..., :n].reshape(*lead, idx2.shape[1], n)


#################################################################################
#                             Padding and validity                              #
#################################################################################


def valid_mask_from_lengths(lengths: Array, n_max: int) -> torch.Tensor:
    """(B,) valid counts -> (B, n_max) bool, True for the first ``lengths[b]`` vertices."""
    n, _ = _as_tensor(lengths)
    return torch.arange(n_max)[None, :] < n.long().reshape(-1, 1)


def official_valid_mask(pc: Array) -> torch.Tensor:
    """Release inference mask (B, F, N, 3) -> (B, N): False where all coordinates of all frames are 0."""
    x, _ = _as_tensor(pc)
    return (x != 0).any(-1).any(-2)


def pad_vertices(items: Sequence[Array], n_max: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero-pad per-mesh vertex arrays (..., N_i, C) on their vertex axis to a batch (B, ..., n_max, C).

    Returns ``(padded, valid_mask (B, n_max) bool)``. ``n_max`` defaults to the largest N_i.
    """
    ts = [_as_tensor(x)[0] for x in items]
    if not ts:
        raise ValueError("pad_vertices needs at least one item")
    lengths = [t.shape[-2] for t in ts]
    n_max = max(lengths) if n_max is None else n_max
    if max(lengths) > n_max:
        raise ValueError(f"a mesh has {max(lengths)} vertices, more than n_max={n_max}")
    out = ts[0].new_zeros((len(ts), *ts[0].shape[:-2], n_max, ts[0].shape[-1]))
    for i, t in enumerate(ts):
        out[i, ..., : t.shape[-2], :] = t
    return out, valid_mask_from_lengths(torch.tensor(lengths), n_max)


def pad_faces(items: Sequence[Array], f_max: int | None = None, truncate: bool = False) -> torch.Tensor:
    """Pad per-mesh faces (F_i, 3) with rows of −1 to (B, f_max, 3) int64.

    More than ``f_max`` faces raise, unless ``truncate`` (the latent-extraction script's behaviour).
    """
    ts = [_as_tensor(x)[0].long().reshape(-1, 3) for x in items]
    counts = [t.shape[0] for t in ts]
    f_max = max(counts) if f_max is None else f_max
    if max(counts) > f_max and not truncate:
        raise ValueError(f"a mesh has {max(counts)} faces, more than f_max={f_max}")
    out = torch.full((len(ts), f_max, 3), -1, dtype=torch.long)
    for i, t in enumerate(ts):
        t = t[:f_max]
        out[i, : t.shape[0]] = t
    return out


def pad_neighbour_lists(
    items: Sequence[tuple[Array, Array]], n_max: int | None = None, k_max: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pad per-mesh neighbour lists (N_i, k_i) to (B, n_max, k_max): index −1, weight 0."""
    pairs = [(_as_tensor(i)[0].long(), _as_tensor(w)[0].float()) for i, w in items]
    n_max = max(i.shape[0] for i, _ in pairs) if n_max is None else n_max
    k_max = max(i.shape[1] for i, _ in pairs) if k_max is None else k_max
    idx = torch.full((len(pairs), n_max, k_max), -1, dtype=torch.long)
    wts = torch.zeros((len(pairs), n_max, k_max), dtype=torch.float32)
    for b, (i, w) in enumerate(pairs):
        if i.shape[0] > n_max or i.shape[1] > k_max:
            raise ValueError(f"neighbour list {tuple(i.shape)} exceeds ({n_max}, {k_max})")
        idx[b, : i.shape[0], : i.shape[1]] = i
        wts[b, : w.shape[0], : w.shape[1]] = w
    return idx, wts
