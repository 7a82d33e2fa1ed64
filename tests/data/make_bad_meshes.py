"""Writes the corpus of bad mesh files into tests/data/bad/ and their expected errors into mesh_cases.json.

Run from the repository root: ``python tests/data/make_bad_meshes.py``. Deterministic; the files are
committed so the tests and the service can use them without running this.
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tests.gltf_cases import AssetWriter, box, draco_compressed  # noqa: E402
from worker.gltf import write_glb  # noqa: E402

OUT = ROOT / "tests" / "data" / "bad"


def _glb_from(doc: dict, bin_data: bytes = b"") -> bytes:
    return write_glb(doc, bin_data)


def _simple() -> AssetWriter:
    w = AssetWriter()
    v, f = box()
    w.node(mesh=w.mesh([w.primitive(v, f)]))
    return w


def _split(glb: bytes) -> tuple[dict, bytes]:
    json_len = struct.unpack_from("<I", glb, 12)[0]
    doc = json.loads(glb[20 : 20 + json_len])
    bin_data = glb[20 + json_len + 8 :]
    return doc, bin_data


def cases() -> dict[str, tuple[bytes, dict]]:
    out: dict[str, tuple[bytes, dict]] = {}
    good = _simple().glb()
    rng = np.random.default_rng(7)

    out["mesh_truncated.glb"] = (good[: len(good) // 2], {"code": "invalid_mesh", "reason": "truncated"})
    out["mesh_random_bytes.glb"] = (rng.bytes(4096), {"code": "invalid_mesh", "reason": "not_gltf"})
    out["mesh_empty.glb"] = (b"", {"code": "invalid_mesh", "reason": "not_gltf"})
    out["mesh_text.glb"] = (b"this is not a mesh\n" * 20, {"code": "invalid_mesh", "reason": "not_gltf"})
    out["mesh_png_named.glb"] = (b"\x89PNG\r\n\x1a\n" + rng.bytes(200), {"code": "invalid_mesh", "reason": "not_gltf"})

    doc, bin_data = _split(good)
    ext = json.loads(json.dumps(doc))
    ext["buffers"][0]["uri"] = "mesh.bin"
    out["mesh_external_uri.gltf"] = (json.dumps(ext).encode(), {"code": "invalid_mesh", "reason": "external_uri"})

    http = json.loads(json.dumps(doc))
    http["buffers"][0]["uri"] = "https://example.com/mesh.bin"
    out["mesh_http_uri.gltf"] = (json.dumps(http).encode(), {"code": "invalid_mesh", "reason": "external_uri"})

    img = json.loads(json.dumps(doc))
    img["images"] = [{"uri": "../../etc/passwd.png"}]
    out["mesh_external_image.glb"] = (_glb_from(img, bin_data), {"code": "invalid_mesh", "reason": "external_uri"})

    duri = json.loads(json.dumps(doc))
    duri["buffers"].append({"byteLength": 4, "uri": "data:application/octet-stream;base64,AAAAAA=="})
    out["mesh_data_uri_in_glb.glb"] = (_glb_from(duri, bin_data), {"code": "invalid_mesh", "reason": "data_uri"})

    w = AssetWriter()
    pts = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32)
    w.node(mesh=w.mesh([w.primitive(pts, None, mode=0)]))
    out["mesh_points_only.glb"] = (w.glb(), {"code": "invalid_mesh", "reason": "non_triangle_primitive"})

    w = AssetWriter()
    w.node(mesh=w.mesh([w.primitive(pts, None, mode=1)]))
    out["mesh_lines.glb"] = (w.glb(), {"code": "invalid_mesh", "reason": "non_triangle_primitive"})

    zero = json.loads(json.dumps(doc))
    pos = zero["meshes"][0]["primitives"][0]["attributes"]["POSITION"]
    zero["accessors"][pos]["count"] = 0
    zero["accessors"][pos].pop("min")
    zero["accessors"][pos].pop("max")
    del zero["meshes"][0]["primitives"][0]["indices"]
    out["mesh_zero_vertices.glb"] = (_glb_from(zero, bin_data), {"code": "invalid_mesh", "reason": "no_vertices"})

    huge = json.loads(json.dumps(doc))
    huge["accessors"][pos]["count"] = 10**9
    out["mesh_count_1e9.glb"] = (
        _glb_from(huge, bin_data),
        {"code": "invalid_mesh", "reason": "accessor_out_of_bounds"},
    )

    view_oob = json.loads(json.dumps(doc))
    view_oob["bufferViews"][0]["byteLength"] = 10**8
    out["mesh_bufferview_oob.glb"] = (
        _glb_from(view_oob, bin_data),
        {"code": "invalid_mesh", "reason": "accessor_out_of_bounds"},
    )

    w = AssetWriter()
    v, f = box()
    w.node(mesh=w.mesh([w.primitive(v, (f + 100).astype(np.uint16))]))
    out["mesh_index_out_of_range.glb"] = (w.glb(), {"code": "invalid_mesh", "reason": "index_out_of_range"})

    nan_bin = bytearray(bin_data)
    first = doc["bufferViews"][doc["accessors"][pos]["bufferView"]].get("byteOffset", 0)
    struct.pack_into("<f", nan_bin, first + 12 * 3, float("nan"))  # x of vertex 3
    out["mesh_nan.glb"] = (_glb_from(doc, bytes(nan_bin)), {"code": "invalid_mesh", "reason": "non_finite"})

    v1 = bytearray(good)
    struct.pack_into("<I", v1, 4, 1)
    out["mesh_glb_version1.glb"] = (bytes(v1), {"code": "invalid_mesh", "reason": "unsupported_version"})

    nomesh = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"name": "empty"}]}
    out["mesh_no_meshes.glb"] = (_glb_from(nomesh), {"code": "invalid_mesh", "reason": "no_vertices"})

    basisu = json.loads(json.dumps(doc))
    basisu["extensionsUsed"] = ["KHR_texture_basisu"]
    basisu["extensionsRequired"] = ["KHR_texture_basisu"]
    out["mesh_ktx2_required.glb"] = (
        _glb_from(basisu, bin_data),
        {"code": "invalid_mesh", "reason": "unsupported_extension"},
    )

    # meshopt (decoded, worker/meshopt.py): the fixture's compressed bytes zeroed past each stream's header
    mdoc, mbin = _split((ROOT / "tests" / "data" / "meshopt" / "gltfpack.glb").read_bytes())
    corrupt = bytearray(mbin)
    for view in mdoc["bufferViews"]:
        ext = view.get("extensions", {}).get("EXT_meshopt_compression")
        if ext:
            start = ext.get("byteOffset", 0)
            corrupt[start + 1 : start + ext["byteLength"]] = b"\xff" * (ext["byteLength"] - 1)
    out["mesh_meshopt_corrupt.glb"] = (
        _glb_from(mdoc, bytes(corrupt)), {"code": "invalid_mesh", "reason": "meshopt_decode_failed"}
    )

    # Draco (decoded, worker/draco.py): compressed bytes the decoder refuses, and data that decodes to
    # fewer vertices than the accessors declare
    ddoc, dbin = _split(draco_compressed())
    dprim = ddoc["meshes"][0]["primitives"][0]
    view = ddoc["bufferViews"][dprim["extensions"]["KHR_draco_mesh_compression"]["bufferView"]]
    start, length = view.get("byteOffset", 0), view["byteLength"]
    corrupt = bytearray(dbin)
    corrupt[start : start + length] = b"\x00" * length
    out["mesh_draco_corrupt.glb"] = (
        _glb_from(ddoc, bytes(corrupt)), {"code": "invalid_mesh", "reason": "draco_decode_failed"}
    )
    ddoc["accessors"][dprim["attributes"]["POSITION"]]["count"] += 1
    out["mesh_draco_count_mismatch.glb"] = (_glb_from(ddoc, dbin), {"code": "invalid_mesh", "reason": "malformed"})

    broken = bytearray(good)
    json_len = struct.unpack_from("<I", good, 12)[0]
    broken[20 : 20 + 10] = b"{{{{{{{{{{"
    assert json_len > 10
    out["mesh_bad_json.glb"] = (bytes(broken), {"code": "invalid_mesh", "reason": "malformed"})

    cyc = json.loads(json.dumps(doc))
    cyc["nodes"].append({"children": [2]})
    cyc["nodes"].append({"children": [1]})
    cyc["nodes"][0]["children"] = [1]
    out["mesh_node_cycle.glb"] = (_glb_from(cyc, bin_data), {"code": "invalid_mesh", "reason": "malformed"})

    out["mesh_over_limit.glb"] = (
        good,
        {"code": "mesh_too_large", "reason": "too_many_vertices", "options": {"max_vertices": 10}},
    )
    return out


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    table = {}
    for name, (data, expected) in cases().items():
        (OUT / name).write_bytes(data)
        table[name] = expected
    (OUT / "mesh_cases.json").write_text(json.dumps(table, indent=2, sort_keys=True) + "\n")
    print(f"wrote {len(table)} bad mesh files to {OUT}")


if __name__ == "__main__":
    main()
