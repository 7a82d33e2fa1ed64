"""Clips, the protocol of clip sources, misalignment simulation and the paper's filters.

A :class:`Clip` is one training sample before rendering: a target sequence ``seq`` (T, N, 3), the
condition mesh ``cond`` (N, 3) sharing its topology, faces, and what made it. A *clip source*
(:class:`ClipSource`) turns a random generator into a few clips of one subject; the procedural
families (:mod:`model.data.procedural`) and the real animated assets (``worker/assets.py``, which
may read files) both implement it, so the generation driver mixes them without knowing either.

Misalignment (the paper conditions on a frame other than the first): the condition pose is
``first`` (aligned), a random ``frame`` of a longer clip, the ``rest`` / T-pose, or a frame of
``other_motion`` of the same subject; :data:`CONDITION_KINDS` gives the default probabilities.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

__all__ = [
    "CONDITION_KINDS",
    "Clip",
    "ClipSource",
    "check_clip",
    "choose_condition",
    "jump_magnitude",
    "motion_magnitude",
    "normalise_clip",
]

#: Default probabilities of the condition kinds.
CONDITION_KINDS: dict[str, float] = {"first": 0.1, "frame": 0.45, "rest": 0.25, "other_motion": 0.2}


@dataclass
class Clip:
    """One sample: ``seq`` (T, N, 3), ``cond`` (N, 3), ``faces`` (F, 3); coordinates in the subject frame."""

    seq: np.ndarray
    cond: np.ndarray
    faces: np.ndarray
    family: str  # procedural family, or "real"
    kind: str  # procedural kind, or the asset's category
    motion: str  # motion name, or the clip name
    condition: str  # one of CONDITION_KINDS
    meta: dict[str, Any] = field(default_factory=dict)


class ClipSource(Protocol):
    """Anything that makes clips: ``clips(rng, n_frames, fps)`` -> a few clips of one subject."""

    name: str

    def clips(self, rng: np.random.Generator, n_frames: int, fps: float) -> list[Clip]: ...


def choose_condition(rng: np.random.Generator, probs: dict[str, float] | None = None,
                     available: tuple[str, ...] = tuple(CONDITION_KINDS)) -> str:
    """Draw a condition kind among ``available`` with ``probs`` (renormalised)."""
    p = CONDITION_KINDS if probs is None else probs
    kinds = [k for k in p if k in available and p[k] > 0]
    w = np.array([p[k] for k in kinds], dtype=np.float64)
    return str(rng.choice(kinds, p=w / w.sum()))


def normalise_clip(cond: np.ndarray, seq: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Dual-centre normalisation (DESIGN §3, the ``training`` variant): -> (cond_n, seq_n, {centres, scale}).

    Same arithmetic as :func:`model.dmesh.normalise` in float64; stored clips are in these units,
    so normalising them again is the identity (up to the 1e-8 floor).
    """
    c0 = cond.mean(axis=0)
    s0 = seq[0].mean(axis=0)
    v_max = max(0.1, float(np.abs(cond - c0).max()) + 1e-8)
    return (cond - c0) / v_max, (seq - s0) / v_max, {"cond_centre": c0.tolist(), "seq_centre": s0.tolist(),
                                                      "scale": v_max}


def jump_magnitude(cond_n: np.ndarray, seq_n: np.ndarray) -> tuple[float, float]:
    """(mean, max) over vertices of |seq[0] - cond| in normalised units (the jump offset ΔJ)."""
    d = np.linalg.norm(seq_n[0] - cond_n, axis=-1)
    return float(d.mean()), float(d.max())


def motion_magnitude(seq_n: np.ndarray) -> tuple[float, float]:
    """(mean, max) over vertices and frames of |seq[t] - seq[0]| in normalised units (the trajectories)."""
    x = (seq_n - seq_n[:1]).astype(np.float32)
    d = np.sqrt(np.einsum("tni,tni->tn", x, x))
    return float(d.mean()), float(d.max())


def check_clip(
    clip: Clip, seq_n: np.ndarray, max_vertices: int = 8191, max_face_ratio: float = 2.5,
    min_displacement: float = 0.01, motion_max: float | None = None,
) -> str | None:
    """The paper's filters; returns why the clip is rejected, or None.

    ``< 8,192`` vertices, faces / vertices ``< 2.5``, finite coordinates, and not static: the largest
    displacement from the first frame (normalised units) must reach ``min_displacement``.
    """
    n = clip.seq.shape[1]
    if not (np.isfinite(clip.seq).all() and np.isfinite(clip.cond).all()):
        return "non_finite"
    if n > max_vertices:
        return "too_many_vertices"
    if n < 3 or clip.faces.shape[0] == 0:
        return "empty"
    if clip.faces.shape[0] / n >= max_face_ratio:
        return "face_ratio"
    if (motion_magnitude(seq_n)[1] if motion_max is None else motion_max) < min_displacement:
        return "static"
    return None
