"""R-DMesh VAE: encodes a dynamic mesh into tokens [x0 | x1 | xt] and decodes per-vertex motion.

x0 is the deterministic geometry latent of the condition mesh, x1 the Gaussian jump latent (condition
pose -> first frame), xt the Gaussian latent of the trajectories relative to the first frame.
Parameter names equal the official state dict (official-format.md §3), so released checkpoints load
strictly; the computation reproduces the release, quirks included, unless a config switch says
otherwise (``mask_padding``, ``neighbour_mode``, ``fps_random_start``).

Shapes: B batch, N vertices (padded), T frames, K tokens, D = dim, L = latent_dim, L1 = latent_dim_x1.
``pc`` is the release's (B, T+1, N, 3): frame 0 the condition mesh, frames 1..T the sequence.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from model import dmesh
from model.config import ModelConfig, VAEConfig
from model.fps import farthest_point_sampling, fill_unfilled_cyclic, replace_nonpositive
from model.layers import (
    NeighbourAttention,
    NeighbourGraph,
    PointEmbed,
    PreNormAttention,
    TrajEmbed,
    TriflowBlock,
)

LOGVAR_MIN, LOGVAR_MAX = -30.0, 20.0


#################################################################################
#                                 Outputs                                       #
#################################################################################


@dataclass
class VAEEncoding:
    """Everything the encoder computes; ``latent`` (B, K, 2L+L1) is what the DiT works on."""

    latent: torch.Tensor  # (B, K, 2L+L1) = [x0 | x1 | xt]
    x0: torch.Tensor  # (B, K, L)
    mean_x1: torch.Tensor  # (B, K, L1)
    logvar_x1: torch.Tensor  # (B, K, L1), before the clamp
    mean_xt: torch.Tensor  # (B, K, L)
    logvar_xt: torch.Tensor  # (B, K, L), before the clamp
    kl_x1: torch.Tensor  # (B,)
    kl_xt: torch.Tensor  # (B,)
    idx: torch.Tensor  # (B, K) token vertex indices used
    idx_raw: torch.Tensor  # (B, K) FPS output before replacement (-1 = unfilled)
    e0: torch.Tensor  # (B, N, D) frame-0 embedding after neighbour attention ("pc0_embed_ori")
    e0_point: torch.Tensor  # (B, N, D) point embedding before neighbour attention
    e1: torch.Tensor  # (B, N, D) jump embedding
    et: torch.Tensor  # (B, N, D) trajectory embedding


@dataclass
class VAEDecoding:
    """Decoder outputs; ``recon`` are frames 1..T (frame 0, the condition, is not reproduced)."""

    recon: torch.Tensor  # (B, T, N, 3) = recon_x1 + rel_xt
    recon_x1: torch.Tensor  # (B, N, 3) queries + jump
    rel_xt: torch.Tensor  # (B, T, N, 3) trajectories relative to frame 1


#################################################################################
#                                 The VAE                                       #
#################################################################################


class RDMeshVAE(nn.Module):
    """Triflow VAE over point embeddings with multi-hop neighbour attention and FPS tokens."""

    def __init__(self, cfg: VAEConfig):
        super().__init__()
        self.cfg = cfg
        d, L, L1 = cfg.dim, cfg.latent_dim, cfg.latent_dim_x1
        self.point_embed = PointEmbed(d)
        self.jump_embed = PointEmbed(d)
        self.traj_embed = TrajEmbed(cfg.T, d, cfg.traj_freqs)
        self.neighbor_layers = nn.ModuleList([NeighbourAttention(d) for _ in range(cfg.n_layers)])
        self.enc_blocks = nn.ModuleList([TriflowBlock(d, 1, d) for _ in range(cfg.enc_depth)])
        self.mean_fc_x0 = nn.Linear(d, L)
        self.mean_fc_x1 = nn.Linear(d, L1)
        self.logvar_fc_x1 = nn.Linear(d, L1)
        self.mean_fc_xt = nn.Linear(d, L)
        self.logvar_fc_xt = nn.Linear(d, L)
        self.proj_x0 = nn.Linear(L, d)
        self.proj_x1 = nn.Linear(L1, d)
        self.proj_xt = nn.Linear(L, d)
        self.dec_blocks = nn.ModuleList(
            [TriflowBlock(d, cfg.heads, cfg.dim_head) for _ in range(cfg.dec_depth)]
        )
        self.fc_query = nn.Linear(d, 2 * d)
        self.decoder_final_ca_x1 = PreNormAttention(2 * d, d, 2 * d, 2 * d)
        self.decoder_final_ca_xt = PreNormAttention(2 * d, d, 2 * d, 2 * d)
        self.to_outputs_x1 = nn.Linear(2 * d, 3)
        self.to_outputs_xt = nn.Linear(2 * d, cfg.output_dim)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """The release's init: PyTorch defaults, except identity-style embeddings and neighbour
        outputs (the embedding starts as the raw Fourier features; neighbour attention starts as a
        copy of its first D inner channels) and zero final cross-attention outputs (the decoder
        starts by predicting the constant output bias)."""
        self.point_embed.initialize_weights()
        self.jump_embed.initialize_weights()
        for layer in self.neighbor_layers:
            layer.initialize_weights()
        for ca in (self.decoder_final_ca_x1, self.decoder_final_ca_xt):
            nn.init.zeros_(ca.fn.to_out.weight)
            nn.init.zeros_(ca.fn.to_out.bias)

    # ------------------------------------------------------------------ encoder

    def embed_condition(
        self, cond: torch.Tensor, graph: NeighbourGraph | None, valid_mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """cond: (B, N, 3) -> (point embedding (B, N, D), after neighbour attention e0 (B, N, D))."""
        e_point = self.point_embed(cond)
        e = e_point
        if graph is not None:
            mask = valid_mask if self.cfg.mask_padding else None
            for layer in self.neighbor_layers:
                e = layer(e, graph, mask, mode=self.cfg.neighbour_mode)
        return e_point, e

    @torch.no_grad()
    def select_tokens(
        self,
        e0: torch.Tensor,
        valid_mask: torch.Tensor,
        num_tokens: int,
        fps_u: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """FPS in embedding space. e0: (B, N, D) -> (idx used (B, K), idx_raw (B, K))."""
        lengths = valid_mask.sum(-1)
        idx_raw = farthest_point_sampling(e0.float(), lengths, num_tokens)
        if self.cfg.fps_random_start:
            idx = replace_nonpositive(idx_raw, lengths, fps_u, generator)
        else:
            idx = fill_unfilled_cyclic(idx_raw, lengths)
        return idx, idx_raw

    def _encode_tokens(self, e0, e1, et, idx, valid_mask):
        """Gather K tokens and run the encoder blocks; returns token streams (B, K, D) each."""

        def gather(x):
            return x.gather(1, idx[..., None].expand(-1, -1, x.shape[-1]))

        key_mask = valid_mask if self.cfg.mask_padding else None
        t0, t1, t2 = gather(e0), gather(e1), gather(et)
        for block in self.enc_blocks:
            t0, t1, t2 = block(t0, t1, t2, xk=e0, v1=e0, v2=e1, v3=et, key_mask=key_mask)
        return t0, t1, t2

    def encode(
        self,
        pc: torch.Tensor,
        valid_mask: torch.Tensor,
        graph: NeighbourGraph | None,
        num_tokens: int | None = None,
        *,
        fps_u: torch.Tensor | None = None,
        eps_x1: torch.Tensor | None = None,
        eps_xt: torch.Tensor | None = None,
        sample_posterior: bool = True,
        generator: torch.Generator | None = None,
    ) -> VAEEncoding:
        """pc: (B, T+1, N, 3), valid_mask: (B, N) -> :class:`VAEEncoding` with K = num_tokens tokens.

        Randomness as released: FPS replacement ``fps_u`` (B, K) (else ``torch.rand`` on pc's device),
        posterior noise ``eps_x1`` then ``eps_xt`` (else ``torch.randn`` on the CPU generator);
        ``sample_posterior=False`` uses the means (zero noise).
        """
        k = self.cfg.num_traj if num_tokens is None else num_tokens
        cond = pc[:, 0]  # (B, N, 3)
        jump = pc[:, 1] - pc[:, 0]  # (B, N, 3)
        traj = dmesh.flatten_trajectories(pc[:, 1:] - pc[:, 1:2])  # (B, N, 3T)
        e0_point, e0 = self.embed_condition(cond, graph, valid_mask)
        e1 = self.jump_embed(jump)
        et = self.traj_embed(traj)
        idx, idx_raw = self.select_tokens(e0, valid_mask, k, fps_u, generator)
        t0, t1, t2 = self._encode_tokens(e0, e1, et, idx, valid_mask)
        x0 = self.mean_fc_x0(t0)
        mean_x1, logvar_x1 = self.mean_fc_x1(t1), self.logvar_fc_x1(t1)
        mean_xt, logvar_xt = self.mean_fc_xt(t2), self.logvar_fc_xt(t2)
        x1, kl_x1 = _gaussian(mean_x1, logvar_x1, eps_x1, sample_posterior, generator)
        xt, kl_xt = _gaussian(mean_xt, logvar_xt, eps_xt, sample_posterior, generator)
        return VAEEncoding(
            latent=torch.cat([x0, x1, xt], dim=-1),
            x0=x0,
            mean_x1=mean_x1,
            logvar_x1=logvar_x1,
            mean_xt=mean_xt,
            logvar_xt=logvar_xt,
            kl_x1=kl_x1,
            kl_xt=kl_xt,
            idx=idx,
            idx_raw=idx_raw,
            e0=e0,
            e0_point=e0_point,
            e1=e1,
            et=et,
        )

    def encode_geometry(
        self,
        cond: torch.Tensor,
        valid_mask: torch.Tensor,
        graph: NeighbourGraph | None,
        num_tokens: int | None = None,
        *,
        fps_u: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Only the geometry stream: cond (B, N, 3) -> (x0 (B, K, L), e0 (B, N, D), idx (B, K)).

        Exact: the geometry stream never sees the jump or trajectory streams (the Triflow map comes
        from q/k of geometry), so this equals :meth:`encode`'s x0 at a third of the cost. Inference
        needs nothing else of the static encode unless the jump latent is kept fixed.
        """
        k = self.cfg.num_traj if num_tokens is None else num_tokens
        _, e0 = self.embed_condition(cond, graph, valid_mask)
        idx, _ = self.select_tokens(e0, valid_mask, k, fps_u, generator)
        key_mask = valid_mask if self.cfg.mask_padding else None
        t0 = e0.gather(1, idx[..., None].expand(-1, -1, e0.shape[-1]))  # (B, K, D)
        for block in self.enc_blocks:
            t0 = block.forward_geometry(t0, e0, e0, key_mask)
        return self.mean_fc_x0(t0), e0, idx

    # ------------------------------------------------------------------ decoder

    def decode(
        self,
        latent: torch.Tensor,
        queries: torch.Tensor,
        e0: torch.Tensor,
        token_mask: torch.Tensor | None = None,
    ) -> VAEDecoding:
        """latent: (B, K, 2L+L1), queries: (B, N, 3) frame-0 positions, e0: (B, N, D) -> VAEDecoding."""
        L, L1 = self.cfg.latent_dim, self.cfg.latent_dim_x1
        x0 = self.proj_x0(latent[..., :L])  # (B, K, D)
        x1 = self.proj_x1(latent[..., L : L + L1])  # (B, K, D)
        xt = self.proj_xt(latent[..., -L:])  # (B, K, D)
        for block in self.dec_blocks:
            x0, x1, xt = block(x0, x1, xt, key_mask=token_mask)
        q = self.fc_query(e0)  # (B, N, 2D)
        a1 = self.decoder_final_ca_x1(q, x0, x1, token_mask)  # (B, N, 2D), no residual
        at = self.decoder_final_ca_xt(q, x0, xt, token_mask)  # (B, N, 2D)
        recon_x1 = queries + self.to_outputs_x1(a1)  # (B, N, 3)
        rel_xt = dmesh.unflatten_trajectories(self.to_outputs_xt(at), self.cfg.T)  # (B, T, N, 3)
        return VAEDecoding(recon=recon_x1[:, None] + rel_xt, recon_x1=recon_x1, rel_xt=rel_xt)

    # ------------------------------------------------------------------ release forward

    def forward(
        self,
        pc: torch.Tensor,
        valid_mask: torch.Tensor,
        graph: NeighbourGraph | None,
        num_tokens: int | None = None,
        queries: torch.Tensor | None = None,
        **noise,
    ) -> dict[str, torch.Tensor]:
        """The release's full forward: pc (B, T+1, N, 3) -> dict with ``recon_pc`` (B, T, N, 3), ``kl_x1``,
        ``kl_temp`` (B,), ``idx_temp`` (B, K), ``latent``, ``pc0_embed_ori``, ``recon_x1``, ``rel_xt``."""
        enc = self.encode(pc, valid_mask, graph, num_tokens, **noise)
        dec = self.decode(enc.latent, pc[:, 0] if queries is None else queries, enc.e0)
        return {
            "recon_pc": dec.recon,
            "pc": pc,
            "kl_x1": enc.kl_x1,
            "kl_temp": enc.kl_xt,
            "idx_temp": enc.idx,
            "latent": enc.latent,
            "pc0_embed_ori": enc.e0,
            "recon_x1": dec.recon_x1,
            "rel_xt": dec.rel_xt,
        }


def _gaussian(mean, logvar, eps, sample: bool, generator):
    """Reparameterised sample and KL (mean over tokens and channels) of N(mean, exp(clamped logvar))."""
    logvar = logvar.clamp(LOGVAR_MIN, LOGVAR_MAX)
    std = torch.exp(0.5 * logvar)
    var = torch.exp(logvar)
    if eps is None and sample:
        eps = torch.randn(mean.shape, generator=generator).to(mean.device)  # CPU generator, as released
    x = mean if eps is None else mean + std * eps.to(mean)
    kl = 0.5 * torch.mean(mean.pow(2) + var - 1.0 - logvar, dim=[1, 2])
    return x, kl


#################################################################################
#                           Graphs for a padded batch                           #
#################################################################################


def build_graph(
    faces: torch.Tensor | Sequence[np.ndarray],
    n_vertices: int,
    valid_length: torch.Tensor | Sequence[int],
    mode: str,
    num_hops: int,
    alpha: float,
    dense_limit: int = 8192,
) -> NeighbourGraph:
    """Multi-hop graph of a padded batch for ``mode`` (``dense`` or a sparse mode).

    faces: (B, F, 3) padded with −1 rows, or a list of per-mesh (F_i, 3); valid_length: (B,).
    Dense: the release's (B, N, N) hop matrix, or past ``dense_limit`` vertices the neighbour lists
    (the dense mode then computes the same numbers from them in O(N·k) memory); sparse modes:
    padded neighbour lists (B, N, k).
    """
    lengths = [int(x) for x in (valid_length.tolist() if torch.is_tensor(valid_length) else valid_length)]
    if torch.is_tensor(faces):
        per_mesh = [f[(f >= 0).all(-1)].numpy() for f in faces]
    else:
        per_mesh = [np.asarray(f) for f in faces]
    lists = [dmesh.neighbour_lists(f, n, num_hops, alpha) for f, n in zip(per_mesh, lengths, strict=True)]
    index, weight = dmesh.pad_neighbour_lists(lists, n_max=n_vertices)
    if mode == "dense" and n_vertices <= dense_limit:
        # equal to hop_matrix_dense(adjacency_dense(...)) (tested), without its O(N³) matrix products
        return NeighbourGraph(dense=dmesh.neighbour_lists_to_dense(index, weight, n_vertices))
    return NeighbourGraph(index=index, weight=weight)


#################################################################################
#                                   Losses                                      #
#################################################################################


def vae_loss(
    pc: torch.Tensor,
    valid_mask: torch.Tensor,
    out: dict[str, torch.Tensor],
    *,
    per_instance: bool = True,
    sep_rec_loss: bool = True,
    alpha_recon_x1: float = 0.1,
    alpha_kl: float = 1e-6,
) -> dict[str, torch.Tensor]:
    """The release's VAE loss (Euclidean distances, not squared, masked by ``valid_mask``).

    pc: (B, T+1, N, 3); out: :meth:`RDMeshVAE.forward`'s dict. Returns scalars ``loss``, ``loss_rec``,
    ``loss_rec_global``, ``loss_x1``, ``loss_xt``, ``kl_x1``, ``kl_xt``. ``per_instance`` averages
    per-sample means; otherwise distances are pooled over the batch.
    """
    m = valid_mask.float()  # (B, N)
    t = pc.shape[1] - 1
    d_x1 = (out["recon_x1"] - pc[:, 1]).norm(dim=-1)  # (B, N)
    d_xt = (out["rel_xt"] - (pc[:, 1:] - pc[:, 1:2])).norm(dim=-1)  # (B, T, N)
    d_rec = (out["recon_pc"] - pc[:, 1:]).norm(dim=-1)  # (B, T, N)
    if per_instance:
        n = m.sum(-1)  # (B,)
        loss_x1 = ((d_x1 * m).sum(-1) / n).mean()
        loss_xt = ((d_xt * m[:, None]).sum((-1, -2)) / (n * t)).mean()
        loss_rec_global = ((d_rec * m[:, None]).sum((-1, -2)) / (n * t)).mean()
    else:
        n = m.sum()
        loss_x1 = (d_x1 * m).sum() / n
        loss_xt = (d_xt * m[:, None]).sum() / (n * t)
        loss_rec_global = (d_rec * m[:, None]).sum() / (n * t)
    loss_rec = alpha_recon_x1 * loss_x1 + loss_xt if sep_rec_loss else loss_rec_global
    kl_x1, kl_xt = out["kl_x1"].mean(), out["kl_temp"].mean()
    return {
        "loss": loss_rec + alpha_kl * (kl_xt + kl_x1),
        "loss_rec": loss_rec,
        "loss_rec_global": loss_rec_global,
        "loss_x1": loss_x1,
        "loss_xt": loss_xt,
        "kl_x1": kl_x1,
        "kl_xt": kl_xt,
    }


#################################################################################
#                                  Presets                                      #
#################################################################################


def vae_from_config(cfg: ModelConfig | VAEConfig) -> RDMeshVAE:
    """Build the VAE of a model config (or a bare VAE config)."""
    return RDMeshVAE(cfg.vae if isinstance(cfg, ModelConfig) else cfg)


def RDMeshVAE_official() -> RDMeshVAE:  # noqa: N802 - preset constructor, DiT style
    """The released VAE (54.5 M parameters)."""
    from model.config import official

    return RDMeshVAE(official().vae)


def RDMeshVAE_small() -> RDMeshVAE:  # noqa: N802
    """The CPU default VAE."""
    from model.config import small

    return RDMeshVAE(small().vae)
