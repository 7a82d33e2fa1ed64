"""Implicit shapes for procedural subjects: SDF primitives bound to bones, smooth union, marching cubes.

A subject's body is a smooth union of tapered capsules, ellipsoids and rounded boxes, each attached to
one joint. The surface is meshed by marching cubes (scikit-image) at a grid spacing chosen for a
target vertex count, oriented outward, and skinned with smooth weights: a vertex's weight on a bone
is the soft-min share of the primitives of that bone, ``exp(-d_i / tau)``, so vertices deep in one
part follow it rigidly and vertices where parts blend share their motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skimage.measure import marching_cubes

__all__ = [
    "Primitive",
    "capsule",
    "ellipsoid",
    "mesh_primitives",
    "orient_outward",
    "round_box",
    "skin_weights",
    "union_sdf",
]


@dataclass(frozen=True)
class Primitive:
    """One SDF primitive. ``kind``: ``capsule`` (a, b, ra, rb), ``ellipsoid`` or ``box`` (centre, radii, rot)."""

    kind: str
    bone: int
    a: np.ndarray  # capsule start / ellipsoid or box centre
    b: np.ndarray  # capsule end (unused otherwise)
    radii: np.ndarray  # capsule (ra, rb, 0); ellipsoid semi-axes; box half extents
    rot: np.ndarray  # (3, 3) local -> world (ellipsoid, box)
    rounding: float = 0.0  # box corner radius

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if self.kind == "capsule":
            r = float(max(self.radii[0], self.radii[1]))
            return np.minimum(self.a, self.b) - r, np.maximum(self.a, self.b) + r
        ext = np.abs(self.rot) @ self.radii
        return self.a - ext, self.a + ext

    def thickness(self) -> float:
        """The smallest full width of the primitive."""
        if self.kind == "capsule":
            return 2.0 * float(min(self.radii[0], self.radii[1]))
        return 2.0 * float(self.radii.min())

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Signed distance (approximate away from the surface) of points (P, 3) -> (P,)."""
        if self.kind == "capsule":
            ba = self.b - self.a
            pa = p - self.a
            h = np.clip(pa @ ba / max(float(ba @ ba), 1e-12), 0.0, 1.0)
            r = self.radii[0] + (self.radii[1] - self.radii[0]) * h
            return np.linalg.norm(pa - h[:, None] * ba, axis=1) - r
        q = (p - self.a) @ self.rot  # world -> local
        if self.kind == "ellipsoid":
            k0 = np.linalg.norm(q / self.radii, axis=1)
            k1 = np.linalg.norm(q / (self.radii * self.radii), axis=1)
            return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)
        if self.kind == "box":
            d = np.abs(q) - (self.radii - self.rounding)
            outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
            return outside + np.minimum(d.max(axis=1), 0.0) - self.rounding
        raise ValueError(f"unknown primitive kind {self.kind!r}")


def capsule(bone: int, a, b, ra: float, rb: float | None = None) -> Primitive:
    """A capsule from ``a`` to ``b`` with end radii ``ra`` and ``rb`` (tapered when they differ)."""
    rb = ra if rb is None else rb
    return Primitive("capsule", bone, np.asarray(a, float), np.asarray(b, float), np.array([ra, rb, 0.0]), np.eye(3))


def ellipsoid(bone: int, centre, radii, rot: np.ndarray | None = None) -> Primitive:
    return Primitive("ellipsoid", bone, np.asarray(centre, float), np.zeros(3), np.asarray(radii, float),
                     np.eye(3) if rot is None else np.asarray(rot, float))


def round_box(bone: int, centre, half, rounding: float, rot: np.ndarray | None = None) -> Primitive:
    half = np.asarray(half, float)
    return Primitive("box", bone, np.asarray(centre, float), np.zeros(3), half,
                     np.eye(3) if rot is None else np.asarray(rot, float), float(min(rounding, half.min() * 0.99)))


def _distances(prims: list[Primitive], p: np.ndarray) -> np.ndarray:
    return np.stack([pr.sdf(p) for pr in prims], axis=1)  # (P, M)


def union_sdf(d: np.ndarray, blend: float) -> np.ndarray:
    """Smooth (exponential, order-free) union of per-primitive distances (P, M) -> (P,); ``blend`` 0 = min."""
    m = d.min(axis=1)
    if blend <= 0:
        return m
    return m - blend * np.log(np.exp(-(d - m[:, None]) / blend).sum(axis=1))


def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flip every face when the signed volume of the (closed) mesh is negative."""
    v = vertices[faces]
    vol = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0
    return faces if vol >= 0 else faces[:, ::-1].copy()


def _march(prims: list[Primitive], blend: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of the smooth union on a grid of spacing ``h``.

    Each primitive is evaluated only inside its own bounds grown by a margin (its soft-min share
    ``exp(-d / blend)`` is negligible beyond ``6·blend``), so the cost follows the primitives' volume,
    not the grid's.
    """
    blend = max(blend, 1e-4 * h)
    margin = 6.0 * blend + 2.0 * h
    lo = np.min([p.bounds()[0] for p in prims], axis=0) - margin - h
    hi = np.max([p.bounds()[1] for p in prims], axis=0) + margin + h
    shape = np.maximum(np.ceil((hi - lo) / h).astype(int) + 1, 3)
    acc = np.zeros(tuple(shape))
    for pr in prims:
        plo, phi = pr.bounds()
        i0 = np.clip(np.floor((plo - margin - lo) / h).astype(int), 0, shape - 1)
        i1 = np.clip(np.ceil((phi + margin - lo) / h).astype(int) + 1, 1, shape)
        axes = [lo[a] + h * np.arange(i0[a], i1[a]) for a in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        d = pr.sdf(pts).reshape(tuple(i1 - i0))
        acc[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]] += np.exp(np.minimum(-d / blend, 600.0))
    with np.errstate(divide="ignore"):
        vol = np.where(acc > 0, -blend * np.log(acc), margin)
    if vol.min() >= 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    verts, faces, _, _ = marching_cubes(vol.astype(np.float32), level=0.0, spacing=(h, h, h))
    return verts.astype(np.float64) + lo, faces.astype(np.int64)


def _drop_small_components(vertices: np.ndarray, faces: np.ndarray, min_share: float) -> tuple[np.ndarray, np.ndarray]:
    """Remove connected components with fewer than ``min_share`` of the vertices (meshing specks)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = vertices.shape[0]
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, label = connected_components(g, directed=False)
    counts = np.bincount(label)
    keep_v = counts[label] >= min_share * n
    if keep_v.all():
        return vertices, faces
    keep_f = keep_v[faces[:, 0]]
    remap = np.cumsum(keep_v) - 1
    return vertices[keep_v], remap[faces[keep_f]]


def _clean(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop faces with a repeated index, then unused vertices (sliver faces are kept: the surface stays closed)."""
    f = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    used = np.zeros(vertices.shape[0], dtype=bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[f]


def mesh_primitives(
    prims: list[Primitive], blend: float, target_vertices: int, max_vertices: int = 8000,
    min_vertices: int = 500,
) -> tuple[np.ndarray, np.ndarray]:
    """Mesh the smooth union of ``prims`` with about ``target_vertices`` vertices -> (V (N,3), F (F,3)).

    A coarse pass measures the surface; the grid spacing is then scaled so the vertex count
    (which grows as 1 / spacing²) lands near the target, and refined until it lies within
    [min_vertices, max_vertices].
    """
    lo = np.min([p.bounds()[0] for p in prims], axis=0)
    hi = np.max([p.bounds()[1] for p in prims], axis=0)
    extent = float((hi - lo).max())
    # the grid must resolve thin parts (wings, sheets) or they fall apart into holes; features thinner
    # than 3% of the extent are decorations and may vanish
    h_max = max(min(p.thickness() for p in prims), 0.03 * extent) / 1.6
    h = min(extent / 24.0, h_max)
    v, f = _march(prims, blend, h)
    for _ in range(6):
        if v.shape[0] == 0:
            h *= 0.5
        else:
            h_new = min(h * float(np.sqrt(v.shape[0] / target_vertices)), h_max)
            if abs(h_new - h) < 0.03 * h and min_vertices <= v.shape[0] <= max_vertices:
                break
            h = h_new
        v, f = _march(prims, blend, h)
        v, f = _drop_small_components(v, f, 0.01) if v.shape[0] else (v, f)
        if abs(v.shape[0] - target_vertices) < 0.15 * target_vertices and v.shape[0] <= max_vertices:
            break
        target_vertices = int(np.clip(target_vertices, min_vertices * 1.1, max_vertices * 0.9))
    v, f = _clean(v, f)
    return v, orient_outward(v, f)


def skin_weights(
    prims: list[Primitive], vertices: np.ndarray, n_joints: int, tau: float, k: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Smooth LBS weights: (joint_idx (N, k) int64, weights (N, k) float64 summing to 1)."""
    d = _distances(prims, vertices)  # (N, M)
    w = np.exp(-(d - d.min(axis=1, keepdims=True)) / max(tau, 1e-9))
    bones = np.array([p.bone for p in prims])
    per_joint = np.zeros((vertices.shape[0], n_joints))
    for m in range(len(prims)):
        per_joint[:, bones[m]] += w[:, m]
    k = min(k, n_joints)
    idx = np.argsort(-per_joint, axis=1, kind="stable")[:, :k]
    wk = np.take_along_axis(per_joint, idx, axis=1)
    wk[wk < 1e-3 * wk[:, :1]] = 0.0
    wk /= wk.sum(axis=1, keepdims=True)
    return idx.astype(np.int64), wk
