"""Real training assets: our glTF evaluator against Blender, the frame-batched evaluator against it,
welding / decimation, the survey and the clip source.

Blender cross-check (tools/blender_crosscheck.py, bpy 4.2.0 in a scratch venv, run once; figures in
docs/data/blender_crosscheck.json and docs/data.md): 12 train assets, 98 clips, 24 times per clip
(12 between keyframes, up to 12 keyframe times of every F-curve), every vertex matched to its
Blender trajectory. Worst per-vertex error / bbox diagonal:

* at keyframe times: 6.8e-05 (kaykit_rig_medium_movementbasic), all others <= 1.8e-05;
* at any time with Blender's quaternion rule (nlerp of hemisphere-aligned keys): 1.9e-05, every asset
  except parrot (CUBICSPLINE morph weights: Blender's importer drops the file's tangents and uses AUTO
  Bezier handles, io_scene_gltf2/blender/imp/gltf2_blender_animation_utils.py; at its 12 keyframes
  the error is 4.3e-08);
* between keys with our slerp (the glTF rule): up to 4.0e-03 on fast clips, the slerp/nlerp gap.

``test_evaluator_matches_blender_reference`` replays a small sample of Blender's positions at
keyframes (tests/data/blender/reference.npz, 42 clips of the 12 assets, 4 times x 128 vertices).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from worker.assets import BakedAsset, RealAssetSource, _cluster, survey_assets
from worker.meshio import AnimatedAsset

ROOT = Path(__file__).resolve().parents[2]
ASSETS = ROOT.parent / "shared" / "data" / "train-assets"
REFERENCE = ROOT / "tests" / "data" / "blender" / "reference.npz"
needs_assets = pytest.mark.skipif(not (ASSETS / "manifest.json").exists(),
                                  reason="../shared/data/train-assets is not present")


@needs_assets
def test_evaluator_matches_blender_reference():
    data = np.load(REFERENCE)
    index = json.loads(bytes(data["index"]).decode())
    assert len({i["file"] for i in index}) >= 5
    worst = 0.0
    for item in index:
        a = AnimatedAsset(ASSETS / "assets" / item["file"])
        ours = np.stack([a.vertices_at(t, animation=item["animation"]) for t in item["times"]])[:, item["vertices"]]
        err = np.linalg.norm(ours - data[item["key"]], axis=-1).max() / item["bbox_diagonal"]
        worst = max(worst, err)
        assert err <= 1e-4, f"{item['file']} animation {item['animation']}: {err:.2e}"
    assert worst > 0  # the comparison is real (float32 storage)


@needs_assets
@pytest.mark.parametrize("name", ["q_animals_husky", "kenney_mini_female_b", "parrot", "khronos_morphstresstest",
                                  "dmnk_salsamoves", "khronos_cesiumman"])
def test_batched_evaluation_equals_animated_asset(name):
    b = BakedAsset(ASSETS / "assets" / f"{name}.glb")
    for anim in range(min(2, len(b.names))):
        t0, t1 = b.asset.duration(anim)
        times = np.concatenate([[t0 - 0.1], np.linspace(t0, t1, 7), [t1 + 0.1]])
        ref = np.stack([b.asset.vertices_at(float(t), animation=anim) for t in times])
        np.testing.assert_allclose(b.raw_frames(anim, times), ref, atol=1e-9 * max(1.0, np.abs(ref).max()))
    # re-posing: an identity offset changes nothing, a rotation of a joint moves vertices
    if b.joint_nodes:
        t = np.array([0.5 * (t0 + t1)])
        n = b.joint_nodes[len(b.joint_nodes) // 2]
        same = b.raw_frames(0, t, {n: np.eye(3)[None]})
        np.testing.assert_allclose(same, b.raw_frames(0, t), atol=1e-12)
        c, s = np.cos(0.5), np.sin(0.5)
        moved = b.raw_frames(0, t, {n: np.array([[[c, -s, 0], [s, c, 0], [0, 0, 1.0]]])})
        assert np.abs(moved - same).max() > 1e-6
        np.testing.assert_allclose(moved, b.asset.vertices_at(float(t[0]), pose_offsets={
            n: np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])})[None], atol=1e-9)


@needs_assets
def test_welding_and_facing():
    b = BakedAsset(ASSETS / "assets" / "q_animals_husky.glb", facing_yaw=-90.0)
    assert b.keep.size == b.n_welded < b.n_raw  # seams welded
    assert b.faces.max() < b.keep.size
    raw = b.raw_frames(0, np.array([0.2]))[0][b.keep]
    np.testing.assert_allclose(b.frames(0, np.array([0.2]))[0], raw @ np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0.0]]).T,
                               atol=1e-12)  # +X turned to +Z


def test_cluster_decimation_respects_the_budget():
    rng = np.random.default_rng(0)
    g = 60
    x, y = np.meshgrid(np.linspace(0, 1, g), np.linspace(0, 1, g))
    v = np.stack([x.ravel(), y.ravel(), 0.05 * np.sin(6 * x.ravel())], 1) + 1e-4 * rng.normal(size=(g * g, 3))
    i = np.arange(g - 1)
    a = (i[:, None] * g + i[None, :]).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + g], 1), np.stack([a + 1, a + g + 1, a + g], 1)])
    keep, f = _cluster(v, faces, 500)
    assert 300 < keep.size <= 500 and f.max() < keep.size
    assert (f[:, 0] != f[:, 1]).all() and (f[:, 1] != f[:, 2]).all()


@needs_assets
def test_survey_and_source_on_a_few_assets(tmp_path):
    manifest = json.loads((ASSETS / "manifest.json").read_text())
    pick = [e for e in manifest if e["id"] in ("q_animals_husky", "parrot", "q_tank_tank4", "kenney_mini_female_b")]
    (tmp_path / "manifest.json").write_text(json.dumps(pick))
    (tmp_path / "assets").symlink_to(ASSETS / "assets")
    survey = survey_assets(tmp_path)
    by = {r["id"]: r for r in survey}
    assert by["q_tank_tank4"]["status"] == "skipped" and "ratio" in by["q_tank_tank4"]["reason"]
    assert by["q_animals_husky"]["status"] == "ok" and len(by["q_animals_husky"]["clips"]) >= 10
    assert all(r["status"] == "ok" or r.get("reason") for r in survey)
    src = RealAssetSource(tmp_path, survey)
    rng = np.random.default_rng(2)
    kinds = set()
    for _ in range(4):
        for clip in src.clips(rng, 16, 30.0):
            assert clip.seq.shape[0] == 16 and clip.seq.shape[1:] == clip.cond.shape
            assert np.isfinite(clip.seq).all() and clip.faces.max() < clip.cond.shape[0]
            kinds.add(clip.condition)
    assert len(kinds) >= 2


def test_cli_generate_resume_and_preview(tmp_path):
    """``rdmesh data generate`` (procedural only) then ``rdmesh data preview``, through the CLI."""
    from typer.testing import CliRunner

    from worker.cli import app

    runner = CliRunner()
    out = tmp_path / "ds"
    args = ["data", "generate", "--count", "2", "--out", str(out), "--seed", "4", "--real-share", "0",
            "--shard-size", "1"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "throughput: 2 clips in" in res.output and "clips/s" in res.output
    assert sorted(p.name for p in out.glob("shard-*")) == ["shard-00000.safetensors", "shard-00001.safetensors"]
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and "0 made, 2 kept" in again.output
    res = runner.invoke(app, ["data", "preview", str(out), "--per-group", "1"])
    assert res.exit_code == 0, res.output
    stats = json.loads((out / "preview" / "stats.json").read_text())
    assert stats["samples"] == 2 and stats["sheets"]
    bad = runner.invoke(app, ["data", "preview", str(tmp_path / "missing")])
    assert bad.exit_code == 2 and "error[" in bad.output
