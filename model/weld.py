"""Welding identical vertices (UV seams, split normals): numpy and scipy only, so light processes can use it.

The upload checker of the service runs ``worker.meshio.load_mesh`` and must not import torch;
``model.dmesh`` re-exports these names.

"Identical" is up to the file's own rounding. Exporters often store the two copies of a seam vertex one or
two float32 steps apart. Welded by exact value only, such a seam splits the mesh for the model and the
refinement, and the halves move apart. Train-asset ``kenney_mini_male_a.glb`` has 115 such pairs, at most
2.5e-7 of its diagonal apart. Animated by the bundled model to the bundled robot video, they opened up to
2.8 % of the diagonal (mean 0.5 %) with the model alone and 12.5 % (mean 3.3 %) with ``refine fast``
(session 30).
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


#: Vertices closer than this fraction of the bounding box's diagonal are welded as well as exactly equal ones
#: (or closer than :data:`WELD_ULPS` float32 steps of the largest coordinate, for a mesh far from the origin).
#: float32 rounding of a mesh of size 1 near the origin is about 6e-8 of it.
WELD_TOLERANCE = 1e-6
WELD_ULPS = 4


def weld_radius(vertices: np.ndarray, tolerance: float = WELD_TOLERANCE) -> float:
    """The distance within which :func:`weld` merges vertices (N, 3): ``tolerance`` of the bounding box's
    diagonal, or :data:`WELD_ULPS` float32 steps of the largest absolute coordinate if that is larger; 0 when
    ``tolerance`` is 0 (exact welding only)."""
    v = np.asarray(vertices, dtype=np.float64)
    v = v[np.isfinite(v).all(axis=1)]
    if tolerance <= 0 or len(v) < 2:
        return 0.0
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    return max(tolerance * diag, WELD_ULPS * float(np.finfo(np.float32).eps) * float(np.abs(v).max()))


def weld(vertices: np.ndarray, faces: np.ndarray,
         tolerance: float = WELD_TOLERANCE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weld vertices with equal coordinates (UV seams, split normals) for the model.

    vertices: (N, 3) float; faces: (F, 3) int indices into ``vertices``.
    Returns ``(welded_vertices (M, 3), welded_faces (F', 3) int64, inverse (N,) int64)`` where
    ``welded_vertices[inverse]`` is ``vertices`` to within :func:`weld_radius` (exactly with ``tolerance=0``):
    every vertex closer than that to another is welded to it (through each vertex's nearest ones within that
    distance, transitively: :func:`_weld_near`), a group at its first occurrence's position. Welded vertices
    keep the order of their first occurrence, faces keep their order and orientation, and faces that become
    degenerate (a repeated index) are dropped. Equality is by value (``-0.0 == 0.0``; NaN never welds).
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
    radius = weld_radius(welded_vertices, tolerance)
    if radius > 0:
        welded_vertices, inverse = _weld_near(welded_vertices, inverse, radius)
    welded_faces = inverse[f]
    welded_faces = welded_faces[non_degenerate(welded_faces)]
    return welded_vertices, welded_faces, inverse


#: Neighbours each vertex is linked to in :func:`_weld_near` (besides itself): bounded memory where many distinct
#: vertices crowd within the radius (a broken file), while a seam's copies are 2-6 to a position.
_NEAR_LINKS = 8


def _weld_near(v: np.ndarray, inverse: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge the vertices ``v`` (M, 3, distinct, in first-occurrence order) closer than ``radius`` (the connected
    groups of each vertex's :data:`_NEAR_LINKS` nearest within it) -> (the merged vertices, ``inverse`` mapped
    onto them), each group at its first member."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    finite = np.flatnonzero(np.isfinite(v).all(axis=1))
    k = min(_NEAR_LINKS + 1, len(finite))
    dist, nearest = cKDTree(v[finite]).query(v[finite], k=k, distance_upper_bound=radius)
    near = np.isfinite(dist.reshape(len(finite), k)) & (np.arange(k) > 0)
    if not near.any():
        return v, inverse
    m = len(v)
    a = finite[np.nonzero(near)[0]]
    b = finite[nearest.reshape(len(finite), k)[near]]
    n_groups, label = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(m, m)), directed=False)
    first = np.full(n_groups, m, dtype=np.int64)
    np.minimum.at(first, label, np.arange(m))  # v is in first-occurrence order: a group's smallest index
    rank = np.empty(n_groups, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(n_groups)
    return v[np.sort(first)], rank[label][inverse]
