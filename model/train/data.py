"""Training items: clips (a condition mesh, its target motion and its framed silhouettes) prepared once
(dual-centre normalised, neighbour lists built, silhouettes pooled) and collated into padded batches.

A :class:`Clip` is what any source yields (the synthetic data engine's shards, or :func:`toy_clip`
for tests); :func:`prepare_clip` turns it into the model's input space with the same code path as
inference (:mod:`model.dmesh`); :func:`collate` pads a list of prepared clips to one batch.

Shapes: T frames, N vertices, F faces, S silhouette side, s pooled side, B batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from model import dmesh
from model.config import ModelConfig
from model.layers import NeighbourGraph
from model.silhouette import render_framed_silhouettes

#################################################################################
#                                   Clips                                       #
#################################################################################


@dataclass
class Clip:
    """One training example in world coordinates (glTF axes, metres)."""

    cond: np.ndarray  # (N, 3) condition mesh (a pose other than frame 0 when misaligned)
    seq: np.ndarray  # (T, N, 3) target motion
    faces: np.ndarray  # (F, 3) int
    silhouettes: np.ndarray  # (T, S, S) framed masks in [0, 1] (float32 or uint8 = value·255)
    name: str = ""


@dataclass
class PreparedClip:
    """A clip in the model's space: normalised, with its graph and pooled silhouettes (compact types)."""

    pc: torch.Tensor  # (T+1, N, 3) float32: [cond_n, seq_n]
    faces: np.ndarray  # (F, 3) int64
    nbr_index: torch.Tensor  # (N, k) int32 neighbour lists (−1 padded)
    nbr_weight: torch.Tensor  # (N, k) float16
    pooled: torch.Tensor  # (T, s, s) uint8 pooled silhouettes ·255
    name: str = ""

    @property
    def n_vertices(self) -> int:
        return int(self.pc.shape[1])


def pool_silhouettes(silhouettes: np.ndarray, pool: int) -> np.ndarray:
    """(T, S, S) masks (float in [0, 1] or uint8) -> (T, S/pool, S/pool) float32 area averages."""
    m = np.asarray(silhouettes)
    m = m.astype(np.float32) / 255.0 if m.dtype == np.uint8 else m.astype(np.float32)
    t, s, _ = m.shape
    return m.reshape(t, s // pool, pool, s // pool, pool).mean(axis=(2, 4))


def prepare_clip(clip: Clip, cfg: ModelConfig, pool: int) -> PreparedClip:
    """Normalise (the preset's variant), build the sparse neighbour lists and pool the silhouettes."""
    if clip.seq.shape[0] != cfg.T:
        raise ValueError(f"clip {clip.name!r} has {clip.seq.shape[0]} frames, the preset needs {cfg.T}")
    if clip.silhouettes.shape != (cfg.T, cfg.image_size, cfg.image_size):
        raise ValueError(f"clip {clip.name!r}: silhouettes {clip.silhouettes.shape} do not fit the preset")
    cond = np.asarray(clip.cond, dtype=np.float32)
    seq = np.asarray(clip.seq, dtype=np.float32)
    cond_n, seq_n, _ = dmesh.normalise(cond, seq, variant=cfg.normalisation)
    faces = np.asarray(clip.faces, dtype=np.int64)
    index, weight = dmesh.neighbour_lists(faces, cond.shape[0], cfg.num_hops, cfg.alpha_hops)
    pooled = pool_silhouettes(clip.silhouettes, pool)
    return PreparedClip(
        pc=torch.from_numpy(np.concatenate([cond_n[None], seq_n], axis=0)),
        faces=faces,
        nbr_index=torch.from_numpy(index.astype(np.int32)),
        nbr_weight=torch.from_numpy(weight.astype(np.float16)),
        pooled=torch.from_numpy(np.round(pooled * 255.0).astype(np.uint8)),
        name=clip.name,
    )


def pooled_condition(items: Sequence[PreparedClip], image_size: int, pool: int) -> torch.Tensor:
    """The condition meshes' own framed silhouettes, pooled: (n, s, s) float32 in [0, 1] (the input of an
    encoder with ``cond_image``; :func:`model.video.condition_silhouette`, as at inference)."""
    from model.video import condition_silhouette

    out = [pool_silhouettes(condition_silhouette(it.pc[0].numpy(), it.faces, image_size)[None], pool)[0]
           for it in items]
    return torch.from_numpy(np.stack(out)) if out else torch.zeros(0, image_size // pool, image_size // pool)


#################################################################################
#                                   Batches                                     #
#################################################################################


@dataclass
class Batch:
    """A padded batch of prepared clips."""

    pc: torch.Tensor  # (B, T+1, N, 3)
    valid_mask: torch.Tensor  # (B, N) bool
    graph: NeighbourGraph  # sparse lists (B, N, k)
    pooled: torch.Tensor  # (B, T, s, s) float32 in [0, 1]
    names: list[str]

    @property
    def cond(self) -> torch.Tensor:
        return self.pc[:, 0]

    @property
    def seq(self) -> torch.Tensor:
        return self.pc[:, 1:]


def collate(items: Sequence[PreparedClip]) -> Batch:
    """Pad vertices (zeros, validity mask) and neighbour lists (−1 / 0) to the batch maximum."""
    pc, valid = dmesh.pad_vertices([it.pc for it in items])
    index, weight = dmesh.pad_neighbour_lists(
        [(it.nbr_index.long(), it.nbr_weight.float()) for it in items], n_max=pc.shape[2]
    )
    pooled = torch.stack([it.pooled for it in items]).float() / 255.0
    return Batch(pc, valid, NeighbourGraph(index=index, weight=weight), pooled, [it.name for it in items])


#################################################################################
#                         Toy clips (tests, smoke runs)                         #
#################################################################################


def _tube(rows: int, cols: int, length: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed-side tube along +Y: (rows·cols, 3) vertices, (F, 3) faces."""
    y = np.linspace(0.0, length, rows)
    a = np.linspace(0.0, 2 * np.pi, cols, endpoint=False)
    r = radius * (1.0 - 0.4 * (y / length))[:, None]
    v = np.stack([r * np.cos(a)[None], np.broadcast_to(y[:, None], (rows, cols)), r * np.sin(a)[None]], -1)
    idx = np.arange(rows * cols).reshape(rows, cols)
    nxt = np.roll(idx, -1, axis=1)
    f1 = np.stack([idx[:-1], nxt[:-1], nxt[1:]], -1).reshape(-1, 3)
    f2 = np.stack([idx[:-1], nxt[1:], idx[1:]], -1).reshape(-1, 3)
    return v.reshape(-1, 3), np.concatenate([f1, f2]).astype(np.int64)


def _bend(rest: np.ndarray, length: float, angle: float, twist: float, sway: float) -> np.ndarray:
    """Bend a +Y tube in the XY plane by ``angle`` (radians over its length), twist it, sway it."""
    y = rest[:, 1]
    k = angle / length
    th = k * y
    x0 = rest[:, 0] * np.cos(twist * y / length) - rest[:, 2] * np.sin(twist * y / length)
    z0 = rest[:, 0] * np.sin(twist * y / length) + rest[:, 2] * np.cos(twist * y / length)
    if abs(k) < 1e-6:
        cx, cy = x0, y
    else:
        rad = 1.0 / k
        cx = rad - (rad - x0) * np.cos(th)
        cy = (rad - x0) * np.sin(th)
    return np.stack([cx + sway, cy, z0], -1)


def toy_clip(seed: int, frames: int = 64, image_size: int = 128, rows: int = 12, cols: int = 10) -> Clip:
    """A bending, twisting, swaying tube; the condition is the pose of a random other time (misaligned)."""
    rng = np.random.default_rng(seed)
    length, radius = rng.uniform(0.8, 1.6), rng.uniform(0.1, 0.25)
    rest, faces = _tube(rows, cols, length, radius)
    amp, freq, phase = rng.uniform(0.3, 1.5), rng.uniform(0.5, 2.0), rng.uniform(0, 2 * np.pi)
    tw, sw = rng.uniform(-1.0, 1.0), rng.uniform(0.0, 0.3)

    def pose(t: float) -> np.ndarray:
        w = 2 * np.pi * freq * t + phase
        return _bend(rest, length, amp * np.sin(w), tw * np.cos(w), sw * np.sin(0.5 * w))

    times = np.arange(frames) / frames
    seq = np.stack([pose(t) for t in times]).astype(np.float32)
    cond = pose(rng.uniform(0, 1)).astype(np.float32)
    sil = render_framed_silhouettes(seq, faces, image_size, oversample=2).masks
    return Clip(cond=cond, seq=seq, faces=faces, silhouettes=sil.astype(np.float32), name=f"toy{seed}")
