"""Welding identical vertices (UV seams, split normals): numpy only, so light processes can use it.

The upload checker of the service runs ``worker.meshio.load_mesh`` and must not import torch;
``model.dmesh`` re-exports these names.
"""

from __future__ import annotations

import numpy as np


def _check_faces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    faces = np.asarray(faces)
    if faces.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be integers, got {faces.dtype}")
    faces = faces.astype(np.int64, copy=False)
    if faces.min() < 0 or faces.max() >= n_vertices:
        raise ValueError(f"face indices must lie in [0, {n_vertices}), got [{faces.min()}, {faces.max()}]")
    return faces


def non_degenerate(faces: np.ndarray) -> np.ndarray:
    """Mask (F,) of the faces whose three vertex indices differ."""
    return (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])


def weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weld vertices with exactly equal coordinates (UV seams, split normals) for the model.

    vertices: (N, 3) float; faces: (F, 3) int indices into ``vertices``.
    Returns ``(welded_vertices (M, 3), welded_faces (F', 3) int64, inverse (N,) int64)`` where
    ``welded_vertices[inverse] == vertices``. Welded vertices keep the order of their first occurrence,
    faces keep their order and orientation, and faces that become degenerate (a repeated index) are
    dropped. Equality is by value (``-0.0 == 0.0``; NaN never welds).
    """
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (N, 3), got {v.shape}")
    n = v.shape[0]
    f = _check_faces(faces, n)
    if n == 0:
        return v.copy(), f.copy(), np.zeros(0, dtype=np.int64)
    order = np.lexsort(v.T[::-1])  # stable: equal rows stay in ascending original index
    sv = v[order]
    starts = np.ones(n, dtype=bool)
    starts[1:] = np.any(sv[1:] != sv[:-1], axis=1)
    group = np.cumsum(starts) - 1  # group id of each sorted row
    first = order[starts]  # original index of each group's first occurrence
    rank = np.empty(first.shape[0], dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.shape[0])
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = rank[group]
    welded_vertices = v[np.sort(first)]
    welded_faces = inverse[f]
    welded_faces = welded_faces[non_degenerate(welded_faces)]
    return welded_vertices, welded_faces, inverse
