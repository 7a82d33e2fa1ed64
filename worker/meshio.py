"""Reading user meshes (GLB / embedded glTF) and writing morph-target animations that every viewer plays.

Vertex order is the contract between the two: ``load_mesh`` concatenates, in the file's node order
(node index order, nodes of the default scene only), every triangle primitive of every mesh node,
each vertex in world coordinates (the node's world transform applied, skinning and default morph
weights evaluated, i.e. the pose a viewer shows). ``export_animated_glb`` takes frames in exactly
that order and ``sample_animation`` gives them back in that order, so exports keep the input's
vertex order, UVs and materials. The model sees a welded copy (identical vertices merged, see
``model.weld.weld``) and results are scattered back with ``Mesh.weld_inverse``.

Errors are :mod:`worker.errors` types with stable reasons (docs/errors.md).
"""

from __future__ import annotations

import contextlib
import copy
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from model.weld import weld
from worker.errors import InvalidMesh, InvalidParameters, MeshTooLarge
from worker.gltf import (
    BinaryBuilder,
    GltfDocument,
    node_local_matrix,
    parse_gltf,
    scene_world_matrices,
    trs_matrix,
    write_glb_file,
)
from worker.gltf_prune import compact

#: Default cap on the vertices of an input mesh (before welding); the pipeline decimates above its budget.
DEFAULT_MAX_VERTICES = 500_000
#: Default cap on the file size we read at all.
DEFAULT_MAX_FILE_BYTES = 256 << 20
TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN = 4, 5, 6
MODE_NAMES = {0: "POINTS", 1: "LINES", 2: "LINE_LOOP", 3: "LINE_STRIP"}


@dataclass
class PrimitiveInstance:
    """One triangle primitive drawn by one node: where its vertices sit in the concatenated order."""

    node: int
    mesh: int
    primitive: int
    start: int
    count: int
    world: np.ndarray  # (4, 4) node world matrix
    local_positions: np.ndarray  # (count, 3) displayed pose in the primitive's local space
    rewrite_base: bool  # True when the displayed pose differs from the POSITION accessor (skin, morphs)


@dataclass
class Mesh:
    """A loaded mesh: original-order world vertices, faces, per-primitive layout and the welded copy."""

    vertices: np.ndarray  # (N, 3) float64, world space, original order
    faces: np.ndarray  # (F, 3) int64 into ``vertices``
    instances: list[PrimitiveInstance]
    welded_vertices: np.ndarray  # (M, 3) float64
    welded_faces: np.ndarray  # (F', 3) int64 into ``welded_vertices``
    weld_inverse: np.ndarray  # (N,) int64: vertices[i] == welded_vertices[weld_inverse[i]]
    document: GltfDocument = field(repr=False)
    warnings: list[str] = field(default_factory=list)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_welded(self) -> int:
        return int(self.welded_vertices.shape[0])

    @property
    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    @property
    def bbox_diagonal(self) -> float:
        lo, hi = self.bbox
        return float(np.linalg.norm(hi - lo))

    def unweld(self, welded_values: np.ndarray) -> np.ndarray:
        """Scatter per-welded-vertex values (..., M, C) back to every original vertex (..., N, C)."""
        return np.take(welded_values, self.weld_inverse, axis=-2)


# ---------------------------------------------------------------------- loading
def load_mesh(
    source: str | Path | bytes,
    *,
    max_vertices: int = DEFAULT_MAX_VERTICES,
    max_file_bytes: int = DEFAULT_MAX_FILE_BYTES,
) -> Mesh:
    """Load every triangle primitive of every mesh node of a GLB/glTF file, in world space."""
    data = _read_bytes(source, max_file_bytes)
    with _malformed_as_invalid():
        doc = parse_gltf(data, max_vertices=max_vertices)
        vertices, faces, instances, warnings = _collect(doc, max_vertices=max_vertices)
    if vertices.shape[0] == 0:
        raise InvalidMesh("no_vertices", "the file contains no mesh vertices")
    if faces.shape[0] == 0:
        raise InvalidMesh("no_triangles", "the file contains no triangles")
    welded_v, welded_f, inverse = weld(vertices, faces)
    if welded_f.shape[0] == 0:
        raise InvalidMesh("no_triangles", "every triangle of the mesh is degenerate")
    return Mesh(
        vertices=vertices,
        faces=faces,
        instances=instances,
        welded_vertices=welded_v,
        welded_faces=welded_f,
        weld_inverse=inverse,
        document=doc,
        warnings=warnings,
    )


def _read_bytes(source: str | Path | bytes, max_file_bytes: int) -> bytes:
    if isinstance(source, bytes | bytearray | memoryview):
        data = bytes(source)
    else:
        path = Path(source)
        try:
            size = path.stat().st_size
        except OSError as exc:
            raise InvalidMesh("unreadable", f"cannot read {path.name}: {exc.strerror}") from None
        if size > max_file_bytes:
            raise MeshTooLarge("file_too_large", f"{path.name} is {size} bytes; the limit is {max_file_bytes}")
        data = path.read_bytes()
    if len(data) > max_file_bytes:
        raise MeshTooLarge("file_too_large", f"mesh is {len(data)} bytes; the limit is {max_file_bytes}")
    return data


def _mesh_nodes(doc: GltfDocument, world: dict[int, np.ndarray]) -> list[int]:
    nodes = doc.json.get("nodes", []) or []
    meshes = doc.json.get("meshes", []) or []
    out = []
    for i in sorted(world):
        m = nodes[i].get("mesh")
        if m is None:
            continue
        if not isinstance(m, int) or not 0 <= m < len(meshes):
            raise InvalidMesh("bad_reference", f"node {i} refers to mesh {m!r}, which does not exist")
        out.append(i)
    return out


def _collect(
    doc: GltfDocument,
    *,
    max_vertices: int,
    weights_override: dict[int, np.ndarray] | None = None,
    local_override: dict[int, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, list[PrimitiveInstance], list[str]]:
    """Walk mesh nodes in index order and gather world vertices and global faces."""
    j = doc.json
    world = scene_world_matrices(j, local_override)
    mesh_nodes = _mesh_nodes(doc, world)
    _check_vertex_budget(doc, mesh_nodes, max_vertices)
    verts: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    instances: list[PrimitiveInstance] = []
    warnings: list[str] = []
    start = 0
    for ni in mesh_nodes:
        node = j["nodes"][ni]
        mi = node["mesh"]
        mesh = j["meshes"][mi]
        if not _invertible(world[ni]):
            # A zero scale hides a node (files use it to hide props); nothing is drawn, nothing to animate.
            warnings.append(f"node {ni} has a singular transform (zero scale) and is left out")
            continue
        weights = _morph_weights(node, mesh, weights_override, ni)
        for pi, prim in enumerate(mesh.get("primitives", []) or []):
            mode = prim.get("mode", TRIANGLES)
            if mode not in (TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN):
                raise InvalidMesh(
                    "non_triangle_primitive",
                    f"mesh {mi} primitive {pi} is {MODE_NAMES.get(mode, mode)}; only triangles can be animated",
                )
            attrs = prim.get("attributes", {}) or {}
            if "POSITION" not in attrs:
                raise InvalidMesh("no_positions", f"mesh {mi} primitive {pi} has no POSITION attribute")
            pos = doc.accessor(attrs["POSITION"])
            if pos.ndim != 2 or pos.shape[1] != 3:
                raise InvalidMesh("malformed", f"mesh {mi} primitive {pi} POSITION is not VEC3")
            pos = pos.astype(np.float64)
            rewrite = False
            if weights is not None and np.any(weights != 0):
                pos = pos + _morph_delta(doc, prim, weights, mi, pi)
                rewrite = True
            n = pos.shape[0]
            tris = _triangles(doc, prim, n, mode, mi, pi)
            w = world[ni]
            if "skin" in node and "JOINTS_0" in attrs and "WEIGHTS_0" in attrs:
                world_pos = _skin(doc, node, prim, pos, world, ni)
                local = transform_points(np.linalg.inv(w), world_pos)
                rewrite = True
            else:
                world_pos = transform_points(w, pos)
                local = pos
            if not np.all(np.isfinite(world_pos)):
                raise InvalidMesh("non_finite", f"mesh {mi} primitive {pi} has NaN or infinite positions")
            verts.append(world_pos)
            faces.append(tris + start)
            instances.append(PrimitiveInstance(ni, mi, pi, start, n, w, local, rewrite))
            start += n
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), instances, warnings
    return np.concatenate(verts), np.concatenate(faces), instances, warnings


def _check_vertex_budget(doc: GltfDocument, mesh_nodes: list[int], max_vertices: int) -> None:
    """Count vertices from accessor headers before decoding anything."""
    j = doc.json
    total = 0
    for ni in mesh_nodes:
        for prim in j["meshes"][j["nodes"][ni]["mesh"]].get("primitives", []) or []:
            acc = (prim.get("attributes", {}) or {}).get("POSITION")
            if isinstance(acc, int) and 0 <= acc < len(j.get("accessors", [])):
                total += doc.accessor_count(acc)  # bounds-checked against the file before any decoding
    if total > max_vertices:
        raise MeshTooLarge("too_many_vertices", f"the mesh has {total} vertices; the limit is {max_vertices}")


def _triangles(doc: GltfDocument, prim: dict[str, Any], n: int, mode: int, mi: int, pi: int) -> np.ndarray:
    if "indices" in prim:
        idx = doc.accessor(prim["indices"])
        if idx.shape[1] != 1 or idx.dtype.kind not in "iu":
            raise InvalidMesh("malformed", f"mesh {mi} primitive {pi} indices are not integer scalars")
        idx = idx[:, 0].astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise InvalidMesh("index_out_of_range", f"mesh {mi} primitive {pi} has indices beyond its {n} vertices")
    else:
        idx = np.arange(n, dtype=np.int64)
    if mode == TRIANGLES:
        if idx.size % 3:
            raise InvalidMesh("malformed", f"mesh {mi} primitive {pi} index count is not a multiple of 3")
        return idx.reshape(-1, 3)
    k = np.arange(max(idx.size - 2, 0))
    if mode == TRIANGLE_STRIP:  # every other triangle flips to keep the winding
        even = (k % 2) == 0
        a = np.where(even, idx[k], idx[k + 1])
        b = np.where(even, idx[k + 1], idx[k])
        return np.stack([a, b, idx[k + 2]], axis=1)
    return np.stack([np.full_like(k, idx[0]) if idx.size else k, idx[k + 1], idx[k + 2]], axis=1)


def _morph_weights(
    node: dict[str, Any], mesh: dict[str, Any], override: dict[int, np.ndarray] | None, ni: int
) -> np.ndarray | None:
    if override is not None and ni in override:
        return override[ni]
    w = node.get("weights", mesh.get("weights"))
    return None if w is None else np.asarray(w, dtype=np.float64)


def _morph_delta(doc: GltfDocument, prim: dict[str, Any], weights: np.ndarray, mi: int, pi: int) -> np.ndarray:
    targets = prim.get("targets", []) or []
    if len(weights) != len(targets):
        raise InvalidMesh("malformed", f"mesh {mi} primitive {pi}: {len(weights)} weights for {len(targets)} targets")
    n = doc.accessor_count(prim["attributes"]["POSITION"])
    delta = np.zeros((n, 3))
    for w, tgt in zip(weights, targets, strict=True):
        if w == 0 or "POSITION" not in tgt:
            continue
        d = doc.accessor(tgt["POSITION"])
        if d.shape != (n, 3):
            raise InvalidMesh("malformed", f"mesh {mi} primitive {pi} morph target has the wrong shape")
        delta += w * d
    return delta


def _skin(
    doc: GltfDocument,
    node: dict[str, Any],
    prim: dict[str, Any],
    pos: np.ndarray,
    world: dict[int, np.ndarray],
    ni: int,
) -> np.ndarray:
    """Linear blend skinning with the joints' current world matrices (the pose a viewer shows)."""
    skins = doc.json.get("skins", []) or []
    si = node["skin"]
    if not isinstance(si, int) or not 0 <= si < len(skins):
        raise InvalidMesh("bad_reference", f"node {ni} refers to skin {si!r}, which does not exist")
    skin = skins[si]
    joints = skin.get("joints", []) or []
    if not joints:
        raise InvalidMesh("malformed", f"skin {si} has no joints")
    if "inverseBindMatrices" in skin:
        ibm = doc.accessor(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    else:
        ibm = np.broadcast_to(np.eye(4), (len(joints), 4, 4))
    if ibm.shape[0] < len(joints):
        raise InvalidMesh("malformed", f"skin {si} has fewer inverse bind matrices than joints")
    joint_mats = np.stack([world.get(jn, np.eye(4)) @ ibm[k] for k, jn in enumerate(joints)])
    out = np.zeros_like(pos)
    home = np.concatenate([pos, np.ones((pos.shape[0], 1))], axis=1)
    total_w = np.zeros(pos.shape[0])
    attrs = prim["attributes"]
    set_index = 0
    while f"JOINTS_{set_index}" in attrs and f"WEIGHTS_{set_index}" in attrs:
        jidx = doc.accessor(attrs[f"JOINTS_{set_index}"]).astype(np.int64)
        wts = doc.accessor(attrs[f"WEIGHTS_{set_index}"]).astype(np.float64)
        if jidx.shape != (pos.shape[0], 4) or wts.shape != (pos.shape[0], 4):
            raise InvalidMesh("malformed", "skin JOINTS/WEIGHTS must be VEC4 per vertex")
        if jidx.size and (jidx.min() < 0 or jidx.max() >= len(joints)):
            raise InvalidMesh("index_out_of_range", "skin joint index beyond the skin's joints")
        for c in range(4):
            m = joint_mats[jidx[:, c]]  # (n, 4, 4)
            out += wts[:, c : c + 1] * np.einsum("nij,nj->ni", m, home)[:, :3]
            total_w += wts[:, c]
        set_index += 1
    # Vertices with no weight follow the skinned node itself (what viewers do in practice).
    lost = total_w <= 1e-12
    if np.any(lost):
        out[lost] = transform_points(world[ni], pos[lost])
    return out


def _invertible(m: np.ndarray) -> bool:
    lin = m[:3, :3]
    scale = float(np.abs(lin).max())
    return bool(np.all(np.isfinite(m))) and scale > 0 and abs(float(np.linalg.det(lin))) > 1e-12 * scale**3


def transform_points(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply the affine 4×4 ``m`` to points (..., 3); one 2-D matmul (a batched 3×3 one is ~10× slower)."""
    if np.array_equal(m, np.eye(4)):
        return np.array(p, dtype=np.float64)
    flat = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    return (flat @ m[:3, :3].T + m[:3, 3]).reshape(np.shape(p))


# ---------------------------------------------------------------------- export
@dataclass
class ExportStats:
    """What an export wrote."""

    path: Path
    bytes: int
    frames: int
    vertices: int
    target_bytes: int  # bytes of morph-target data alone

    @property
    def bytes_per_vertex_frame(self) -> float:
        return self.target_bytes / max(1, self.frames * self.vertices)


def export_animated_glb(
    source: Mesh,
    frames: np.ndarray,
    times: np.ndarray,
    out: str | Path,
    *,
    quantize: Literal["float32", "int16"] = "float32",
) -> ExportStats:
    """Write ``source`` with one morph target per frame and one weights animation keyed at ``times``.

    frames: (T, N, 3) world positions in the original vertex order of ``source`` (any float dtype).
    times:  (T,) strictly increasing seconds; at ``times[i]`` the mesh shows ``frames[i]``.
    Nodes, materials, textures and UVs are kept; the source's animations (and skins, which are
    baked into the base pose) are dropped. ``int16`` writes KHR_mesh_quantization SHORT targets
    with the dequantisation step carried by the morph weights.

    Memory: frames are converted one at a time and the binary buffer is spooled to a temporary file
    beside ``out``, so a long animation costs little beyond ``frames`` itself. The weights animation
    holds T × T floats (glTF keys every target's weight at every keyframe): 3.2 MB at 900 frames.
    """
    frames = np.asarray(frames)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    T = times.shape[0]
    if frames.shape != (T, source.n_vertices, 3):
        raise InvalidParameters(
            "bad_frames", f"frames must be ({T}, {source.n_vertices}, 3), got {tuple(frames.shape)}"
        )
    if T == 0 or not np.isfinite(frames).all() or not np.all(np.isfinite(times)):
        raise InvalidParameters("bad_frames", "frames and times must be non-empty and finite")
    if T > 1 and not np.all(np.diff(times) > 0):
        raise InvalidParameters("bad_times", "keyframe times must be strictly increasing")
    if quantize not in ("float32", "int16"):
        raise InvalidParameters("bad_quantize", f"quantize must be float32 or int16, not {quantize!r}")

    with rewrite_glb(source, out) as rw:
        doc, builder, node_mesh = rw.doc, rw.builder, rw.node_mesh
        # Group instances by the (possibly duplicated) mesh they now draw.
        by_mesh: dict[int, list[PrimitiveInstance]] = {}
        for inst in source.instances:
            by_mesh.setdefault(node_mesh[inst.node], []).append(inst)

        target_bytes = 0
        mesh_scale: dict[int, float] = {}
        for mi, insts in by_mesh.items():
            mesh = doc["meshes"][mi]
            inverse = [np.linalg.inv(inst.world) for inst in insts]

            def delta(j: int, t: int, insts: list[PrimitiveInstance] = insts, inverse: list = inverse) -> np.ndarray:
                inst = insts[j]  # (count, 3) float64: frame t in the primitive's local space, minus its base
                frame = np.asarray(frames[t, inst.start : inst.start + inst.count], np.float64)
                local = transform_points(inverse[j], frame)
                return local - inst.local_positions

            scale = 1.0
            if quantize == "int16":
                peak = max(float(np.abs(delta(j, t)).max()) for j in range(len(insts)) for t in range(T))
                scale = peak / 32767.0 if peak > 0 else 1.0
            mesh_scale[mi] = scale
            for j, inst in enumerate(insts):
                prim = mesh["primitives"][inst.primitive]
                if inst.rewrite_base:
                    prim["attributes"]["POSITION"] = builder.add_accessor(
                        inst.local_positions.astype(np.float32), "VEC3", with_bounds=True, target=34962
                    )
                # Skins are baked into the base pose and dropped, so their vertex attributes go too.
                for attr in [a for a in prim["attributes"] if a.startswith(("JOINTS_", "WEIGHTS_"))]:
                    del prim["attributes"][attr]
                targets = []
                for t in range(T):
                    d = delta(j, t)
                    arr = np.round(d / scale).astype(np.int16) if quantize == "int16" else d.astype(np.float32)
                    acc = builder.add_accessor(arr, "VEC3", with_bounds=True, target=34962)
                    targets.append({"POSITION": acc})
                    target_bytes += doc["bufferViews"][doc["accessors"][acc]["bufferView"]]["byteLength"]
                prim["targets"] = targets
            mesh["weights"] = [scale] + [0.0] * (T - 1)
            extras = mesh.get("extras") if isinstance(mesh.get("extras"), dict) else {}
            mesh["extras"] = {**extras, "targetNames": [f"frame_{t:04d}" for t in range(T)]}
        for inst in source.instances:
            doc["nodes"][inst.node].pop("weights", None)

        _add_weights_animation(doc, builder, times, node_mesh, mesh_scale)
        if quantize == "int16":
            for key in ("extensionsUsed", "extensionsRequired"):
                exts = doc.setdefault(key, [])
                if "KHR_mesh_quantization" not in exts:
                    exts.append("KHR_mesh_quantization")
    return ExportStats(path=rw.path, bytes=rw.size, frames=T, vertices=source.n_vertices, target_bytes=target_bytes)


@dataclass
class GlbRewrite:
    """A copy of a source document being rewritten: its binary builder and the node -> mesh map."""

    path: Path
    doc: dict[str, Any]
    builder: BinaryBuilder
    node_mesh: dict[int, int]
    size: int = 0  # bytes written, set when the rewrite is saved


@contextlib.contextmanager
def rewrite_glb(source: Mesh, out: str | Path) -> Iterator[GlbRewrite]:
    """Rewrite ``source``'s glTF into a GLB at ``out``: yields the document (animations and skins
    dropped, meshes unshared per node) over one merged buffer spooled to a temporary file; on a clean
    exit the GLB is written beside ``out`` and renamed over it (nothing is left on an error), without the
    accessors and bytes nothing references any more (:func:`worker.gltf_prune.compact`)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = copy.deepcopy(source.document.json)
    with tempfile.TemporaryFile(dir=out.parent, prefix=".glb-spool-") as spool:
        builder = BinaryBuilder(doc, _merged_buffer(doc, source.document.buffers), spool=spool)
        doc.pop("animations", None)
        _drop_skins(doc, source.instances)
        rw = GlbRewrite(out, doc, builder, _unshare_meshes(doc, source.instances))
        yield rw
        # What the dropped animations, skins and replaced attributes used is not written (worker/gltf_prune.py).
        plan = compact(doc, builder.size)
        size = builder.size if plan is None else plan.size
        doc["buffers"] = [{"byteLength": size + (-size % 4)}]
        doc.setdefault("asset", {})["generator"] = "rdmesh"
        tmp = out.with_name(out.name + ".tmp")
        rw.size = write_glb_file(tmp, doc, builder, plan)
    tmp.replace(out)


def _merged_buffer(doc: dict[str, Any], buffers: list[bytes]) -> bytes:
    """Concatenate every buffer into one (8-byte aligned starts) and repoint the bufferViews."""
    starts = []
    parts: list[bytes] = []
    size = 0
    for buf in buffers:
        pad = -size % 8
        parts.append(b"\x00" * pad)
        size += pad
        starts.append(size)
        parts.append(buf)
        size += len(buf)
    for view in doc.get("bufferViews", []) or []:
        view["byteOffset"] = starts[view["buffer"]] + view.get("byteOffset", 0)
        view["buffer"] = 0
    for buf in doc.get("buffers", []) or []:
        buf.pop("uri", None)
    return b"".join(parts)


def _drop_skins(doc: dict[str, Any], instances: list[PrimitiveInstance]) -> None:
    skinned_nodes = {i.node for i in instances if "skin" in doc["nodes"][i.node]}
    for ni in skinned_nodes:
        del doc["nodes"][ni]["skin"]
    if skinned_nodes and not any("skin" in n for n in doc.get("nodes", [])):
        doc.pop("skins", None)


def _unshare_meshes(doc: dict[str, Any], instances: list[PrimitiveInstance]) -> dict[int, int]:
    """Give every mesh node its own mesh (morph targets are per mesh, motions are per node)."""
    node_mesh: dict[int, int] = {}
    seen: set[int] = set()
    for inst in instances:
        if inst.node in node_mesh:
            continue
        mi = inst.mesh
        if mi in seen:
            doc["meshes"].append(copy.deepcopy(doc["meshes"][mi]))
            mi = len(doc["meshes"]) - 1
            doc["nodes"][inst.node]["mesh"] = mi
        seen.add(mi)
        node_mesh[inst.node] = mi
    return node_mesh


def _add_weights_animation(
    doc: dict[str, Any],
    builder: BinaryBuilder,
    times: np.ndarray,
    node_mesh: dict[int, int],
    mesh_scale: dict[int, float],
) -> None:
    T = times.shape[0]
    time_acc = builder.add_accessor(times.astype(np.float32), "SCALAR", with_bounds=True)
    samplers: list[dict[str, Any]] = []
    sampler_of_scale: dict[float, int] = {}
    channels = []
    for ni, mi in node_mesh.items():
        scale = mesh_scale[mi]
        if scale not in sampler_of_scale:
            # Keyframe i: weight ``scale`` on target i, zero elsewhere; LINEAR blends neighbours.
            out = np.zeros(T * T, dtype=np.float32)
            out[:: T + 1] = scale
            out_acc = builder.add_accessor(out, "SCALAR")
            samplers.append({"input": time_acc, "output": out_acc, "interpolation": "LINEAR"})
            sampler_of_scale[scale] = len(samplers) - 1
        channels.append({"sampler": sampler_of_scale[scale], "target": {"node": ni, "path": "weights"}})
    doc["animations"] = [{"name": "rdmesh", "samplers": samplers, "channels": channels}]


# ---------------------------------------------------------------------- evaluation
def sample_animation(glb: str | Path | bytes, t: float, *, animation: int = 0) -> np.ndarray:
    """Evaluate an animated glTF at time ``t`` (seconds): (N, 3) world vertices in load order.

    Evaluates morph-weight and node TRS channels (LINEAR, STEP, CUBICSPLINE; clamped outside the
    keyframe range). Skins are evaluated with the animated joint transforms.
    """
    return AnimatedAsset(glb).vertices_at(t, animation=animation)


class AnimatedAsset:
    """A glTF file parsed once, evaluated at any time of any of its animations (for baking clips)."""

    def __init__(self, source: str | Path | bytes, *, max_file_bytes: int = DEFAULT_MAX_FILE_BYTES) -> None:
        with _malformed_as_invalid():
            self.document = parse_gltf(_read_bytes(source, max_file_bytes))
            _, self.faces, self.instances, _ = _collect(self.document, max_vertices=10**9)

    @property
    def animation_names(self) -> list[str]:
        anims = self.document.json.get("animations", []) or []
        return [str(a.get("name", f"animation_{i}")) for i, a in enumerate(anims)]

    def duration(self, animation: int = 0) -> tuple[float, float]:
        """(first, last) keyframe time over every sampler of ``animation``."""
        with _malformed_as_invalid():
            anim = (self.document.json.get("animations", []) or [])[animation]
            lo, hi = np.inf, -np.inf
            for sampler in anim.get("samplers", []):
                times = self.document.accessor(sampler["input"])
                if times.size:
                    lo, hi = min(lo, float(times.min())), max(hi, float(times.max()))
        return (0.0, 0.0) if lo > hi else (lo, hi)

    def vertices_at(
        self, t: float, *, animation: int = 0, pose_offsets: dict[int, np.ndarray] | None = None
    ) -> np.ndarray:
        """(N, 3) world vertices at time ``t`` in load order (rest pose when the file has no animation).

        ``pose_offsets`` maps node indices to extra (3, 3) rotations applied in the node's local frame
        after its animated TRS (``local @ R``): re-posing for data augmentation.
        """
        with _malformed_as_invalid():
            weights, local = evaluate_channels(self.document, t, animation=animation)
            if pose_offsets:
                nodes = self.document.json.get("nodes", [])
                for ni, rot in pose_offsets.items():
                    m = np.eye(4)
                    m[:3, :3] = rot
                    local[ni] = (local[ni] if ni in local else node_local_matrix(nodes[ni])) @ m
            vertices, _, _, _ = _collect(
                self.document, max_vertices=10**9, weights_override=weights, local_override=local
            )
        return vertices

    def rest_vertices(self) -> np.ndarray:
        """(N, 3) world vertices of the file's default pose (every node at its own TRS, default morph weights)."""
        with _malformed_as_invalid():
            vertices, _, _, _ = _collect(self.document, max_vertices=10**9)
        return vertices


@contextlib.contextmanager
def _malformed_as_invalid() -> Iterator[None]:
    """Last line of defence at the API boundary: a structure the checks above missed is still the file's fault.

    check_structure() and the bounds checks catch the known cases with precise reasons; anything
    else a hostile file can provoke in the readers (a wrong type deep in an extension, say) must
    still reach the user as invalid_mesh, not as a traceback.
    """
    try:
        yield
    except (KeyError, IndexError, TypeError, ValueError, AttributeError, OverflowError, np.linalg.LinAlgError) as exc:
        raise InvalidMesh(
            "malformed", f"the glTF structure is inconsistent ({type(exc).__name__}: {exc})"[:300]
        ) from None


def evaluate_channels(
    doc: GltfDocument, t: float, *, animation: int = 0
) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Morph weights and local matrices of the animated nodes at time ``t``."""
    anims = doc.json.get("animations", []) or []
    if not anims:
        return {}, {}
    if not 0 <= animation < len(anims):
        raise InvalidParameters("bad_animation", f"animation {animation} does not exist")
    anim = anims[animation]
    nodes = doc.json.get("nodes", [])
    trs: dict[int, dict[str, np.ndarray]] = {}
    weights: dict[int, np.ndarray] = {}
    for ch in anim.get("channels", []):
        target = ch.get("target", {})
        ni, path = target.get("node"), target.get("path")
        if not isinstance(ni, int) or not 0 <= ni < len(nodes):
            continue
        sampler = anim["samplers"][ch["sampler"]]
        value = _sample(doc, sampler, t, path)
        if path == "weights":
            weights[ni] = value
        elif path in ("translation", "rotation", "scale"):
            trs.setdefault(ni, {})[path] = value
    local: dict[int, np.ndarray] = {}
    for ni, parts in trs.items():
        node = nodes[ni]
        if "matrix" in node:
            local[ni] = node_local_matrix(node)
            continue
        local[ni] = trs_matrix(
            parts.get("translation", np.asarray(node.get("translation", [0.0, 0.0, 0.0]), dtype=np.float64)),
            parts.get("rotation", np.asarray(node.get("rotation", [0.0, 0.0, 0.0, 1.0]), dtype=np.float64)),
            parts.get("scale", np.asarray(node.get("scale", [1.0, 1.0, 1.0]), dtype=np.float64)),
        )
    return weights, local


def _sample(doc: GltfDocument, sampler: dict[str, Any], t: float, path: str) -> np.ndarray:
    times = doc.accessor(sampler["input"])[:, 0].astype(np.float64)
    values = doc.accessor(sampler["output"]).astype(np.float64)
    interp = sampler.get("interpolation", "LINEAR")
    n = times.shape[0]
    cubic = interp == "CUBICSPLINE"
    per_key = values.reshape(n, -1)  # (n, width) — for CUBICSPLINE width = 3 · value width
    if cubic:
        per_key = per_key.reshape(n, 3, -1)
    if t <= times[0] or n == 1:
        v = per_key[0, 1] if cubic else per_key[0]
        return _finish(v, path)
    if t >= times[-1]:
        v = per_key[-1, 1] if cubic else per_key[-1]
        return _finish(v, path)
    k = int(np.searchsorted(times, t, side="right") - 1)
    t0, t1 = times[k], times[k + 1]
    dt = t1 - t0
    a = (t - t0) / dt
    if interp == "STEP":
        return _finish(per_key[k], path)
    if cubic:
        p0, m0 = per_key[k, 1], per_key[k, 2] * dt
        p1, m1 = per_key[k + 1, 1], per_key[k + 1, 0] * dt
        a2, a3 = a * a, a * a * a
        v = (2 * a3 - 3 * a2 + 1) * p0 + (a3 - 2 * a2 + a) * m0 + (-2 * a3 + 3 * a2) * p1 + (a3 - a2) * m1
        return _finish(v, path)
    v0, v1 = per_key[k], per_key[k + 1]
    if path == "rotation":
        return _slerp(v0, v1, a)
    return _finish((1 - a) * v0 + a * v1, path)


def _finish(v: np.ndarray, path: str) -> np.ndarray:
    if path == "rotation":
        n = np.linalg.norm(v)
        return v / n if n > 0 else np.array([0.0, 0.0, 0.0, 1.0])
    return np.asarray(v, dtype=np.float64)


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    dot = float(np.dot(q0, q1))
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = (1 - a) * q0 + a * q1
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / np.sin(theta)
