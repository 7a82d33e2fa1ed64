"""Builders of small glTF assets for tests: edge cases of the scene graph, seams and materials.

Each builder returns GLB bytes. They are written with our own container writer, and the Khronos
validator checks every one of them in the tests before they are used as inputs.
"""

from __future__ import annotations

import base64
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from worker.gltf import BinaryBuilder, write_glb

ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963


def _png_bytes(rgb: tuple[int, int, int] = (200, 80, 40), size: int = 4) -> bytes:
    from PIL import Image

    img = Image.new("RGB", (size, size), rgb)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def grid_surface(n: int = 6, seam: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A bumpy (n×n) quad grid; with ``seam`` its middle column is duplicated with other UVs (a UV seam)."""
    xs = np.linspace(-0.5, 0.5, n)
    gx, gy = np.meshgrid(xs, xs, indexing="xy")
    gz = 0.1 * np.sin(3 * gx) * np.cos(2 * gy)
    verts = np.stack([gx, gy, gz], axis=-1).reshape(-1, 3)
    uvs = np.stack([(gx + 0.5), 1 - (gy + 0.5)], axis=-1).reshape(-1, 2)
    idx = np.arange(n * n).reshape(n, n)
    faces = []
    mid = n // 2
    seam_map = {}
    if seam:  # duplicate column ``mid``: right-hand quads use the copies, UVs shifted
        for r in range(n):
            seam_map[idx[r, mid]] = len(verts) + r
        verts = np.concatenate([verts, verts[idx[:, mid]]])
        uvs = np.concatenate([uvs, uvs[idx[:, mid]] + np.array([0.25, 0.0])])
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, cc, d = idx[r, c], idx[r, c + 1], idx[r + 1, c + 1], idx[r + 1, c]
            if seam and c >= mid:
                a, b, cc, d = (seam_map.get(v, v) for v in (a, b, cc, d))
            faces += [[a, b, cc], [a, cc, d]]
    return verts.astype(np.float32), np.asarray(faces, dtype=np.uint16), uvs.astype(np.float32)


def box(size: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box with 24 vertices (flat-shaded corners: 8 welded positions)."""
    c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float32) * size / 2
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    verts, faces = [], []
    for q in quads:
        base = len(verts)
        verts += [c[i] for i in q]
        faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    return np.asarray(verts, dtype=np.float32), np.asarray(faces, dtype=np.uint16)


class AssetWriter:
    """Accumulates meshes, materials and nodes into a glTF JSON dict with one binary buffer."""

    def __init__(self) -> None:
        self.doc: dict[str, Any] = {
            "asset": {"version": "2.0", "generator": "rdmesh tests"},
            "scene": 0,
            "scenes": [{"nodes": []}],
            "nodes": [],
            "meshes": [],
            "materials": [],
        }
        self.bin = BinaryBuilder(self.doc)

    def material(self, rgba: tuple[float, float, float, float], textured: bool = False) -> int:
        mat: dict[str, Any] = {"pbrMetallicRoughness": {"baseColorFactor": list(rgba), "metallicFactor": 0.0}}
        if textured:
            view = self.bin.add_view(_png_bytes())
            self.doc.setdefault("images", []).append({"bufferView": view, "mimeType": "image/png"})
            self.doc.setdefault("samplers", []).append({})
            self.doc.setdefault("textures", []).append({"source": len(self.doc["images"]) - 1, "sampler": 0})
            mat["pbrMetallicRoughness"]["baseColorTexture"] = {"index": len(self.doc["textures"]) - 1}
        self.doc["materials"].append(mat)
        return len(self.doc["materials"]) - 1

    def primitive(
        self,
        verts: np.ndarray,
        faces: np.ndarray | None,
        *,
        uvs: np.ndarray | None = None,
        material: int | None = None,
        mode: int | None = None,
    ) -> dict[str, Any]:
        attrs = {
            "POSITION": self.bin.add_accessor(verts.astype(np.float32), "VEC3", with_bounds=True, target=ARRAY_BUFFER)
        }
        if uvs is not None:
            attrs["TEXCOORD_0"] = self.bin.add_accessor(uvs.astype(np.float32), "VEC2", target=ARRAY_BUFFER)
        prim: dict[str, Any] = {"attributes": attrs}
        if faces is not None:
            prim["indices"] = self.bin.add_accessor(
                np.ascontiguousarray(faces.reshape(-1, 1)), "SCALAR", target=ELEMENT_ARRAY_BUFFER
            )
        if material is not None:
            prim["material"] = material
        if mode is not None:
            prim["mode"] = mode
        return prim

    def mesh(self, primitives: list[dict[str, Any]]) -> int:
        self.doc["meshes"].append({"primitives": primitives})
        return len(self.doc["meshes"]) - 1

    def node(self, *, root: bool = True, children: list[int] | None = None, **props: Any) -> int:
        node = {k: v for k, v in props.items() if v is not None}
        if children:
            node["children"] = children
        self.doc["nodes"].append(node)
        index = len(self.doc["nodes"]) - 1
        if root:
            self.doc["scenes"][0]["nodes"].append(index)
        return index

    def glb(self) -> bytes:
        data = self.bin.data()
        self.doc["buffers"] = [{"byteLength": len(data) + (-len(data) % 4)}]
        if not self.doc["materials"]:
            del self.doc["materials"]
        return write_glb(self.doc, data)

    def gltf_embedded(self) -> bytes:
        data = self.bin.data()
        uri = "data:application/octet-stream;base64," + base64.b64encode(data).decode()
        self.doc["buffers"] = [{"byteLength": len(data), "uri": uri}]
        if not self.doc["materials"]:
            del self.doc["materials"]
        return json.dumps(self.doc).encode()


def quat(axis: tuple[float, float, float], deg: float) -> list[float]:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    h = np.radians(deg) / 2
    return [*(a * np.sin(h)).tolist(), float(np.cos(h))]


def nodes_with_transforms() -> bytes:
    """A rotated, scaled parent with translated children, a child reusing the parent's mesh, a matrix node."""
    w = AssetWriter()
    v, f = box()
    mat = w.material((0.8, 0.2, 0.2, 1.0))
    m = w.mesh([w.primitive(v, f, material=mat)])
    child_a = w.node(root=False, mesh=m, translation=[0.5, 0.1, 0.0], rotation=quat((0, 0, 1), 30))
    child_b = w.node(root=False, mesh=m, translation=[-0.4, 0.2, 0.1], scale=[0.5, 1.5, 1.0])  # reuses mesh m
    grand = w.node(root=False, children=None, mesh=m, translation=[0.0, 0.5, 0.0])
    mid = w.node(root=False, children=[grand], rotation=quat((1, 0, 0), -40), scale=[1.2, 1.2, 1.2])
    w.node(mesh=m, rotation=quat((0, 1, 0), 25), scale=[2.0, 1.0, 0.5], children=[child_a, child_b, mid])
    mat4 = np.eye(4)
    mat4[:3, :3] = np.diag([1.0, 0.7, 1.3]) @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=float)
    mat4[:3, 3] = [1.0, -0.5, 0.2]
    w.node(mesh=m, matrix=mat4.T.reshape(-1).tolist())
    return w.glb()


def uv_seams_textured() -> bytes:
    """One textured primitive whose UV seam duplicates a column of vertices."""
    w = AssetWriter()
    v, f, uv = grid_surface(8, seam=True)
    mat = w.material((1.0, 1.0, 1.0, 1.0), textured=True)
    w.node(mesh=w.mesh([w.primitive(v, f, uvs=uv, material=mat)]))
    return w.glb()


def multi_material() -> bytes:
    """One mesh with three primitives and three materials (one textured), plus a second mesh node."""
    w = AssetWriter()
    v, f, uv = grid_surface(5, seam=False)
    b, bf = box()
    mats = [w.material((0.1, 0.6, 0.9, 1.0)), w.material((0.9, 0.9, 0.1, 1.0)), w.material((1, 1, 1, 1), True)]
    prims = [
        w.primitive(v, f, uvs=uv, material=mats[2]),
        w.primitive(b + np.array([0.0, 0.0, 0.4], dtype=np.float32), bf, material=mats[0]),
        w.primitive(b * 0.5 + np.array([0.3, 0.3, -0.3], dtype=np.float32), bf, material=mats[1]),
    ]
    w.node(mesh=w.mesh(prims), translation=[0.0, 1.0, 0.0])
    w.node(mesh=w.mesh([w.primitive(b, bf, material=mats[0])]), rotation=quat((1, 1, 0), 50))
    return w.glb()


def unindexed_and_strip() -> bytes:
    """A non-indexed triangle list and a triangle strip."""
    w = AssetWriter()
    v, f = box()
    tri = v[f.reshape(-1)]
    strip = np.array([[0, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [2, 0, 0], [2, 1, 0]], dtype=np.float32) * 0.2
    w.node(mesh=w.mesh([w.primitive(tri, None)]))
    w.node(mesh=w.mesh([w.primitive(strip, None, mode=5)]), translation=[0, 0.5, 0])
    return w.glb()


def embedded_gltf() -> bytes:
    """A .gltf JSON document with its buffer embedded as a base64 data URI."""
    w = AssetWriter()
    v, f, uv = grid_surface(4, seam=True)
    w.node(mesh=w.mesh([w.primitive(v, f, uvs=uv)]), scale=[1.0, 2.0, 1.0])
    return w.gltf_embedded()


def draco_compressed(preserve_order: bool = False) -> bytes:
    """A Draco-compressed textured grid (``KHR_draco_mesh_compression`` required, positions, UVs and
    indices only in the compressed data, encoded by DracoPy with 14-bit positions) beside a plain box."""
    import DracoPy

    w = AssetWriter()
    v, f, uv = grid_surface(8, seam=True)
    blob = DracoPy.encode(v, f.astype(np.uint32), tex_coord=uv.astype(np.float64), quantization_bits=14,
                          preserve_order=preserve_order)
    dec = DracoPy.decode(blob)  # the accessors declare what the decoder gives (vertices may be reordered)
    ids = {a["attribute_type"]: a["unique_id"] for a in dec.attributes}  # Draco types: 0 position, 3 UV
    points = np.asarray(dec.points, dtype=np.float32)
    accessors = w.doc.setdefault("accessors", [])
    first = len(accessors)
    accessors += [  # bounds of the positions before quantisation, as encoders write them (gltf-transform)
        {"componentType": 5126, "type": "VEC3", "count": len(points),
         "min": v.min(0).tolist(), "max": v.max(0).tolist()},
        {"componentType": 5126, "type": "VEC2", "count": len(points)},
        {"componentType": 5125, "type": "SCALAR", "count": int(np.asarray(dec.faces).size)},
    ]
    prim = {
        "attributes": {"POSITION": first, "TEXCOORD_0": first + 1},
        "indices": first + 2,
        "material": w.material((1.0, 1.0, 1.0, 1.0), textured=True),
        "extensions": {"KHR_draco_mesh_compression": {
            "bufferView": w.bin.add_view(blob), "attributes": {"POSITION": ids[0], "TEXCOORD_0": ids[3]}}},
    }
    w.node(mesh=w.mesh([prim]))
    b, bf = box()
    w.node(mesh=w.mesh([w.primitive(b, bf, material=w.material((0.1, 0.6, 0.9, 1.0)))]), translation=[0, 0, 0.6])
    w.doc["extensionsUsed"] = ["KHR_draco_mesh_compression"]
    w.doc["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    return w.glb()


def webp_texture_required() -> bytes:
    """A grid textured by a WebP image through EXT_texture_webp only (no PNG fallback: the extension is
    required, as Blender and gltf-transform write it), with KHR_materials_unlit required too."""
    from PIL import Image

    w = AssetWriter()
    v, f, uv = grid_surface(6, seam=True)
    buf = io.BytesIO()
    Image.new("RGB", (4, 4), (30, 160, 90)).save(buf, format="WEBP")
    w.doc.setdefault("images", []).append({"bufferView": w.bin.add_view(buf.getvalue()), "mimeType": "image/webp"})
    w.doc.setdefault("samplers", []).append({})
    w.doc.setdefault("textures", []).append({"sampler": 0, "extensions": {"EXT_texture_webp": {"source": 0}}})
    w.doc["materials"].append({"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}},
                               "extensions": {"KHR_materials_unlit": {}}})
    w.node(mesh=w.mesh([w.primitive(v, f, uvs=uv, material=0)]))
    w.doc["extensionsUsed"] = ["EXT_texture_webp", "KHR_materials_unlit"]
    w.doc["extensionsRequired"] = ["EXT_texture_webp", "KHR_materials_unlit"]
    return w.glb()


def skinned_animated() -> bytes:
    """A grid skinned to two joints (the second bent 30° in the shown pose), with a default-weighted morph
    target and two animations (joint rotation, morph weights), as character files come: everything the
    export drops or replaces (skin, joints and weights, targets, animations) sits in the buffer."""
    w = AssetWriter()
    v, f, uv = grid_surface(6, seam=True)
    prim = w.primitive(v, f, uvs=uv, material=w.material((1.0, 1.0, 1.0, 1.0), textured=True))
    joints = np.zeros((len(v), 4), np.uint8)
    joints[:, 0] = v[:, 1] > 0  # the upper half follows the second joint, the rest the first
    weights = np.zeros((len(v), 4), np.float32)
    weights[:, 0] = 1.0
    prim["attributes"]["JOINTS_0"] = w.bin.add_accessor(joints, "VEC4", target=ARRAY_BUFFER)
    prim["attributes"]["WEIGHTS_0"] = w.bin.add_accessor(weights, "VEC4", target=ARRAY_BUFFER)
    bump = np.zeros_like(v)
    bump[:, 2] = 0.05 * np.cos(4 * v[:, 0])
    prim["targets"] = [{"POSITION": w.bin.add_accessor(bump, "VEC3", with_bounds=True, target=ARRAY_BUFFER)}]
    mesh = w.mesh([prim])
    w.doc["meshes"][mesh]["weights"] = [0.5]
    tip = w.node(root=False, translation=[0.0, 0.0, 0.0], rotation=quat((1, 0, 0), 30))
    root = w.node(children=[tip])
    skinned = w.node(mesh=mesh, skin=0)
    ibm = np.tile(np.eye(4, dtype=np.float32).reshape(1, 16), (2, 1))  # joints bound at the origin
    w.doc["skins"] = [{"joints": [root, tip], "inverseBindMatrices": w.bin.add_accessor(ibm, "MAT4")}]
    t = np.array([0.0, 0.5, 1.0], np.float32)
    rot = np.array([quat((1, 0, 0), a) for a in (0, 30, 60)], np.float32)
    w.doc["animations"] = [
        {"name": "bend", "channels": [{"sampler": 0, "target": {"node": tip, "path": "rotation"}}],
         "samplers": [{"input": w.bin.add_accessor(t[:, None], "SCALAR", with_bounds=True),
                       "output": w.bin.add_accessor(rot, "VEC4")}]},
        {"name": "breathe", "channels": [{"sampler": 0, "target": {"node": skinned, "path": "weights"}}],
         "samplers": [{"input": w.bin.add_accessor(t[:, None], "SCALAR", with_bounds=True),
                       "output": w.bin.add_accessor(np.array([[0.0], [1.0], [0.0]], np.float32), "SCALAR")}]},
    ]
    return w.glb()


def _fixture(name: str):
    """A committed file of tests/data as a builder (the meshopt fixtures are written by reference encoders)."""
    path = Path(__file__).resolve().parent / "data" / name
    return lambda: path.read_bytes()


GOOD_CASES = {
    "nodes_with_transforms.glb": nodes_with_transforms,
    "uv_seams_textured.glb": uv_seams_textured,
    "multi_material.glb": multi_material,
    "unindexed_and_strip.glb": unindexed_and_strip,
    "embedded.gltf": embedded_gltf,
    "draco_compressed.glb": draco_compressed,
    "webp_texture_required.glb": webp_texture_required,
    "skinned_animated.glb": skinned_animated,
    "meshopt_gltfpack.glb": _fixture("meshopt/gltfpack.glb"),
    "meshopt_gltf_transform.glb": _fixture("meshopt/gltf_transform.glb"),
}
