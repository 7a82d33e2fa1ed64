"""Cross-check our glTF animation evaluator (worker.meshio.AnimatedAsset) against Blender.

Run with Blender's Python module in a scratch environment outside the repo ($SCRATCH; never a project dependency)::

    python3.11 -m venv "$SCRATCH/bpy-venv" && "$SCRATCH/bpy-venv/bin/pip" install bpy==4.2.0
    "$SCRATCH/bpy-venv/bin/python" tools/blender_crosscheck.py blender  ASSET.glb ... --times 12 --out blender.npz
    .venv/bin/python tools/blender_crosscheck.py compare blender.npz --json docs/data/blender_crosscheck.json

The ``blender`` step imports each file with Blender's glTF importer and writes, for every clip and
every sample time, the evaluated (armature + shape keys) world vertices of every mesh object,
converted back from Blender's Z-up to glTF's Y-up (``(x, y, z)_gltf = (x, z, -y)_blender``).
The ``compare`` step (project venv) evaluates the same times with ``AnimatedAsset`` and matches
Blender's vertices to ours by nearest neighbour on the trajectory (positions at all sample times
stacked into one vector, so coincident vertices that move differently are told apart; Blender's
importer reorders and splits vertices). It reports per clip the largest per-vertex distance
relative to the bounding-box diagonal of the clip's first sampled frame (each of our vertices
against its matched Blender vertex; Blender vertices left unmatched are counted, e.g. meshes of
nodes outside the default scene, which Blender imports and we leave out).

Sample times: ``--times K`` evenly spaced times over each clip's keyframe range, offset by a third
of the step so most of them fall between keyframes (interpolation is exercised, not just keys).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np


def sample_times(t0: float, t1: float, k: int) -> np.ndarray:
    """``k`` times over [t0, t1]: both ends and k-2 interior times off the regular grid."""
    if t1 <= t0:
        return np.full(k, t0)
    inner = t0 + (t1 - t0) * (np.arange(1, k - 1) + 1.0 / 3.0) / (k - 1)
    return np.concatenate([[t0], inner, [t1]])


def _strip_animations(path: str) -> str:
    """A temporary copy of a GLB without its ``animations`` (so Blender imports the nodes' own TRS)."""
    import struct
    import tempfile

    data = Path(path).read_bytes()
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + jlen])
    doc.pop("animations", None)
    raw = json.dumps(doc).encode()
    raw += b" " * (-len(raw) % 4)
    rest = data[20 + jlen :]
    out = struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(raw) + len(rest)) + struct.pack("<II", len(raw), 0x4E4F534A)
    with tempfile.NamedTemporaryFile(suffix=".glb", delete=False) as tmp:
        tmp.write(out + raw + rest)
    return tmp.name


def _default_pose(bpy, path: str) -> dict:
    """Pose-bone, object and shape-key values of the file's default (unanimated) pose, by name.

    Blender's importer takes bone rest poses from the inverse bind matrices and expresses a node's
    own TRS as a pose relative to them; importing a copy without animations gives exactly those
    poses for every bone (an imported clip overwrites them for the bones it keys).
    """
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=_strip_animations(path))
    scene = bpy.context.scene
    pose = {"objects": {}, "bones": {}, "keys": {}}
    for o in scene.objects:
        pose["objects"][o.name] = (tuple(o.location), tuple(o.rotation_quaternion), tuple(o.rotation_euler),
                                   tuple(o.scale))
        if o.type == "ARMATURE":
            for pb in o.pose.bones:
                pose["bones"][(o.name, pb.name)] = (tuple(pb.location), tuple(pb.rotation_quaternion),
                                                    tuple(pb.scale))
        if o.type == "MESH" and o.data.shape_keys is not None:
            for kb in o.data.shape_keys.key_blocks:
                pose["keys"][(o.name, kb.name)] = kb.value
    return pose


def _apply_pose(scene, pose: dict) -> None:
    for o in scene.objects:
        if o.name in pose["objects"]:
            o.location, o.rotation_quaternion, o.rotation_euler, o.scale = pose["objects"][o.name]
        if o.type == "ARMATURE":
            for pb in o.pose.bones:
                if (o.name, pb.name) in pose["bones"]:
                    pb.location, pb.rotation_quaternion, pb.scale = pose["bones"][(o.name, pb.name)]
        if o.type == "MESH" and o.data.shape_keys is not None:
            for kb in o.data.shape_keys.key_blocks:
                kb.value = pose["keys"].get((o.name, kb.name), kb.value)


# --------------------------------------------------------------------------- Blender side
def _blender_dump(paths: list[str], k: int, out: str) -> None:
    import bpy  # noqa: PLC0415 - only inside Blender's module

    result: dict[str, np.ndarray] = {}
    index: list[dict] = []
    for path in paths:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        rest_pose = _default_pose(bpy, path)
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.ops.import_scene.gltf(filepath=str(path))
        scene = bpy.context.scene
        fps = scene.render.fps / scene.render.fps_base
        # glTF animation name -> {id_block: action}, read from the NLA tracks the importer creates
        anims: dict[str, list[tuple[object, object]]] = {}
        blocks = []
        for o in scene.objects:
            if o.animation_data is not None:
                blocks.append(o)
            if o.type == "MESH" and o.data.shape_keys is not None and o.data.shape_keys.animation_data is not None:
                blocks.append(o.data.shape_keys)
        for blk in blocks:
            ad = blk.animation_data
            for tr in ad.nla_tracks:
                for st in tr.strips:
                    if st.action is not None:
                        anims.setdefault(tr.name, []).append((blk, st.action))
            if ad.action is not None and not ad.nla_tracks:
                anims.setdefault(ad.action.name, []).append((blk, ad.action))
        meshes = [o for o in scene.objects if o.type == "MESH"]
        for blk in blocks:  # nothing plays until a clip is chosen
            blk.animation_data.action = None
            for tr in blk.animation_data.nla_tracks:
                tr.mute = True
        # Blender keeps the last evaluated value of every property a clip does not key, whereas glTF falls
        # back to the node's own TRS / the mesh's default weights: restore those before each clip.
        for name, pairs in anims.items():
            for blk in blocks:
                blk.animation_data.action = None
            _apply_pose(scene, rest_pose)
            lo, hi = np.inf, -np.inf
            for blk, act in pairs:
                blk.animation_data.action = act
                fr = act.frame_range
                lo, hi = min(lo, fr[0]), max(hi, fr[1])
            # times that are keyframes of every F-curve of the clip (there no interpolation rule matters)
            key_sets = [{round(kp.co[0], 4) for kp in fc.keyframe_points} for _, act in pairs for fc in act.fcurves]
            keys = np.array(sorted(set.intersection(*key_sets))) if key_sets else np.zeros(0)
            if len(keys):
                keys = keys[np.unique(np.linspace(0, len(keys) - 1, min(k, len(keys))).round().astype(int))] / fps
            between = sample_times(lo / fps, hi / fps, k)
            times = np.concatenate([between, keys])
            frames = []
            for t in times:
                f = t * fps
                scene.frame_set(int(np.floor(f)), subframe=float(f - np.floor(f)))
                dg = bpy.context.evaluated_depsgraph_get()
                parts = []
                for o in meshes:
                    ev = o.evaluated_get(dg)
                    me = ev.to_mesh()
                    co = np.empty(len(me.vertices) * 3)
                    me.vertices.foreach_get("co", co)
                    co = co.reshape(-1, 3)
                    mw = np.array(ev.matrix_world)
                    w = co @ mw[:3, :3].T + mw[:3, 3]
                    parts.append(np.stack([w[:, 0], w[:, 2], -w[:, 1]], axis=1))
                    ev.to_mesh_clear()
                frames.append(np.concatenate(parts) if parts else np.zeros((0, 3)))
            key = f"{len(index)}"
            result[key] = np.stack(frames)
            index.append({"file": str(path), "animation": name, "times": times.tolist(), "n_between": len(between),
                          "key": key})
        print(f"{Path(path).name}: {len(anims)} clips", file=sys.stderr)
    result["index"] = np.frombuffer(json.dumps(index).encode(), dtype=np.uint8)
    np.savez_compressed(out, **result)


# --------------------------------------------------------------------------- our side
@contextlib.contextmanager
def _blender_quaternion_interpolation() -> Iterator[None]:
    """Evaluate LINEAR rotation channels as Blender plays them: per-component lerp, then normalise.

    Blender's importer turns glTF's LINEAR quaternion samplers into per-channel linear F-curves
    (hemisphere-aligned keys), which is nlerp, not the slerp the glTF spec asks for and we use.
    The two agree at keyframes and differ in between by an amount that grows with the rotation
    between keys; evaluating with nlerp isolates everything else (hierarchy, skins, morphs, the
    other samplers) for a comparison at arbitrary times.
    """
    import worker.meshio as meshio

    def nlerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
        q0 = q0 / np.linalg.norm(q0)
        q1 = q1 / np.linalg.norm(q1)
        q1 = q1 if float(np.dot(q0, q1)) >= 0 else -q1
        q = (1 - a) * q0 + a * q1
        return q / np.linalg.norm(q)

    saved = meshio._slerp
    meshio._slerp = nlerp
    try:
        yield
    finally:
        meshio._slerp = saved


def _errors(a, ai: int, times: np.ndarray, theirs: np.ndarray, match: slice) -> tuple[np.ndarray, float, int]:
    """Per-time, per-vertex distance (K, N) of ours to the matched Blender vertices, bbox diagonal, unused.

    Vertices are matched on their positions at the times ``match`` selects (the keyframe times
    when there are enough: there both sides must agree whatever the interpolation).
    """
    from scipy.spatial import cKDTree

    ours = np.stack([a.vertices_at(float(t), animation=ai) for t in times])  # (K, N, 3)
    diag = float(np.linalg.norm(np.ptp(ours[0], axis=0)))
    feat_o = ours[match].transpose(1, 0, 2).reshape(ours.shape[1], -1)
    feat_b = theirs[match].transpose(1, 0, 2).reshape(theirs.shape[1], -1)
    # each of our vertices takes its nearest Blender trajectory (Blender may hold extra objects that
    # are not in the default scene, which we rightly leave out)
    _, nn = cKDTree(feat_b).query(feat_o)
    used = np.zeros(theirs.shape[1], dtype=bool)
    used[nn] = True
    _errors.matched = theirs[:, nn]  # Blender's positions in our vertex order (for the fixture)
    return np.linalg.norm(ours - theirs[:, nn], axis=-1), diag, int((~used).sum())


def _animation_index(names: list[str], blender_name: str) -> int | None:
    """Our index of the clip Blender calls ``blender_name`` (Blender names unnamed clips ``Anim_<i>``)."""
    if blender_name in names:
        return names.index(blender_name)
    m = re.fullmatch(r"(?:Anim|Animation|animation)_(\d+)", blender_name)
    if m and int(m.group(1)) < len(names):
        return int(m.group(1))
    return 0 if len(names) == 1 else None


def _uses_cubicspline(a, ai: int) -> bool:
    anim = a.document.json["animations"][ai]
    return any(smp.get("interpolation") == "CUBICSPLINE" for smp in anim.get("samplers", []))


def _compare(npz: str, json_out: str | None, fixture: str | None = None) -> int:
    from worker.meshio import AnimatedAsset

    data = np.load(npz)
    index = json.loads(bytes(data["index"]).decode())
    rows = []
    fix: dict[str, np.ndarray] = {}
    fix_index: list[dict] = []
    pick = np.random.default_rng(0)
    assets: dict[str, AnimatedAsset] = {}
    for item in index:
        a = assets.setdefault(item["file"], AnimatedAsset(item["file"]))
        ai = _animation_index(a.animation_names, item["animation"])
        if ai is None:
            rows.append({"file": Path(item["file"]).name, "animation": item["animation"], "error": "name not found"})
            continue
        times = np.asarray(item["times"])
        nb = int(item["n_between"])
        match = slice(nb, None) if len(times) - nb >= 3 else slice(None)
        theirs = data[item["key"]]  # (K, M, 3)
        err, diag, unused = _errors(a, ai, times, theirs, match)
        matched = _errors.matched
        with _blender_quaternion_interpolation():
            err_nlerp, _, _ = _errors(a, ai, times, theirs, match)
        same_file = sum(1 for f in fix_index if f["file"] == Path(item["file"]).name)
        if fixture is not None and len(times) - nb >= 4 and same_file < 2:
            n = err.shape[1]
            verts = np.sort(pick.choice(n, size=min(128, n), replace=False))
            kt = np.arange(nb, len(times))[:: max(1, (len(times) - nb) // 4)][:4]
            key = f"c{len(fix_index)}"
            fix[key] = matched[kt][:, verts].astype(np.float32)
            fix_index.append({"file": Path(item["file"]).name, "animation": int(ai), "times": times[kt].tolist(),
                              "vertices": verts.tolist(), "key": key, "bbox_diagonal": diag})
        rows.append({
            "file": Path(item["file"]).name, "animation": item["animation"],
            "times_between_keys": nb, "times_at_keys": len(times) - nb,
            "vertices_ours": int(err.shape[1]), "vertices_blender": int(theirs.shape[1]),
            "blender_vertices_unused": unused, "bbox_diagonal": diag,
            "max_err_rel_at_keys": float(err[nb:].max() / diag) if len(times) > nb else None,
            "max_err_rel_nlerp": float(err_nlerp.max() / diag),
            "max_err_rel_slerp_between_keys": float(err[:nb].max() / diag),
            "cubicspline": _uses_cubicspline(a, ai),
        })
    if fixture is not None:
        fix["index"] = np.frombuffer(json.dumps(fix_index).encode(), dtype=np.uint8)
        np.savez_compressed(fixture, **fix)
    ok = [r for r in rows if "error" not in r]
    # Blender's importer drops CUBICSPLINE tangents (AUTO Bezier handles), so those clips are judged at keys
    for r in ok:
        r["pass"] = bool((r["max_err_rel_at_keys"] or 0.0) <= 1e-4 and (
            r["max_err_rel_nlerp"] <= 1e-4 or (r["cubicspline"] and r["times_at_keys"] >= 10)))
    worst_keys = max((r["max_err_rel_at_keys"] or 0.0 for r in ok), default=np.inf)
    worst_nlerp = max((r["max_err_rel_nlerp"] for r in ok), default=np.inf)
    worst_between = max((r["max_err_rel_slerp_between_keys"] for r in ok), default=np.inf)
    summary = {
        "clips": len(rows), "clips_failed": len(rows) - len(ok), "assets": len(assets),
        "worst_max_err_rel_at_keys": worst_keys, "worst_max_err_rel_nlerp": worst_nlerp,
        "worst_max_err_rel_slerp_between_keys": worst_between, "rows": rows,
    }
    for r in rows:
        print(json.dumps(r))
    print(f"assets {len(assets)} clips {len(rows)} (failed {len(rows) - len(ok)}); worst max error / bbox diagonal: "
          f"at keyframes {worst_keys:.2e}, any time with Blender's nlerp {worst_nlerp:.2e}, "
          f"between keys with our slerp {worst_between:.2e}")
    summary["all_pass"] = bool(all(r["pass"] for r in ok) and len(ok) == len(rows))
    if json_out:
        Path(json_out).write_text(json.dumps(summary, indent=1))
    return 0 if summary["all_pass"] else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("blender")
    b.add_argument("files", nargs="+")
    b.add_argument("--times", type=int, default=12)
    b.add_argument("--out", required=True)
    c = sub.add_parser("compare")
    c.add_argument("npz")
    c.add_argument("--json")
    c.add_argument("--fixture", help="write a small npz of Blender's positions at keyframes (tests/data)")
    args = ap.parse_args()
    if args.cmd == "blender":
        _blender_dump(args.files, args.times, args.out)
        return 0
    return _compare(args.npz, args.json, args.fixture)


if __name__ == "__main__":
    raise SystemExit(main())
