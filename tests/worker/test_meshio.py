"""Mesh loading, animated export and its evaluation: round trips, the Khronos validator, bad input."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import DEV_DIR, ROOT, dev_clips
from tests.gltf_cases import GOOD_CASES
from worker.errors import InvalidParameters, RDMeshError
from worker.meshio import export_animated_glb, load_mesh, sample_animation

BAD_DIR = ROOT / "tests" / "data" / "bad"
MESH_CASES = json.loads((BAD_DIR / "mesh_cases.json").read_text())


def wave_frames(vertices: np.ndarray, T: int, amplitude: float) -> np.ndarray:
    """A smooth, non-rigid motion of every vertex: (T, N, 3)."""
    t = (np.arange(T) / max(T - 1, 1))[:, None]  # (T, 1)
    phase = (vertices @ np.array([3.0, 5.0, 7.0]) / (np.abs(vertices).max() + 1e-9))[None]  # (1, N)
    offs = np.stack([np.sin(2 * np.pi * t + phase), np.cos(3 * t + phase), 0.5 * t + 0 * phase], -1)
    return vertices[None] + amplitude * offs


def check_round_trip(src: Path | bytes, frames: np.ndarray, times: np.ndarray, out: Path, **kw) -> float:
    mesh = load_mesh(src)
    export_animated_glb(mesh, frames, times, out, **kw)
    diag = mesh.bbox_diagonal
    worst = 0.0
    for i in range(len(times)):
        got = sample_animation(out, float(times[i]))
        assert got.shape == frames[i].shape
        worst = max(worst, float(np.abs(got - frames[i]).max()) / diag)
    return worst


# ---------------------------------------------------------------------- loading
@pytest.mark.parametrize("clip", dev_clips(), ids=lambda p: p.name)
def test_load_dev_mesh_matches_ground_truth_order(clip: Path) -> None:
    gt = np.load(clip / "gt.npz")
    mesh = load_mesh(clip / "mesh.glb")
    np.testing.assert_array_equal(mesh.vertices, gt["rest"].astype(np.float64))
    np.testing.assert_array_equal(mesh.faces, gt["faces"].astype(np.int64))
    # The weld maps back exactly and merges the seams' duplicates.
    np.testing.assert_array_equal(mesh.welded_vertices[mesh.weld_inverse], mesh.vertices)
    assert mesh.n_welded == len(np.unique(mesh.vertices, axis=0))


def test_node_transforms_and_order() -> None:
    """World transforms follow the hierarchy; vertices are concatenated in node index order."""
    import trimesh

    data = GOOD_CASES["nodes_with_transforms.glb"]()
    mesh = load_mesh(data)
    assert [i.node for i in mesh.instances] == sorted(i.node for i in mesh.instances)
    scene = trimesh.load(trimesh.util.wrap_as_stream(data), file_type="glb", process=False)
    # trimesh gives each instance by node name; compare instance by instance with its world transform.
    for inst in mesh.instances:
        node_name = scene.graph.nodes_geometry
        assert node_name  # scene has geometry
        ours = mesh.vertices[inst.start : inst.start + inst.count]
        matches = []
        for name in scene.graph.nodes_geometry:
            transform, geom = scene.graph[name]
            theirs = trimesh.transform_points(np.asarray(scene.geometry[geom].vertices), transform)
            if theirs.shape == ours.shape:
                matches.append(float(np.abs(theirs - ours).max()))
        assert min(matches) < 1e-6


def test_uv_seams_weld_and_keep_order() -> None:
    mesh = load_mesh(GOOD_CASES["uv_seams_textured.glb"]())
    assert mesh.n_vertices == 72 and mesh.n_welded == 64
    np.testing.assert_array_equal(mesh.welded_vertices[mesh.weld_inverse], mesh.vertices)
    # Welded faces use welded indices only and keep every non-degenerate triangle.
    assert mesh.welded_faces.max() < mesh.n_welded
    assert len(mesh.welded_faces) == len(mesh.faces)


def test_seam_copies_a_float32_step_apart_weld() -> None:
    """A UV seam whose copies the exporter rounded one float32 step off (train-asset kenney_mini_male_a has 115
    such pairs) welds as an exact one: unwelded, the model and the refinement tore the mesh open there."""
    from model.weld import weld_radius
    from tests.gltf_cases import AssetWriter, grid_surface

    v, f, uv = grid_surface(8, seam=True)
    v[64:] = np.nextafter(v[64:], np.float32(np.inf))  # the 8 seam copies
    w = AssetWriter()
    w.node(mesh=w.mesh([w.primitive(v, f, uvs=uv)]))
    mesh = load_mesh(w.glb())
    assert (mesh.vertices[64:] != mesh.vertices[8 * np.arange(8) + 4]).any(axis=1).all()
    assert mesh.n_vertices == 72 and mesh.n_welded == 64
    np.testing.assert_array_equal(mesh.weld_inverse[64:], mesh.weld_inverse[8 * np.arange(8) + 4])
    assert np.abs(mesh.welded_vertices[mesh.weld_inverse] - mesh.vertices).max() <= weld_radius(mesh.vertices)
    assert len(mesh.welded_faces) == len(mesh.faces)


def test_embedded_gltf_and_strips_load() -> None:
    assert load_mesh(GOOD_CASES["embedded.gltf"]()).n_vertices == 20
    m = load_mesh(GOOD_CASES["unindexed_and_strip.glb"]())
    assert m.faces.shape == (12 + 4, 3)


# ---------------------------------------------------------------------- export round trips
@pytest.mark.parametrize("name", sorted(GOOD_CASES))
def test_round_trip_edge_cases(name: str, tmp_path: Path) -> None:
    data = GOOD_CASES[name]()
    mesh = load_mesh(data)
    T = 12
    times = np.arange(T) / 24.0
    frames = wave_frames(mesh.vertices, T, 0.1 * mesh.bbox_diagonal)
    err = check_round_trip(data, frames, times, tmp_path / "out.glb")
    assert err <= 1e-5
    # Halfway between two keyframes the linear morph weights give the mean of the two frames.
    mid = sample_animation(tmp_path / "out.glb", 0.5 * (times[4] + times[5]))
    assert np.abs(mid - 0.5 * (frames[4] + frames[5])).max() <= 1e-5 * mesh.bbox_diagonal


@pytest.mark.parametrize("clip", dev_clips(), ids=lambda p: p.name)
def test_round_trip_dev_clip(clip: Path, tmp_path: Path) -> None:
    gt = np.load(clip / "gt.npz")
    times = gt["frame_times"].astype(np.float64)
    out = tmp_path / "anim.glb"
    mesh = load_mesh(clip / "mesh.glb")
    stats = export_animated_glb(mesh, gt["seq"], times, out)
    assert stats.bytes_per_vertex_frame == 12.0
    diag = mesh.bbox_diagonal
    for i in range(len(times)):
        assert np.abs(sample_animation(out, float(times[i])) - gt["seq"][i]).max() <= 1e-5 * diag
    for i in (0, 31, 62):
        mid = sample_animation(out, 0.5 * (times[i] + times[i + 1]))
        assert np.abs(mid - 0.5 * (gt["seq"][i] + gt["seq"][i + 1])).max() <= 1e-5 * diag


def test_int16_quantised_targets(tmp_path: Path) -> None:
    clip = dev_clips()[0]
    gt = np.load(clip / "gt.npz")
    mesh = load_mesh(clip / "mesh.glb")
    out = tmp_path / "q.glb"
    stats = export_animated_glb(mesh, gt["seq"], gt["frame_times"], out, quantize="int16")
    assert stats.bytes_per_vertex_frame == 8.0  # SHORT VEC3 padded to the 4-byte vertex stride
    # Quantisation step is peak/32767: error within half a step of the largest displacement.
    delta_peak = np.abs(gt["seq"] - mesh.vertices[None]).max()
    bound = 0.5 * delta_peak / 32767 * 1.01 + 1e-6 * mesh.bbox_diagonal
    for i in range(0, 64, 9):
        assert np.abs(sample_animation(out, float(gt["frame_times"][i])) - gt["seq"][i]).max() <= bound


def test_validator_accepts_every_export(gltf_validator, tmp_path: Path) -> None:
    """The Khronos validator reports 0 errors for every export: dev assets, edge cases, both encodings."""
    files = []
    for clip in dev_clips():
        gt = np.load(clip / "gt.npz")
        mesh = load_mesh(clip / "mesh.glb")
        for q in ("float32", "int16"):
            out = tmp_path / f"{clip.name}_{q}.glb"
            export_animated_glb(mesh, gt["seq"][:16], gt["frame_times"][:16], out, quantize=q)
            files.append(out)
    for name, build in GOOD_CASES.items():
        src = tmp_path / name
        src.write_bytes(build())
        files.append(src)  # the inputs themselves are valid glTF
        mesh = load_mesh(src)
        for q in ("float32", "int16"):
            out = tmp_path / f"{name}_{q}.anim.glb"
            export_animated_glb(mesh, wave_frames(mesh.vertices, 6, 0.05), np.arange(6) / 30, out, quantize=q)
            files.append(out)
    reports = gltf_validator.validate(*files)
    bad = [(r["file"], [m for m in r["messages"] if m["severity"] == 0]) for r in reports if r["errors"] != 0]
    assert not bad, bad
    # and no export holds data nothing uses (worker/gltf_prune.py): the skinned case's skin and clips were
    # 9 unused accessors before
    inputs = {str(tmp_path / name) for name in GOOD_CASES}
    unused = [(r["file"], m["pointer"]) for r in reports if r["file"] not in inputs for m in r["messages"]
              if m["code"] == "UNUSED_OBJECT" and m["pointer"].startswith(("/accessors", "/bufferViews"))]
    assert not unused, unused
    assert len(reports) >= 4 * 2 + len(GOOD_CASES) * 3 or not DEV_DIR.is_dir()


def test_validator_catches_a_broken_file(gltf_validator, tmp_path: Path) -> None:
    """The validator check can fail: a file with a morph target of the wrong length is reported."""
    mesh = load_mesh(GOOD_CASES["uv_seams_textured.glb"]())
    out = tmp_path / "ok.glb"
    export_animated_glb(mesh, wave_frames(mesh.vertices, 3, 0.05), np.arange(3) / 30, out)
    from worker.gltf import parse_gltf, write_glb

    doc = parse_gltf(out.read_bytes())
    doc.json["accessors"][doc.json["meshes"][0]["primitives"][0]["targets"][0]["POSITION"]]["count"] -= 1
    broken = tmp_path / "broken.glb"
    broken.write_bytes(write_glb(doc.json, doc.buffers[0]))
    (report,) = gltf_validator.validate(broken)
    assert report["errors"] > 0


def test_export_rejects_bad_frames(tmp_path: Path) -> None:
    mesh = load_mesh(GOOD_CASES["uv_seams_textured.glb"]())
    frames = wave_frames(mesh.vertices, 4, 0.1)
    with pytest.raises(InvalidParameters):
        export_animated_glb(mesh, frames[:, :10], np.arange(4.0), tmp_path / "x.glb")
    with pytest.raises(InvalidParameters):
        export_animated_glb(mesh, frames, np.array([0.0, 0.2, 0.1, 0.3]), tmp_path / "x.glb")
    frames[1, 0, 0] = np.nan
    with pytest.raises(InvalidParameters):
        export_animated_glb(mesh, frames, np.arange(4.0), tmp_path / "x.glb")


def test_sample_clamps_outside_the_keyframes(tmp_path: Path) -> None:
    mesh = load_mesh(GOOD_CASES["multi_material.glb"]())
    frames = wave_frames(mesh.vertices, 5, 0.1)
    out = tmp_path / "a.glb"
    export_animated_glb(mesh, frames, np.arange(5) / 10 + 1.0, out)
    np.testing.assert_allclose(sample_animation(out, 0.0), frames[0], atol=1e-6)
    np.testing.assert_allclose(sample_animation(out, 9.0), frames[-1], atol=1e-6)


# ---------------------------------------------------------------------- Draco
@pytest.mark.parametrize("preserve_order", [True, False], ids=["encoder_order", "reordered"])
def test_draco_primitive_decodes_to_the_uncompressed_mesh(preserve_order: bool) -> None:
    """The decoded grid has the triangles of the grid that was compressed, each corner within the 14-bit
    quantisation of its position; the extension is gone from the document the export copies."""
    from scipy.spatial import cKDTree

    from tests.gltf_cases import grid_surface

    mesh = load_mesh(GOOD_CASES["draco_compressed.glb"]() if not preserve_order else _draco(True))
    v, f, _ = grid_surface(8, seam=True)
    grid = mesh.instances[0]
    dec_v = mesh.vertices[grid.start : grid.start + grid.count]
    dec_f = mesh.faces[(mesh.faces >= grid.start).all(1) & (mesh.faces < grid.start + grid.count).all(1)] - grid.start
    dist, nearest = cKDTree(v).query(dec_v)
    step = np.ptp(v, axis=0).max() / (2**14 - 1)
    assert dist.max() <= step  # each decoded vertex is a grid vertex, within the quantisation
    key = lambda tri: frozenset(map(tuple, np.round(v[tri], 6)))  # noqa: E731 - a triangle by its corners
    assert {key(nearest[t]) for t in dec_f} == {key(t) for t in f}
    if preserve_order:  # the encoder kept the order: vertex i is grid vertex i
        assert dec_v.shape == v.shape and np.abs(dec_v - v).max() <= step
    assert "KHR_draco_mesh_compression" not in json.dumps(mesh.document.json)
    assert mesh.instances[1].count == 24  # the uncompressed box beside it is read as before


def test_appearance_extensions_pass_through(tmp_path: Path) -> None:
    """A file that requires texture / material extensions loads, and its export requires them too; one that
    requires a geometry extension we cannot decode is still refused."""
    from worker.gltf import parse_gltf

    mesh = load_mesh(GOOD_CASES["webp_texture_required.glb"]())
    out = tmp_path / "webp.glb"
    export_animated_glb(mesh, wave_frames(mesh.vertices, 3, 0.05), np.arange(3) / 30, out)
    doc = parse_gltf(out.read_bytes()).json
    assert {"EXT_texture_webp", "KHR_materials_unlit"} <= set(doc["extensionsRequired"])
    assert doc["textures"][0]["extensions"]["EXT_texture_webp"]["source"] == 0
    with pytest.raises(RDMeshError) as info:
        load_mesh(BAD_DIR / "mesh_ktx2_required.glb")
    assert info.value.reason == "unsupported_extension"


MESHOPT_DIR = ROOT / "tests" / "data" / "meshopt"


def _accessor_by_use(doc) -> dict[str, np.ndarray]:
    """Every accessor a document's meshes and animations read, keyed by where it is used (accessor numbering
    differs between writers)."""
    out = {}
    for mi, m in enumerate(doc.json["meshes"]):
        for pi, p in enumerate(m["primitives"]):
            for sem, acc in p["attributes"].items():
                out[f"mesh {mi} primitive {pi} {sem}"] = doc.accessor(acc)
            if "indices" in p:
                out[f"mesh {mi} primitive {pi} indices"] = doc.accessor(p["indices"])
    for ai, anim in enumerate(doc.json.get("animations", [])):
        for si, smp in enumerate(anim["samplers"]):
            out[f"animation {ai} sampler {si} input"] = doc.accessor(smp["input"])
            out[f"animation {ai} sampler {si} output"] = doc.accessor(smp["output"])
    return out


@pytest.mark.parametrize("name", ["gltfpack", "gltf_transform"])
def test_meshopt_decodes_like_the_reference_decoder(name: str) -> None:
    """Each fixture (written by gltfpack or gltf-transform, every mode and filter of EXT_meshopt_compression
    among them) decodes to exactly what the reference decoder (meshoptimizer, through gltf-transform's
    `copy`) wrote for it: every attribute, index and animation accessor, and so the mesh we read."""
    ours = load_mesh(MESHOPT_DIR / f"{name}.glb")
    ref = load_mesh(MESHOPT_DIR / f"{name}_decoded.glb")
    assert np.array_equal(ours.vertices, ref.vertices) and np.array_equal(ours.faces, ref.faces)
    a, b = _accessor_by_use(ours.document), _accessor_by_use(ref.document)
    assert a.keys() == b.keys() and len(a) >= 8
    for key in a:
        assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key
    assert "EXT_meshopt_compression" not in json.dumps(ours.document.json)


def test_meshopt_filters_and_modes_are_covered() -> None:
    """The fixtures hold every mode and filter, so the reference comparison above exercises each."""
    from worker.gltf import parse_gltf

    seen = set()
    for name in ("gltfpack", "gltf_transform"):
        data = (MESHOPT_DIR / f"{name}.glb").read_bytes()
        doc = json.loads(data[20 : 20 + int.from_bytes(data[12:16], "little")])
        for view in doc["bufferViews"]:
            ext = view.get("extensions", {}).get("EXT_meshopt_compression")
            if ext:
                seen.add((ext["mode"], ext.get("filter", "NONE"), ext["byteStride"]))
        parse_gltf(data)  # and it parses
    modes = {m for m, _, _ in seen}
    filters = {(f, s) for _, f, s in seen}
    assert modes == {"ATTRIBUTES", "TRIANGLES", "INDICES"}
    assert {("OCTAHEDRAL", 4), ("OCTAHEDRAL", 8), ("QUATERNION", 8), ("EXPONENTIAL", 12)} <= filters


def test_meshopt_fallback_buffer_is_never_read(tmp_path: Path) -> None:
    """A fallback buffer that names a file beside the glTF (as gltfpack writes for .gltf output) is not read:
    the compressed views replace everything it would hold. The export holds one buffer."""
    from worker.gltf import parse_gltf, write_glb

    data = (MESHOPT_DIR / "gltfpack.glb").read_bytes()
    n = int.from_bytes(data[12:16], "little")
    doc, bin_data = json.loads(data[20 : 20 + n]), data[20 + n + 8 :]
    fallback = [b for b in doc["buffers"] if b.get("extensions", {}).get("EXT_meshopt_compression", {}).get("fallback")]
    assert fallback
    for buf in fallback:
        buf["uri"] = "missing.fallback.bin"
    mesh = load_mesh(write_glb(doc, bin_data))
    assert np.array_equal(mesh.vertices, load_mesh(MESHOPT_DIR / "gltfpack_decoded.glb").vertices)
    out = tmp_path / "out.glb"
    export_animated_glb(mesh, wave_frames(mesh.vertices, 3, 0.05), np.arange(3) / 30, out)
    assert len(parse_gltf(out.read_bytes()).json["buffers"]) == 1


def test_meshopt_decoded_size_is_bounded_before_decoding(monkeypatch: pytest.MonkeyPatch) -> None:
    import worker.gltf

    monkeypatch.setattr(worker.gltf, "MAX_DECODED_BYTES", 1000)
    with pytest.raises(RDMeshError) as info:
        load_mesh(MESHOPT_DIR / "gltfpack.glb")
    assert (info.value.code, info.value.reason) == ("mesh_too_large", "file_too_large")


def _draco(preserve_order: bool) -> bytes:
    from tests.gltf_cases import draco_compressed

    return draco_compressed(preserve_order=preserve_order)


def test_draco_vertex_budget_is_checked_before_decoding(monkeypatch: pytest.MonkeyPatch) -> None:
    """The vertices a compressed primitive declares count against the budget before the decoder runs."""
    import DracoPy

    data = GOOD_CASES["draco_compressed.glb"]()  # 72 compressed grid vertices and a 24-vertex box
    calls = []
    monkeypatch.setattr(DracoPy, "decode", lambda data: calls.append(data))
    with pytest.raises(RDMeshError) as info:
        load_mesh(data, max_vertices=50)
    assert (info.value.code, info.value.reason) == ("mesh_too_large", "too_many_vertices")
    assert calls == []


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize("name", sorted(MESH_CASES))
def test_bad_mesh_gives_documented_code(name: str) -> None:
    expected = MESH_CASES[name]
    with pytest.raises(RDMeshError) as info:
        load_mesh(BAD_DIR / name, **expected.get("options", {}))
    assert (info.value.code, info.value.reason) == (expected["code"], expected["reason"])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), name=st.sampled_from(["multi_material.glb", "draco_compressed.glb", "meshopt_gltfpack.glb"]))
def test_mutated_glb_never_crashes(data: st.DataObject, name: str) -> None:
    """Random byte edits of a valid GLB (a Draco one too) either load or raise our typed error, never anything
    else."""
    base = bytearray(GOOD_CASES[name]())
    n_edits = data.draw(st.integers(1, 8))
    for _ in range(n_edits):
        pos = data.draw(st.integers(0, len(base) - 1))
        base[pos] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        base = base[: data.draw(st.integers(0, len(base)))]
    with contextlib.suppress(RDMeshError):
        load_mesh(bytes(base))


JSON_VALUES = [None, -1, 0, 1, 2, 3, 7, 10**9, -(10**9), 2**31, 1.5, "x", [], {}, [1, 2], True, 5126, "VEC3", 4]


def _json_paths(obj, prefix=()):
    if prefix:
        yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _json_paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _json_paths(v, (*prefix, i))


@pytest.mark.parametrize(
    "name", ["nodes_with_transforms.glb", "multi_material.glb", "draco_compressed.glb", "meshopt_gltf_transform.glb"]
)
def test_json_value_fuzz_gives_typed_errors(name: str, tmp_path: Path) -> None:
    """Wrong JSON types and dangling references anywhere give invalid_mesh; loads that succeed also export."""
    from worker.gltf import parse_gltf, write_glb

    src = parse_gltf(GOOD_CASES[name]())
    paths = list(_json_paths(src.json))
    rng = np.random.default_rng(3)
    outcomes: dict[str, int] = {}
    for _ in range(300):
        doc = json.loads(json.dumps(src.json))
        for _ in range(int(rng.integers(1, 4))):
            path = paths[int(rng.integers(len(paths)))]
            parent = doc
            try:
                for key in path[:-1]:
                    parent = parent[key]
                parent[path[-1]] = JSON_VALUES[int(rng.integers(len(JSON_VALUES)))]
            except (KeyError, IndexError, TypeError):
                continue
        data = write_glb(doc, src.buffers[0])
        try:
            mesh = load_mesh(data)
            export_animated_glb(
                mesh, np.stack([mesh.vertices, mesh.vertices + 0.01]), np.array([0, 0.1]), tmp_path / "f.glb"
            )
            outcomes["ok"] = outcomes.get("ok", 0) + 1
        except RDMeshError as exc:
            outcomes[exc.reason] = outcomes.get(exc.reason, 0) + 1
    # The structural checks, not the boundary catch-all, explain nearly every refusal.
    assert outcomes.get("malformed", 0) + outcomes.get("bad_reference", 0) > 100
    assert sum(outcomes.values()) == 300


def test_mesh_io_does_not_import_torch() -> None:
    """The service's upload checker loads meshes with this module; it must stay light (no torch)."""
    import subprocess
    import sys

    code = "import sys, worker.meshio; assert 'torch' not in sys.modules; print('ok')"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr
