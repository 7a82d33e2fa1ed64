"""Interim training clips built from the data engine's subjects and motions (issue 4's building blocks)
while its shard writer is not available, with vertex-clustering decimation to a CPU training budget.

A clip: a random family (round robin), subject, motion sampled at ``fps`` for T frames, the condition
mesh the same subject at another random time of the motion (or its rest pose): the misalignment the
model rectifies; silhouettes through :func:`model.data.render.render_clip_silhouettes` with a small
random yaw. Decimation clusters vertices on a grid fitted to the rest pose and averages each cluster
in every frame, so the motion stays the subject's own (averaged) motion.
"""

from __future__ import annotations

import numpy as np

from model.train.data import Clip


def cluster_decimate(rest: np.ndarray, faces: np.ndarray, max_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Grid vertex clustering of ``rest`` (N, 3) to at most ``max_vertices`` clusters.

    Returns ``(labels (N,) int64 cluster of each vertex, faces (F', 3) over clusters)``; degenerate and
    duplicate faces are dropped. The cell size grows until the cluster count fits.
    """
    n = rest.shape[0]
    if n <= max_vertices:
        return np.arange(n, dtype=np.int64), np.asarray(faces, dtype=np.int64)
    lo = rest.min(0)
    extent = float(np.ptp(rest, axis=0).max())
    cell = extent / max(4.0, 40.0 * np.sqrt(max_vertices / n))  # a first guess, coarsened until it fits
    while True:
        key = np.floor((rest - lo) / cell).astype(np.int64)
        _, labels = np.unique(key, axis=0, return_inverse=True)
        labels = labels.reshape(-1)
        if labels.max() + 1 <= max_vertices:
            break
        cell *= 1.15
    f = labels[np.asarray(faces, dtype=np.int64)]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    f = np.unique(np.sort(f, axis=1), axis=0) if len(f) else f
    return labels.astype(np.int64), f


def cluster_average(x: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Average (..., N, 3) positions per cluster -> (..., M, 3)."""
    m = int(labels.max()) + 1
    counts = np.bincount(labels, minlength=m).astype(np.float64)
    flat = x.reshape(-1, x.shape[-2], 3)
    out = np.zeros((flat.shape[0], m, 3))
    for a in range(3):
        for i in range(flat.shape[0]):
            out[i, :, a] = np.bincount(labels, weights=flat[i, :, a], minlength=m) / counts
    return out.reshape(*x.shape[:-2], m, 3)


def interim_clip(
    seed: int, frames: int = 64, image_size: int = 128, max_vertices: int = 600, fps: float = 24.0,
    rest_prob: float = 0.2, max_yaw_deg: float = 10.0,
) -> Clip:
    """One clip from the data engine's subject and motion generators (decimated to ``max_vertices``)."""
    from model.data.motions import animate, sample_motion
    from model.data.render import render_clip_silhouettes
    from model.data.subjects import FAMILIES, build_subject

    rng = np.random.default_rng([seed, 20261213])
    family = FAMILIES[seed % len(FAMILIES)]
    subject = build_subject(family, rng, target_vertices=int(rng.integers(800, 2000)))
    motion = sample_motion(subject, rng)
    t = np.arange(frames) / fps
    seq = animate(subject, motion, t)
    if rng.random() < rest_prob:
        cond = subject.vertices
    else:
        cond = animate(subject, motion, np.array([rng.uniform(0.0, 2.0 * frames / fps)]))[0]
    labels, faces = cluster_decimate(subject.vertices, subject.faces, max_vertices)
    seq_d = cluster_average(seq, labels).astype(np.float32)
    cond_d = cluster_average(cond, labels).astype(np.float32)
    yaw = float(rng.uniform(-max_yaw_deg, max_yaw_deg))
    sil = render_clip_silhouettes(seq, subject.faces, image_size, yaw_deg=yaw)  # the full-resolution subject
    name = f"interim{seed}:{family}/{subject.kind}/{motion.name}"
    return Clip(cond=cond_d, seq=seq_d, faces=faces, silhouettes=sil.astype(np.float32), name=name)
