"""Animating meshes beyond the model's vertex budget through a simplified proxy.

The proxy is a quadric decimation (fast-simplification) of the welded mesh; after the model animates
it, every original vertex follows the closest point of the proxy surface: its displacement is the
barycentric blend of the displacements of that proxy triangle's corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class Proxy:
    """A decimated stand-in for a large mesh and the map that carries its motion back."""

    vertices: np.ndarray  # (M, 3) float64
    faces: np.ndarray  # (G, 3) int64
    tri: np.ndarray  # (N,) proxy triangle of each original vertex
    bary: np.ndarray  # (N, 3) barycentric weights on that triangle

    def transfer(self, proxy_frames: np.ndarray, original_rest: np.ndarray) -> np.ndarray:
        """proxy_frames (T, M, 3) -> (T, N, 3): original rest positions plus the blended displacements."""
        disp = proxy_frames - self.vertices[None]  # (T, M, 3)
        corners = self.faces[self.tri]  # (N, 3)
        moved = np.einsum("nk,tnkc->tnc", self.bary, disp[:, corners])  # (T, N, 3)
        return original_rest[None] + moved


def build_proxy(vertices: np.ndarray, faces: np.ndarray, budget: int) -> Proxy:
    """Decimate (vertices (N, 3), faces (F, 3)) to at most ``budget`` vertices and bind every vertex to it."""
    import fast_simplification

    pv, pf = vertices.astype(np.float64), faces.astype(np.int64)
    target = int(1.8 * budget)  # a closed surface has about twice as many faces as vertices
    for _ in range(6):
        # One pass can stall far above its target on large meshes (measured: 294,914 -> 13,466 whatever
        # the target); decimating the result again goes on from there (13,466 -> 7,374).
        pv, pf = fast_simplification.simplify(
            pv.astype(np.float32), pf.astype(np.int32), target_count=max(target, 4), agg=7.0
        )
        pv, pf = _drop_unused(pv.astype(np.float64), pf.astype(np.int64))
        if pv.shape[0] <= budget:
            break
        # Meshes of many small parts keep more vertices per face than a closed surface (measured: a
        # 63-part robot, 1,820 -> 669 vertices at 1,080 faces), so aim the next pass lower in proportion.
        target = min(target, int(pf.shape[0] * 0.95 * budget / pv.shape[0]))
    else:
        raise ValueError(f"could not decimate {vertices.shape[0]} vertices to {budget}")
    tri, bary = closest_triangles(vertices, pv, pf)
    return Proxy(vertices=pv, faces=pf, tri=tri, bary=bary)


def _drop_unused(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used = np.unique(f)
    remap = np.full(v.shape[0], -1, dtype=np.int64)
    remap[used] = np.arange(used.size)
    return v[used], remap[f]


def closest_triangles(points: np.ndarray, v: np.ndarray, f: np.ndarray, k: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """For each point, the closest of its k nearest (by centroid) triangles and the barycentrics of the closest point.

    scipy's KD-tree narrows the candidates; the exact point-triangle distance picks among them
    (trimesh's closest_point would need rtree, which we do not otherwise depend on).
    """
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    centroids = (a + b + c) / 3.0
    k = min(k, f.shape[0])
    _, cand = cKDTree(centroids).query(points, k=k)
    cand = cand.reshape(points.shape[0], k)
    best_d = np.full(points.shape[0], np.inf)
    best_t = np.zeros(points.shape[0], dtype=np.int64)
    best_w = np.zeros((points.shape[0], 3))
    for j in range(k):
        t = cand[:, j]
        w = _closest_barycentric(points, a[t], b[t], c[t])
        q = w[:, :1] * a[t] + w[:, 1:2] * b[t] + w[:, 2:] * c[t]
        d = np.einsum("ij,ij->i", points - q, points - q)
        better = d < best_d
        best_d[better], best_t[better], best_w[better] = d[better], t[better], w[better]
    return best_t, best_w


def _closest_barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentric weights (n, 3) of the closest point of triangles abc to points p (Ericson's regions)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = p - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = p - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    w = np.zeros((p.shape[0], 3))
    done = np.zeros(p.shape[0], dtype=bool)

    def put(mask: np.ndarray, wa: np.ndarray, wb: np.ndarray, wc: np.ndarray) -> None:
        m = mask & ~done
        w[m, 0], w[m, 1], w[m, 2] = wa[m], wb[m], wc[m]
        done[m] = True

    one, zero = np.ones(p.shape[0]), np.zeros(p.shape[0])
    put((d1 <= 0) & (d2 <= 0), one, zero, zero)  # vertex a
    put((d3 >= 0) & (d4 <= d3), zero, one, zero)  # vertex b
    put((d6 >= 0) & (d5 <= d6), zero, zero, one)  # vertex c
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        put((vc <= 0) & (d1 >= 0) & (d3 <= 0), 1 - t_ab, t_ab, zero)  # edge ab
        t_ac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        put((vb <= 0) & (d2 >= 0) & (d6 <= 0), 1 - t_ac, zero, t_ac)  # edge ac
        den = (d4 - d3) + (d5 - d6)
        t_bc = np.where(den != 0, (d4 - d3) / den, 0.0)
        put((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), zero, 1 - t_bc, t_bc)  # edge bc
        s = va + vb + vc
        s = np.where(s == 0, 1.0, s)
        put(np.ones(p.shape[0], dtype=bool), va / s, vb / s, vc / s)  # face interior
    return w


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, y)
