"""The static posed GLB of pose retargeting: the input mesh with its vertices moved to a new pose.

The source document is kept (nodes, materials, textures, UVs, extensions) with every drawn
primitive's POSITION replaced by the new pose in the primitive's local space; morph targets, morph
weights, skins and animations are dropped (they would move the new pose again). Normals, where the
source has them, are recomputed for the new pose: area-weighted face normals summed over the
vertices that share a position and a source normal, so UV seams stay smooth and hard edges stay hard.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from worker.errors import InvalidParameters
from worker.meshio import Mesh, rewrite_glb, transform_points


def posed_normals(mesh: Mesh, positions: np.ndarray) -> np.ndarray:
    """Unit vertex normals (N, 3) of the mesh's triangles at ``positions`` (N, 3), world space.

    Vertices are grouped by their welded index and, when the source has normals, by the direction
    of their source normal (so split normals of hard edges stay split); each group gets the
    normalised sum of its triangles' area-weighted normals.
    """
    p = np.asarray(positions, dtype=np.float64)
    f = mesh.faces
    fn = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])  # (F, 3), |.| = 2 × area
    key = mesh.weld_inverse.astype(np.int64)
    src = _source_normals(mesh)
    if src is not None:
        q = np.round(src * 64.0).astype(np.int64)  # directions within ~1° share a key
        _, key = np.unique(np.column_stack([key, q]), axis=0, return_inverse=True)
        key = key.reshape(-1)
    acc = np.zeros((int(key.max()) + 1, 3))
    for c in range(3):
        np.add.at(acc, key[f[:, c]], fn)
    n = acc[key]
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.maximum(length, 1e-300), np.array([0.0, 1.0, 0.0]))


def _source_normals(mesh: Mesh) -> np.ndarray | None:
    """World-space unit source normals (N, 3) when every drawn primitive has NORMAL, else None."""
    doc = mesh.document
    out = np.zeros((mesh.n_vertices, 3))
    for inst in mesh.instances:
        prim = doc.json["meshes"][inst.mesh]["primitives"][inst.primitive]
        idx = prim.get("attributes", {}).get("NORMAL")
        if idx is None:
            return None
        nrm = np.asarray(doc.accessor(idx), dtype=np.float64).reshape(-1, 3)[: inst.count]
        if nrm.shape[0] != inst.count:
            return None
        w = np.linalg.inv(inst.world[:3, :3]).T
        world = nrm @ w.T
        out[inst.start : inst.start + inst.count] = world / np.maximum(np.linalg.norm(world, axis=1, keepdims=True),
                                                                     1e-12)
    return out


def export_posed_glb(source: Mesh, positions: np.ndarray, out: str | Path) -> int:
    """Write ``source`` posed at ``positions`` (N, 3) world space, original vertex order; returns bytes."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.shape != (source.n_vertices, 3) or not np.isfinite(positions).all():
        raise InvalidParameters("bad_frames", f"positions must be finite ({source.n_vertices}, 3)")
    normals = posed_normals(source, positions)
    with rewrite_glb(source, out) as rw:
        doc, builder, node_mesh = rw.doc, rw.builder, rw.node_mesh
        for inst in source.instances:
            mesh = doc["meshes"][node_mesh[inst.node]]
            prim = mesh["primitives"][inst.primitive]
            inv = np.linalg.inv(inst.world)
            local = transform_points(inv, positions[inst.start : inst.start + inst.count])
            attrs = prim["attributes"]
            attrs["POSITION"] = builder.add_accessor(local.astype(np.float32), "VEC3", with_bounds=True, target=34962)
            if "NORMAL" in attrs:
                n = normals[inst.start : inst.start + inst.count] @ inst.world[:3, :3]  # inverse-transpose of inv
                n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
                attrs["NORMAL"] = builder.add_accessor(n.astype(np.float32), "VEC3", target=34962)
            for attr in [a for a in attrs if a.startswith(("JOINTS_", "WEIGHTS_"))]:
                del attrs[attr]
            prim.pop("targets", None)
            mesh.pop("weights", None)
            if isinstance(mesh.get("extras"), dict):
                mesh["extras"].pop("targetNames", None)
            doc["nodes"][inst.node].pop("weights", None)
    return rw.size
