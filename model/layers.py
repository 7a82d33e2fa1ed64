"""Building blocks of the R-DMesh VAE: embeddings, attention, neighbour attention, Triflow blocks.

Module and parameter names follow the official state dict (official-format.md §3.1), so official
checkpoints load strictly. Shapes: B batch, N vertices, K tokens, D model width, H heads, Dh head width.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

HOP_BIAS_EPS = 1e-9  # the release adds this to the hop weights before the log


#################################################################################
#                              Attention maths                                  #
#################################################################################


def attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    bias: torch.Tensor | None = None,
    key_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """softmax(q kᵀ / sqrt(Dq) + bias) v.

    q: (B, H, Nq, Dq), k: (B, H, Nk, Dq), v: (B, H, Nk, Dv) -> (B, H, Nq, Dv).
    bias: additive, broadcastable to (B, H, Nq, Nk); key_mask: (B, Nk) bool, False keys get no weight.
    """
    mask = bias
    if key_mask is not None:
        keep = key_mask[:, None, None, :]
        mask = keep if mask is None else mask.masked_fill(~keep, float("-inf"))
    if mask is not None and mask.dtype != torch.bool:
        mask = mask.to(q.dtype)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)


def split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """(B, N, H·Dh) -> (B, H, N, Dh), head-major feature order."""
    b, n, c = x.shape
    return x.view(b, n, heads, c // heads).transpose(1, 2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(B, H, N, Dh) -> (B, N, H·Dh)."""
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


#################################################################################
#                               Embeddings                                      #
#################################################################################


class PointEmbed(nn.Module):
    """Fourier features of xyz (8 octaves of π) plus xyz itself, projected to D."""

    def __init__(self, dim: int, octaves: int = 8):
        super().__init__()
        e = torch.pow(2, torch.arange(octaves)).float() * math.pi
        basis = torch.zeros(3, 3 * octaves)
        for r in range(3):
            basis[r, r * octaves : (r + 1) * octaves] = e
        self.register_buffer("basis", basis)  # (3, 24)
        self.mlp = nn.Linear(6 * octaves + 3, dim)

    def initialize_weights(self) -> None:
        """Identity on the first min(D, 51) features, so the embedding starts as the raw features."""
        with torch.no_grad():
            self.mlp.weight.zero_()
            n = min(self.mlp.weight.shape)
            self.mlp.weight[:n, :n] = torch.eye(n)
            self.mlp.bias.zero_()

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        """p: (B, N, 3) -> (B, N, D)."""
        proj = torch.matmul(p, self.basis)  # (B, N, 24)
        return self.mlp(torch.cat([proj.sin(), proj.cos(), p], dim=-1))  # (B, N, 51) -> (B, N, D)


class TrajEmbed(nn.Module):
    """NeRF-style encoding of the 3T trajectory values (10 octaves of π, band-major), projected to D."""

    def __init__(self, T: int, dim: int, num_freqs: int = 10):
        super().__init__()
        self.register_buffer("freq_bands", torch.pow(2, torch.arange(num_freqs)).float()[:, None])  # (10, 1)
        self.mlp = nn.Linear(3 * T * (1 + 2 * num_freqs), dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, N, 3T) -> (B, N, D)."""
        b, n, c = x.shape
        arg = (x[:, :, None, :] * self.freq_bands * math.pi).reshape(b, n, -1)  # (B, N, 10·3T) band-major
        return self.mlp(torch.cat([x, arg.sin(), arg.cos()], dim=-1))


#################################################################################
#                     Single-head attention with pre-norms                      #
#################################################################################


class QKVO(nn.Module):
    """Bias-free q/k/v projections to one head of ``inner`` width and a biased output projection."""

    def __init__(self, query_dim: int, context_dim: int, inner_dim: int, out_dim: int):
        super().__init__()
        self.to_q = nn.Linear(query_dim, inner_dim, bias=False)
        self.to_k = nn.Linear(context_dim, inner_dim, bias=False)
        self.to_v = nn.Linear(context_dim, inner_dim, bias=False)
        self.to_out = nn.Linear(inner_dim, out_dim)


class PreNormAttention(nn.Module):
    """LayerNorm on query, key and value inputs, then single-head attention (``fn``)."""

    def __init__(self, query_dim: int, context_dim: int, inner_dim: int, out_dim: int):
        super().__init__()
        self.norm_q = nn.LayerNorm(query_dim)
        self.norm_k = nn.LayerNorm(context_dim)
        self.norm_v = nn.LayerNorm(context_dim)
        self.fn = QKVO(query_dim, context_dim, inner_dim, out_dim)

    def project(self, xq: torch.Tensor, xk: torch.Tensor, xv: torch.Tensor):
        """(B, Nq, Cq), (B, Nk, Ck), (B, Nk, Ck) -> q (B, Nq, I), k (B, Nk, I), v (B, Nk, I)."""
        return self.fn.to_q(self.norm_q(xq)), self.fn.to_k(self.norm_k(xk)), self.fn.to_v(self.norm_v(xv))

    def forward(
        self, xq: torch.Tensor, xk: torch.Tensor, xv: torch.Tensor, key_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """xq: (B, Nq, Cq), xk/xv: (B, Nk, Ck), key_mask: (B, Nk) -> (B, Nq, out_dim)."""
        q, k, v = self.project(xq, xk, xv)
        o = attention(q[:, None], k[:, None], v[:, None], key_mask=key_mask)[:, 0]
        return self.fn.to_out(o)


#################################################################################
#                      Neighbour attention over the mesh graph                  #
#################################################################################


@dataclass
class NeighbourGraph:
    """Multi-hop weights of a padded batch, dense (B, N, N) or as neighbour lists (B, N, k).

    ``index`` is −1 where a row is padded; ``weight`` holds the hop weights (0 where padded).
    """

    dense: torch.Tensor | None = None
    index: torch.Tensor | None = None
    weight: torch.Tensor | None = None

    @property
    def is_sparse(self) -> bool:
        return self.index is not None


def _listed_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, index: torch.Tensor, log_w: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Attention of each row over its listed keys only, as CSR sparse ops (one mesh).

    q, k, v: (N, C) float32; index: (N, k) with −1 padding; log_w: (N, k) additive biases.
    Returns (output (N, C), per-row log-sum-exp (N,), −inf for rows without keys).
    """
    n, c = q.shape
    valid = index >= 0
    counts = valid.sum(-1)
    rows = torch.repeat_interleave(torch.arange(n, device=q.device), counts)
    cols = index[valid]
    crow = torch.zeros(n + 1, dtype=torch.long, device=q.device)
    crow[1:] = torch.cumsum(counts, 0)
    with warnings.catch_warnings(), torch.autocast(q.device.type, enabled=False):  # no bf16 sparse kernels
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        pattern = torch.sparse_csr_tensor(crow, cols, torch.zeros(cols.numel(), device=q.device), (n, n))
        scores = torch.sparse.sampled_addmm(pattern, q, k.T, beta=0.0, alpha=1.0 / math.sqrt(c)).values()
        s = scores + log_w[valid]  # (nnz,)
        row_max = torch.full((n,), float("-inf"), device=q.device).scatter_reduce(
            0, rows, s.detach(), "amax", include_self=True
        )  # the shift cancels in the softmax, so no gradient is lost by detaching it
        e = torch.exp(s - row_max[rows])
        den = torch.zeros(n, device=q.device).index_add(0, rows, e)
        probs = torch.sparse_csr_tensor(crow, cols, e / den[rows], (n, n))
        out = probs @ v
    return out, row_max + torch.log(den)


def sparse_neighbour_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    index: torch.Tensor,
    weight: torch.Tensor,
    *,
    background: bool = False,
    key_mask: torch.Tensor | None = None,
    chunk_bytes: int = 256 << 20,
) -> torch.Tensor:
    """Single-head attention of each vertex over its neighbour list, bias ``ln(w + 1e-9)``.

    q, k, v: (B, N, C); index, weight: (B, N, k), index −1 where padded -> (B, N, C), float32.
    ``background=False``: keys outside the list get no weight (the masked form); a row without any
    neighbour gives 0. Memory O(N·k), time O(N·k·C) (sparse CSR kernels, autograd supported).
    ``background=True``: the release's semantics, where every key outside the list (the vertex itself
    included) keeps the bias ``ln 1e-9``: computed exactly as the listed part (bias ``ln w``) merged
    by log-sum-exp with 1e-9 × plain attention over all keys, which streams over query chunks of
    ``chunk_bytes`` — memory O(N·k + chunk), time O(N²·C). ``key_mask`` (B, N) drops keys from it.
    """
    b, n, c = q.shape
    q, k, v = q.float(), k.float(), v.float()
    if not background:
        # The batch as one block-diagonal pattern: mesh i's rows and keys offset by i·N. Each row still
        # attends over its own list only, with the same per-row sums in the same order (bit-identical
        # reconstructions of 4 held-out clips, measured), in one set of sparse kernels instead of one per
        # mesh: no faster on the CPU (a VAE training step 0.58 s either way), B times fewer kernel launches
        # on a GPU, where a batch of 32 small meshes is launch-bound (not yet timed there).
        offsets = (torch.arange(b, device=index.device) * n).view(b, 1, 1)
        flat = torch.where(index >= 0, index + offsets, index).reshape(b * n, -1)
        o, _ = _listed_attention(q.reshape(b * n, c), k.reshape(b * n, c), v.reshape(b * n, c), flat,
                                 torch.log(weight.float() + HOP_BIAS_EPS).reshape(b * n, -1))
        return o.reshape(b, n, c)
    out = []
    for i in range(b):
        w = weight[i].float()
        # listed keys carry e^s·w; the 1e-9·e^s share of every key comes from the full part below
        log_w = torch.where(w > 0, torch.log(w.clamp_min(1e-30)), float("-inf"))
        o_list, lse_list = _listed_attention(q[i], k[i], v[i], index[i], log_w)
        rows = max(1, min(n, chunk_bytes // max(1, 3 * n * 4)))
        o_full = torch.empty_like(o_list)
        lse_full = torch.empty(n, device=q.device)
        for r0 in range(0, n, rows):
            sc = (q[i, r0 : r0 + rows] @ k[i].T) / math.sqrt(c)  # (rows, N)
            if key_mask is not None:
                sc = sc.masked_fill(~key_mask[i][None, :], float("-inf"))
            lse_full[r0 : r0 + rows] = torch.logsumexp(sc, dim=-1)
            o_full[r0 : r0 + rows] = torch.softmax(sc, dim=-1) @ v[i]
        mix = torch.softmax(torch.stack([lse_list, lse_full + math.log(HOP_BIAS_EPS)], -1), dim=-1)  # (N, 2)
        out.append(mix[:, :1] * torch.nan_to_num(o_list) + mix[:, 1:] * o_full)
    return torch.stack(out)


class NeighbourAttention(PreNormAttention):
    """Topology-aware single-head self-attention of frame-0 embeddings, bias ``ln(hop weight + 1e-9)``."""

    def __init__(self, dim: int):
        super().__init__(dim, dim, 2 * dim, dim)

    def initialize_weights(self) -> None:
        """Identity on the first D columns of ``to_out``, zero bias (the release's init)."""
        with torch.no_grad():
            w = self.fn.to_out.weight
            w.zero_()
            w[:, : w.shape[0]] = torch.eye(w.shape[0])
            self.fn.to_out.bias.zero_()

    def forward(
        self,
        e: torch.Tensor,
        graph: NeighbourGraph,
        valid_mask: torch.Tensor | None = None,
        mode: str = "dense",
        chunk_bytes: int = 256 << 20,
    ) -> torch.Tensor:
        """e: (B, N, D) -> (B, N, D), residual included.

        ``mode``: ``dense`` uses ``graph.dense`` (B, N, N) as the release does (every key biased, none
        excluded; with ``valid_mask`` padded keys are excluded, except a vertex's own key), or, when
        the graph holds only neighbour lists, ``sparse_official``, which gives the dense result from
        the lists; ``sparse`` attends over ``graph.index`` only.
        """
        q, k, v = self.project(e, e, e)  # (B, N, 2D) each
        if mode == "dense" and graph.dense is None:
            mode = "sparse_official"  # the same numbers from neighbour lists, O(N·k) memory
        if mode == "dense":
            bias = torch.log(graph.dense.to(q.dtype) + HOP_BIAS_EPS)  # (B, N, N)
            if valid_mask is not None:
                n = e.shape[1]
                keep = valid_mask[:, None, :] | torch.eye(n, dtype=torch.bool, device=e.device)
                bias = bias.masked_fill(~keep, float("-inf"))
            o = attention(q[:, None], k[:, None], v[:, None], bias=bias[:, None])[:, 0]
        else:
            if graph.index is None or graph.weight is None:
                raise ValueError(f"{mode} neighbour attention needs neighbour lists")
            o = sparse_neighbour_attention(
                q,
                k,
                v,
                graph.index,
                graph.weight,
                background=(mode == "sparse_official"),
                key_mask=valid_mask,
                chunk_bytes=chunk_bytes,
            )
        return e + self.fn.to_out(o)


#################################################################################
#                                   Triflow                                     #
#################################################################################


class TriflowAttention(nn.Module):
    """One attention map from the geometry stream (q, k) applied to three value streams."""

    def __init__(self, dim: int, heads: int, dim_head: int):
        super().__init__()
        inner = heads * dim_head
        self.heads = heads
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_k = nn.Linear(dim, inner, bias=False)
        self.to_v1 = nn.Linear(dim, inner, bias=False)
        self.to_v2 = nn.Linear(dim, inner, bias=False)
        self.to_v3 = nn.Linear(dim, inner, bias=False)
        self.to_out1 = nn.Linear(inner, dim)
        self.to_out2 = nn.Linear(inner, dim)
        self.to_out3 = nn.Linear(inner, dim)

    def forward(self, xq, xk, v1, v2, v3, key_mask=None):
        """xq: (B, Nq, D); xk, v1, v2, v3: (B, Nk, D); key_mask (B, Nk) -> three (B, Nq, D)."""
        h = self.heads
        q = split_heads(self.to_q(xq), h)  # (B, H, Nq, Dh)
        k = split_heads(self.to_k(xk), h)  # (B, H, Nk, Dh)
        vs = [split_heads(f(x), h) for f, x in ((self.to_v1, v1), (self.to_v2, v2), (self.to_v3, v3))]
        o = attention(q, k, torch.cat(vs, dim=-1), key_mask=key_mask)  # (B, H, Nq, 3·Dh): one map, 3 streams
        o1, o2, o3 = (merge_heads(x) for x in o.chunk(3, dim=-1))
        return self.to_out1(o1), self.to_out2(o2), self.to_out3(o3)


class TriflowAttentionBlock(nn.Module):
    """Pre-norms (query, key, three values) around :class:`TriflowAttention`."""

    def __init__(self, dim: int, heads: int, dim_head: int):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_k = nn.LayerNorm(dim)
        self.norm_v1 = nn.LayerNorm(dim)
        self.norm_v2 = nn.LayerNorm(dim)
        self.norm_v3 = nn.LayerNorm(dim)
        self.attn = TriflowAttention(dim, heads, dim_head)

    def forward(self, xq, xk, v1, v2, v3, key_mask=None):
        """Shapes as :meth:`TriflowAttention.forward`; no residual (the caller adds it)."""
        return self.attn(
            self.norm_q(xq), self.norm_k(xk), self.norm_v1(v1), self.norm_v2(v2), self.norm_v3(v3), key_mask
        )


class GEGLU(nn.Module):
    """value · gelu(gate), value = first half of the features, gate = second half."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., 2F) -> (..., F)."""
        value, gate = x.chunk(2, dim=-1)
        return value * F.gelu(gate)


def _geglu_ffn(dim: int, mult: int = 4) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, 2 * mult * dim), GEGLU(), nn.Linear(mult * dim, dim))


class TriflowFFNs(nn.Module):
    """Three independent GEGLU feed-forward networks, one per stream."""

    def __init__(self, dim: int):
        super().__init__()
        self.ffn1 = _geglu_ffn(dim)
        self.ffn2 = _geglu_ffn(dim)
        self.ffn3 = _geglu_ffn(dim)


class TriflowFeedForward(nn.Module):
    """Per-stream LayerNorm + GEGLU FFN with residuals."""

    def __init__(self, dim: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.norm3 = nn.LayerNorm(dim)
        self.ffn = TriflowFFNs(dim)

    def forward(self, x1, x2, x3):
        """Three (B, K, D) -> three (B, K, D)."""
        return (
            x1 + self.ffn.ffn1(self.norm1(x1)),
            x2 + self.ffn.ffn2(self.norm2(x2)),
            x3 + self.ffn.ffn3(self.norm3(x3)),
        )


class TriflowBlock(nn.ModuleList):
    """Triflow attention (entry 0) then Triflow FFN (entry 1), residual on all three token streams.

    A ModuleList so that parameters are named ``<block>.0.*`` / ``<block>.1.*`` as in the release.
    """

    def __init__(self, dim: int, heads: int, dim_head: int):
        super().__init__([TriflowAttentionBlock(dim, heads, dim_head), TriflowFeedForward(dim)])

    def forward(self, t0, t1, t2, xk=None, v1=None, v2=None, v3=None, key_mask=None):
        """Token streams t0, t1, t2: (B, K, D). Cross-attention to (xk, v1, v2, v3) (B, N, D) if given,
        else self-attention (q = k = v1 = t0, v2 = t1, v3 = t2). Returns three (B, K, D)."""
        attn, ffn = self[0], self[1]
        if xk is None:
            a0, a1, a2 = attn(t0, t0, t0, t1, t2, key_mask)
        else:
            a0, a1, a2 = attn(t0, xk, v1, v2, v3, key_mask)
        return ffn(t0 + a0, t1 + a1, t2 + a2)

    def forward_geometry(self, t0, xk, v1, key_mask=None):
        """Stream 0 alone of a cross-attention block: t0 (B, K, D), xk = v1 (B, N, D) -> (B, K, D).

        Equal to the first output of :meth:`forward`: the map comes from (q, k) and stream 0's value
        and FFN never see the other two streams.
        """
        blk, ffn = self[0], self[1]
        a = blk.attn
        q = split_heads(a.to_q(blk.norm_q(t0)), a.heads)
        k = split_heads(a.to_k(blk.norm_k(xk)), a.heads)
        v = split_heads(a.to_v1(blk.norm_v1(v1)), a.heads)
        t0 = t0 + a.to_out1(merge_heads(attention(q, k, v, key_mask=key_mask)))
        return t0 + ffn.ffn.ffn1(ffn.norm1(t0))
