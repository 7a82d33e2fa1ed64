"""Exports keep only what they reference (worker/gltf_prune.py): accessors, bufferViews and their bytes."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from tests.gltf_cases import GOOD_CASES, AssetWriter, grid_surface
from tests.worker.test_meshio import wave_frames
from worker.gltf import parse_gltf, write_glb_file
from worker.gltf_prune import ALIGN, compact
from worker.meshio import export_animated_glb, load_mesh, sample_animation


def referenced(doc: dict) -> tuple[set[int], set[int]]:
    """Accessors and bufferViews the document uses, found by walking it (independently of the module)."""
    acc: set[int] = set()
    for mesh in doc.get("meshes", []):
        for p in mesh["primitives"]:
            acc |= set(p["attributes"].values()) | ({p["indices"]} if "indices" in p else set())
            for t in p.get("targets", []):
                acc |= set(t.values())
    for a in doc.get("animations", []):
        acc |= {x for s in a["samplers"] for x in (s["input"], s["output"])}
    for s in doc.get("skins", []):
        acc |= {s["inverseBindMatrices"]} if "inverseBindMatrices" in s else set()
    views = {doc["accessors"][i]["bufferView"] for i in acc if "bufferView" in doc["accessors"][i]}
    for i in acc:
        sparse = doc["accessors"][i].get("sparse", {})
        views |= {sparse[k]["bufferView"] for k in ("indices", "values") if k in sparse}
    views |= {im["bufferView"] for im in doc.get("images", []) if "bufferView" in im}
    return acc, views


@pytest.mark.parametrize("name", sorted(GOOD_CASES))
def test_every_export_references_all_it_holds(name: str, tmp_path: Path) -> None:
    """Every accessor and bufferView of an export is used, and the buffer holds little besides them."""
    src = tmp_path / name
    src.write_bytes(GOOD_CASES[name]())
    mesh = load_mesh(src)
    frames = wave_frames(mesh.vertices, 5, 0.05)
    out = tmp_path / "out.glb"
    export_animated_glb(mesh, frames, np.arange(5) / 30, out)
    doc = parse_gltf(out.read_bytes())
    acc, views = referenced(doc.json)
    assert acc == set(range(len(doc.json["accessors"])))
    assert views == set(range(len(doc.json["bufferViews"])))
    used = sum(v["byteLength"] for v in doc.json["bufferViews"])
    assert doc.json["buffers"][0]["byteLength"] <= used + ALIGN * len(doc.json["bufferViews"])
    for i in range(5):  # and the animation is what it was
        assert np.abs(sample_animation(out, i / 30) - frames[i]).max() <= 1e-5 * mesh.bbox_diagonal


def test_a_rigged_animated_file_loses_its_skin_clips_and_targets(tmp_path: Path) -> None:
    """The skinned, morphed, animated case: what the export dropped is no longer written."""
    data = GOOD_CASES["skinned_animated.glb"]()
    src = parse_gltf(data).json
    mesh = load_mesh(data)
    out = tmp_path / "out.glb"
    export_animated_glb(mesh, wave_frames(mesh.vertices, 3, 0.05), np.arange(3) / 30, out)
    doc = parse_gltf(out.read_bytes()).json
    assert "skins" not in doc and len(doc["animations"]) == 1  # only the export's own weights clip
    prim = doc["meshes"][0]["primitives"][0]
    assert set(prim["attributes"]) == {"POSITION", "TEXCOORD_0"} and len(prim["targets"]) == 3
    # the source's 11 accessors (POSITION, TEXCOORD_0, indices, JOINTS_0, WEIGHTS_0, a target, the inverse
    # bind matrices, two clips' times and values) -> POSITION (rewritten: the shown pose), TEXCOORD_0,
    # indices, 3 targets, the export clip's times and weights
    assert len(src["accessors"]) == 11 and len(doc["accessors"]) == 3 + 3 + 2


def _doc_with_clutter() -> tuple[dict, bytes]:
    """A document whose buffer has unreferenced accessors and views among used ones: an interleaved view
    shared by two attributes, a sparse accessor, an image in a view."""
    w = AssetWriter()
    v, f, uv = grid_surface(4, seam=False)
    prim = w.primitive(v, f, material=w.material((1, 1, 1, 1), textured=True))
    w.bin.add_accessor(np.arange(7, dtype=np.float32)[:, None], "SCALAR")  # unreferenced
    inter = np.concatenate([v, uv, np.zeros((len(v), 1), np.float32)], 1)  # 24-byte rows: xyz, uv, pad
    view = w.bin.add_view(inter.tobytes(), 34962)
    w.doc["bufferViews"][view]["byteStride"] = 24
    w.doc["accessors"] += [
        {"bufferView": view, "componentType": 5126, "count": len(v), "type": "VEC3"},  # unreferenced
        {"bufferView": view, "byteOffset": 12, "componentType": 5126, "count": len(v), "type": "VEC2"},
    ]
    prim["attributes"]["TEXCOORD_0"] = len(w.doc["accessors"]) - 1
    w.bin.add_view(b"\x01" * 1000)  # an unreferenced view
    idx = w.bin.add_view(np.array([1, 5], np.uint16).tobytes())
    vals = w.bin.add_view(np.full((2, 3), 0.25, np.float32).tobytes())
    w.doc["accessors"].append({"componentType": 5126, "count": len(v), "type": "VEC3", "sparse": {
        "count": 2, "indices": {"bufferView": idx, "componentType": 5123}, "values": {"bufferView": vals}}})
    prim["targets"] = [{"POSITION": len(w.doc["accessors"]) - 1}]
    w.node(mesh=w.mesh([prim]))
    data = w.bin.data()
    w.doc["buffers"] = [{"byteLength": len(data)}]
    return w.doc, data


def _uses(doc) -> dict[str, bytes]:
    out = {}
    p = doc.json["meshes"][0]["primitives"][0]
    for k, a in p["attributes"].items():
        out[k] = doc.accessor(a).tobytes()
    out["indices"] = doc.accessor(p["indices"]).tobytes()
    out["target"] = doc.accessor(p["targets"][0]["POSITION"]).tobytes()
    view = doc.json["bufferViews"][doc.json["images"][0]["bufferView"]]
    out["image"] = doc.buffers[0][view.get("byteOffset", 0) : view.get("byteOffset", 0) + view["byteLength"]]
    return out


def test_compaction_keeps_every_used_byte_and_its_alignment(tmp_path: Path) -> None:
    doc_json, data = _doc_with_clutter()
    before = parse_gltf(_glb(doc_json, data, None, tmp_path / "a.glb"))
    pruned = copy.deepcopy(doc_json)
    old_views = copy.deepcopy(doc_json["bufferViews"])
    plan = compact(pruned, len(data))
    assert plan is not None and plan.dropped_accessors == 2 and plan.dropped_views == 2  # with the scalar, its view
    assert plan.dropped_bytes >= 1000 + 7 * 4 and plan.size <= len(data) - 1000
    for old, _length, new in plan.ranges:
        assert new % ALIGN == old % ALIGN
    pruned["buffers"] = [{"byteLength": plan.size}]
    after = parse_gltf(_glb(pruned, data, plan, tmp_path / "b.glb"))
    assert _uses(after) == _uses(before)
    assert len(after.json["bufferViews"]) == len(old_views) - 2


def _glb(doc_json: dict, data: bytes, plan, path: Path) -> bytes:
    from worker.gltf import BinaryBuilder

    b = BinaryBuilder({"bufferViews": [], "accessors": []}, data)
    write_glb_file(path, doc_json, b, plan)
    return path.read_bytes()


def test_a_document_with_an_unknown_extension_is_left_as_it_is() -> None:
    doc_json, data = _doc_with_clutter()
    doc_json["nodes"][0]["extensions"] = {"EXT_mesh_gpu_instancing": {"attributes": {"TRANSLATION": 0}}}
    before = json.dumps(doc_json, sort_keys=True)
    assert compact(doc_json, len(data)) is None
    assert json.dumps(doc_json, sort_keys=True) == before


def test_a_document_with_a_bad_reference_is_left_as_it_is() -> None:
    """References are checked before anything is renumbered: a refusal leaves the document whole."""
    doc_json, data = _doc_with_clutter()
    doc_json["images"][0]["bufferView"] = 99
    before = json.dumps(doc_json, sort_keys=True)
    assert compact(doc_json, len(data)) is None
    assert json.dumps(doc_json, sort_keys=True) == before
    doc_json, data = _doc_with_clutter()
    assert compact(doc_json, len(data) - 8) is None  # a view past the end of the buffer
