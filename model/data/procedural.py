"""The procedural clip source: a random subject of one family, then several motions of it.

One subject gives ``clips_per_subject`` clips (meshing is the costly step; motions are cheap), each
a window of a longer motion so that the condition can be another frame of it (misalignment).
"""

from __future__ import annotations

import numpy as np

from model.data.clips import Clip, choose_condition
from model.data.motions import animate, sample_motion
from model.data.subjects import FAMILIES, build_subject

__all__ = ["ProceduralSource", "procedural_sources"]


class ProceduralSource:
    """Clips of random subjects of one family (a :class:`model.data.clips.ClipSource`)."""

    def __init__(self, family: str, clips_per_subject: tuple[int, int] = (4, 8), max_vertices: int = 8000,
                 condition_probs: dict[str, float] | None = None) -> None:
        if family not in FAMILIES:
            raise ValueError(f"unknown family {family!r}")
        self.name = family
        self.family = family
        self.clips_per_subject = clips_per_subject
        self.max_vertices = max_vertices
        self.condition_probs = condition_probs

    def clips(self, rng: np.random.Generator, n_frames: int, fps: float) -> list[Clip]:
        subject = build_subject(self.family, rng, max_vertices=self.max_vertices)
        lo, hi = self.clips_per_subject
        out = []
        for _ in range(int(rng.integers(lo, hi + 1))):
            motion = sample_motion(subject, rng)
            # the window is part of a longer clip (length frames); only the frames used are evaluated
            length = n_frames + int(rng.integers(n_frames // 2, 2 * n_frames + 1))
            t0 = rng.uniform(0.0, 4.0)
            start = int(rng.integers(0, length - n_frames + 1))
            seq = animate(subject, motion, t0 + (start + np.arange(n_frames)) / fps)
            condition = choose_condition(rng, self.condition_probs)
            meta = {"subject_vertices": subject.n_vertices, "window_start": start, "clip_frames": length}
            if condition == "first":
                cond = seq[0]
            elif condition == "frame":
                j = int(rng.integers(0, length - 1))
                j = j + 1 if j >= start else j  # any frame but the window's first
                cond = animate(subject, motion, np.array([t0 + j / fps]))[0]
                meta["cond_frame"] = j
            elif condition == "rest":
                cond = subject.vertices
            else:
                other = sample_motion(subject, rng)
                cond = animate(subject, other, np.array([rng.uniform(0.0, 6.0)]))[0]
                meta["cond_motion"] = other.name
            out.append(Clip(seq=seq, cond=np.array(cond), faces=subject.faces, family=self.family, kind=subject.kind,
                            motion=motion.name, condition=condition, meta=meta))
        return out


def procedural_sources(condition_probs: dict[str, float] | None = None) -> dict[str, ProceduralSource]:
    """One source per family, keyed by family name."""
    return {f: ProceduralSource(f, condition_probs=condition_probs) for f in FAMILIES}
