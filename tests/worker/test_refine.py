"""Test-time silhouette refinement (worker/refine.py): it must pull a mesh onto silhouettes it was not given.

The scenes are small synthetic ones whose ground truth is known: an elongated box that slides and turns
in the image plane, rendered with the training-data recipe (DESIGN.md §3 camera and framing).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from model.silhouette import render_framed_silhouettes, silhouette_iou
from model.train.metrics import eucd_per_frame
from tests.conftest import ROOT
from tests.gltf_cases import GOOD_CASES
from worker.params import AnimateParams
from worker.pipeline import STAGES, animate
from worker.refine import (
    _blend_weights,
    _rodrigues,
    acceleration,
    contact_edges,
    edge_distortion,
    full_runs,
    jitter,
    mesh_edges,
    part_separation,
    refine_for_job,
    refine_sequence,
    settings,
)
from worker.runner import ModelRunner

S = 128
T = 16
QUICK = settings("fast", nodes=24, samples=600, edge_subset=600, iters_global=30, iters=90, max_seconds=None,
                 coarse=())


def _bar() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.box(extents=(1.0, 0.3, 0.3))
    m = m.subdivide().subdivide()
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def scene() -> dict:
    torch.set_num_threads(1)
    v, f = _bar()
    phase = np.linspace(0.0, 1.0, T)
    seq = np.stack([v @ _rot_z(35.0 * np.sin(2 * np.pi * p)).T + [0.6 * p, 0.15 * np.sin(2 * np.pi * p), 0.0]
                    for p in phase])
    masks = render_framed_silhouettes(seq, f, S).masks
    return {"cond": v, "faces": f, "seq": seq, "masks": masks}


def _iou(seq: np.ndarray, faces: np.ndarray, masks: np.ndarray) -> np.ndarray:
    return silhouette_iou(render_framed_silhouettes(seq, faces, S).masks, masks)


def _eucd(pred: np.ndarray, gt: np.ndarray, cond: np.ndarray) -> float:
    t = [torch.as_tensor(x)[None] for x in (pred, gt, cond)]
    return float(eucd_per_frame(*t)[0].mean())


def test_refinement_from_the_static_mesh_follows_the_silhouettes(scene) -> None:
    cond, faces, seq, masks = scene["cond"], scene["faces"], scene["seq"], scene["masks"]
    static = np.repeat(cond[None], T, axis=0)
    res = refine_sequence(cond, faces, static, masks, QUICK, seed=0)
    assert res.frames.shape == static.shape and np.all(np.isfinite(res.frames))
    before, after = _iou(static, faces, masks).mean(), _iou(res.frames, faces, masks).mean()
    assert before < 0.75 and after > 0.9, (before, after)
    # The motion it finds is the true one: EucD falls to well under half the static baseline's.
    assert _eucd(res.frames, seq, cond) < 0.5 * _eucd(static, seq, cond)
    # Locally rigid: edge lengths barely change (the truth is rigid).
    assert edge_distortion(res.frames, cond, faces) < 0.03
    # Its internal IoU (own camera and framing) agrees with the job's metric.
    assert abs(res.iou_end.mean() - after) < 0.05


def test_jitter_is_the_acceleration_over_the_truths() -> None:
    """``jitter`` (the eval's and refine_sweep's smoothness figure): 1 for the truth itself, 0 for a motion at
    constant velocity, above 1 once frame-to-frame noise is added; nan against a still clip."""
    t = np.linspace(0.0, 1.0, 32)[:, None, None]
    base = np.random.default_rng(0).normal(size=(1, 50, 3))
    truth = base + np.concatenate([np.sin(4 * t), t ** 2, 0 * t], axis=-1)  # (32, 50, 3)
    assert acceleration(truth[:2]) == 0.0 and acceleration(truth) > 0
    assert jitter(truth, truth) == pytest.approx(1.0)
    assert jitter(base + t * np.array([1.0, 0.0, 0.0]), truth) == pytest.approx(0.0, abs=1e-9)
    noisy = truth + np.random.default_rng(1).normal(0.0, 0.01, truth.shape)
    assert jitter(noisy, truth) > 2.0
    assert np.isnan(jitter(truth, np.repeat(base, 32, axis=0)))


def test_refinement_is_deterministic(scene) -> None:
    cond, faces, masks = scene["cond"], scene["faces"], scene["masks"]
    static = np.repeat(cond[None], T, axis=0)
    cfg = settings("fast", nodes=16, samples=300, edge_subset=300, iters_global=5, iters=10, max_seconds=None)
    a = refine_sequence(cond, faces, static, masks, cfg, seed=3)
    b = refine_sequence(cond, faces, static, masks, cfg, seed=3)
    np.testing.assert_array_equal(a.frames, b.frames)


def test_coarse_to_fine_passes_chain(scene) -> None:
    cond, faces, masks = scene["cond"], scene["faces"], scene["masks"]
    static = np.repeat(cond[None], T, axis=0)
    cfg = settings("fast", nodes=24, samples=400, edge_subset=300, iters_global=10, iters=20, max_seconds=None,
                   coarse=((6, 15), (12, 15)))
    seen: list[float] = []
    res = refine_sequence(cond, faces, static, masks, cfg, seed=0, progress=seen.append)
    # Every pass ran (the rigid stage once), progress rose across them, the start IoU is the input's.
    assert res.iterations == 10 + 15 + 15 + 20
    assert seen == sorted(seen) and seen[0] == 0.0 and seen[-1] < 1.0 and len(seen) >= 6
    one = refine_sequence(cond, faces, static, masks, settings("fast", nodes=24, samples=400, edge_subset=300,
                                                               iters_global=0, iters=1, coarse=()), seed=0)
    np.testing.assert_array_equal(res.iou_start, one.iou_start)
    # Each pass starts where the last ended: the chain ends far better than it began.
    assert res.iou_end.mean() > res.iou_start.mean() + 0.2, (res.iou_start.mean(), res.iou_end.mean())


def _rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])


def test_the_clip_rotation_is_off_unless_asked(scene) -> None:
    """The mesh's frame is the video's (up to ``view``): by default refinement does not turn the subject in
    depth to fit an outline (a free rotation cost 3D accuracy, docs/refine.md). Asked for, it does."""
    cond, faces = scene["cond"], scene["faces"]
    turned = cond @ _rot_y(50.0).T  # the bar turned away in depth: shorter from the front
    masks = render_framed_silhouettes(np.repeat(cond[None], T, axis=0), faces, S).masks
    start = np.repeat(turned[None], T, axis=0)
    rigid = {"iters": 0, "coarse": (), "iters_global": 60, "samples": 400, "edge_subset": 200}

    def depth_extent(x: np.ndarray) -> float:
        return float(np.ptp(x[..., 2], axis=-1).mean())

    default = refine_sequence(turned, faces, start, masks, settings("fast", **rigid), seed=0)
    assert settings("fast").lr_global_rot == 0.0 and settings("full").lr_global_rot == 0.0
    assert abs(depth_extent(default.frames) - depth_extent(start)) < 1e-6  # rolls and shifts only
    free = refine_sequence(turned, faces, start, masks, settings("fast", lr_global_rot=0.05, **rigid), seed=0)
    assert depth_extent(free.frames) < 0.85 * depth_extent(start)  # turned back towards the masks' pose
    assert free.iou_end.mean() > default.iou_end.mean() + 0.1, (free.iou_end.mean(), default.iou_end.mean())


def test_anchored_frames_stay_where_they_are_pinned(scene) -> None:
    """A chained window's shared frames are pinned to the previous window's (``anchor``): those frames stay
    near the given positions while the free frames still move onto their silhouettes; without the anchor the
    same frames move away. Bad anchors are refused."""
    cond, faces, seq, masks = scene["cond"], scene["faces"], scene["seq"], scene["masks"]
    static = np.repeat(cond[None], T, axis=0)
    pinned = seq[:4] + [0.0, 0.2, 0.0]  # the previous window's frames: off the masks by a fifth of the bar
    w = np.array([1.0, 1.0, 0.5, 0.0])
    free = refine_sequence(cond, faces, static, masks, QUICK, seed=0)
    held = refine_sequence(cond, faces, static, masks, QUICK, seed=0, anchor=(pinned, w))

    def off(x: np.ndarray) -> np.ndarray:  # mean distance per frame to the pinned positions
        return np.linalg.norm(x[:4] - pinned, axis=-1).mean(axis=-1)

    assert np.all(off(held.frames)[:2] < 0.05), off(held.frames)
    assert np.all(off(free.frames)[:2] > 0.1), off(free.frames)
    assert _iou(held.frames, faces, masks)[6:].mean() > 0.9  # the frames after them are not held
    assert held.losses["anchor"] > 0.0 and free.losses["anchor"] == 0.0
    with pytest.raises(ValueError):
        refine_sequence(cond, faces, static, masks, QUICK, anchor=(pinned, w[:3]))
    with pytest.raises(ValueError):
        refine_sequence(cond, faces, static[:3], masks[:3], QUICK, anchor=(pinned, w))


def test_the_depth_term_holds_to_the_jobs_start_across_passes(scene, monkeypatch) -> None:
    """With ``depth_to_start`` every pass holds node depths to the sequence the refinement started from (or to
    ``depth_ref``), not to the previous pass's result, so depth cannot drift from pass to pass; the job's step
    hands each stage its plan's start."""
    cond, faces, masks = scene["cond"], scene["faces"], scene["masks"]
    static = np.repeat(cond[None], T, axis=0)
    only_depth = settings("fast", nodes=16, samples=300, edge_subset=300, iters_global=0, iters=60,
                          coarse=((6, 60),), w_out=0.0, w_cov=0.0, w_boundary=0.0, w_acc_points=0.0,
                          w_depth=50.0, frame_grad=False, depth_to_start=True, keep_best=False, max_seconds=None)
    assert settings("fast").depth_to_start
    behind = static + [0.0, 0.0, -0.2]
    pulled = refine_sequence(cond, faces, static, masks, only_depth, seed=0, depth_ref=behind).frames
    assert np.abs(pulled[..., 2] - behind[..., 2]).mean() < 0.05, np.abs(pulled[..., 2] - behind[..., 2]).mean()
    kept = refine_sequence(cond, faces, static, masks, only_depth, seed=0).frames  # held to its own start
    assert np.abs(kept[..., 2] - static[..., 2]).max() < 1e-3
    with pytest.raises(ValueError):
        refine_sequence(cond, faces, static, masks, only_depth, depth_ref=behind[:3])
    seen: list = []
    original = refine_sequence

    def spy(*args, **kwargs):
        seen.append(kwargs.get("depth_ref"))
        return original(*args, **kwargs)

    monkeypatch.setattr("worker.refine.refine_sequence", spy)
    model_seq = scene["seq"] + [0.0, 0.0, 0.1]

    def iou_fn(x: np.ndarray) -> np.ndarray:
        return _iou(x, faces, masks)

    quick = replace(QUICK, iters_global=2, iters=3, depth_to_start=True)
    refine_for_job(cond, faces, model_seq, masks, iou_fn, quick, "model", seed=0)
    refine_for_job(cond, faces, model_seq, masks, iou_fn, quick, "static", seed=0)
    np.testing.assert_array_equal(seen[0], model_seq)
    np.testing.assert_array_equal(seen[1], static)


def test_job_step_keeps_the_better_start_and_falls_back(scene) -> None:
    cond, faces, seq, masks = scene["cond"], scene["faces"], scene["seq"], scene["masks"]
    static = np.repeat(cond[None], T, axis=0)
    shaky = seq + np.random.default_rng(0).normal(0.0, 0.05, seq.shape)  # a "model" close to the truth

    def iou_fn(x: np.ndarray) -> np.ndarray:
        return _iou(x, faces, masks)

    job = refine_for_job(cond, faces, shaky, masks, iou_fn, QUICK, "auto")
    r = job.report
    assert r["start"] == "model" and r["start_iou"]["static"] < r["start_iou"]["model"]
    assert len(r["silhouette_iou_before"]["per_frame"]) == T == len(r["silhouette_iou_after"]["per_frame"])
    assert r["used"] and job.frames is not None
    assert r["silhouette_iou_after"]["mean"] >= r["silhouette_iou_before"]["mean"]
    # Pulled towards other silhouettes (the bar standing still), the result fits the job's video worse
    # than the model's output did: the step keeps the model's output.
    wrong = render_framed_silhouettes(static, faces, S).masks
    job = refine_for_job(cond, faces, shaky, wrong, iou_fn, QUICK, "model")
    assert not job.report["used"] and job.frames is None
    assert job.report["silhouette_iou_after"]["mean"] < job.report["silhouette_iou_before"]["mean"]


def test_job_step_restarts_keep_the_best_fit(scene) -> None:
    """With ``restarts`` the step refines from the same start with seeds seed, seed + 1, ... and keeps the
    best mean IoU: the first restart is the one-run result, and none of the others is better than the kept one."""
    cond, faces, seq, masks = scene["cond"], scene["faces"], scene["seq"], scene["masks"]
    shaky = seq + np.random.default_rng(1).normal(0.0, 0.05, seq.shape)

    def iou_fn(x: np.ndarray) -> np.ndarray:
        return _iou(x, faces, masks)

    seen: list[float] = []
    one = refine_for_job(cond, faces, shaky, masks, iou_fn, QUICK, "static", seed=5)
    three = refine_for_job(cond, faces, shaky, masks, iou_fn, QUICK, "static", seed=5, restarts=3,
                           progress=seen.append)
    r1, r3 = one.report, three.report
    assert r1["restarts"] == 1 and len(r1["restart_iou"]) == 1
    assert r3["restarts"] == 3 and len(r3["restart_iou"]) == 3
    assert r3["restart_iou"][0] == pytest.approx(r1["silhouette_iou_after"]["mean"], abs=1e-4)  # same seed
    assert r3["silhouette_iou_after"]["mean"] == pytest.approx(max(r3["restart_iou"]), abs=1e-4)
    assert r3["silhouette_iou_after"]["mean"] >= r1["silhouette_iou_after"]["mean"]
    assert r3["iterations"] == 3 * r1["iterations"]
    assert seen == sorted(seen) and seen[0] >= 0.0 and seen[-1] <= 1.0  # progress rises across the restarts


def test_full_on_a_video_keeps_the_best_of_fast_and_its_polish_from_two_starts(scene) -> None:
    """``full`` on a chained window or from a start the user chose: ``fast`` and then :data:`worker.refine.POLISH`
    from that result, from the job's start and from the other one (``auto``), or twice from the chosen start with
    seeds seed and seed + 1; then the best of the four smoothed and polished once more with seed + 2 (``final``).
    The step keeps the highest mean IoU of the five, and the first of them is exactly what a ``fast`` job gives.
    On a single window ``auto`` tracks instead (:func:`worker.refine.full_runs`)."""
    cond, faces = scene["cond"], scene["faces"]
    seq, masks = scene["seq"][::2], scene["masks"][::2]  # 8 frames: four refinements stay quick
    shaky = seq + np.random.default_rng(2).normal(0.0, 0.04, seq.shape)
    anchor = (seq[:2], np.array([1.0, 0.5]))  # a chained window's shared frames

    def iou_fn(x: np.ndarray) -> np.ndarray:
        return _iou(x, faces, masks)

    seen: list[float] = []
    fast = refine_for_job(cond, faces, shaky, masks, iou_fn, "fast", "auto", seed=3, anchor=anchor).report
    full = refine_for_job(cond, faces, shaky, masks, iou_fn, "full", "auto", seed=3, progress=seen.append,
                          anchor=anchor).report
    chosen = fast["start"]
    other = "static" if chosen == "model" else "model"
    first_four = max(full["runs"][:4], key=lambda r: r["iou"])
    assert [(r["settings"], r["start"], r["seed"]) for r in full["runs"]] == [
        ("fast", chosen, 3), ("polish", chosen, 3), ("fast", other, 3), ("polish", other, 3),
        ("final", first_four["start"], 5)]
    assert full["runs"][0]["iou"] == pytest.approx(fast["silhouette_iou_after"]["mean"], abs=1e-4)
    best = max(full["runs"], key=lambda r: r["iou"])
    assert full["silhouette_iou_after"]["mean"] == pytest.approx(best["iou"], abs=1e-4)
    assert full["start"] == best["start"] and full["restarts"] == 2 and len(full["restart_iou"]) == 2
    assert seen == sorted(seen) and seen[-1] <= 1.0
    pinned = refine_for_job(cond, faces, shaky, masks, iou_fn, "full", "static", seed=3).report
    assert [(r["settings"], r["start"], r["seed"]) for r in pinned["runs"]] == [
        ("fast", "static", 3), ("polish", "static", 3), ("fast", "static", 4), ("polish", "static", 4),
        ("final", "static", 5)]
    assert full_runs("model", True) == [("track", 0)] and full_runs("model", False) == [("model", 0), ("model", 1)]


def test_job_step_keeps_the_rest_shape_not_the_condition_pose(scene) -> None:
    """A chained window is conditioned on the previous window's pose, which may already be distorted (here:
    the bar stretched by 25 % along its length). Given the user's mesh as ``rest``, rigidity pulls the
    edges back to the mesh's lengths and the report measures distortion against it; without it, the
    stretched pose is what rigidity keeps, and the distortion is carried on."""
    cond, faces, masks = scene["cond"], scene["faces"], scene["masks"]
    stretched = cond * np.array([1.25, 1.0, 1.0])
    start = np.repeat(stretched[None], T, axis=0)

    def iou_fn(x: np.ndarray) -> np.ndarray:
        return _iou(x, faces, masks)

    kept = refine_for_job(stretched, faces, start, masks, iou_fn, QUICK, "static", rest=cond)
    carried = refine_for_job(stretched, faces, start, masks, iou_fn, QUICK, "static")
    assert kept.frames is not None and carried.frames is not None
    d_kept, d_carried = edge_distortion(kept.frames, cond, faces), edge_distortion(carried.frames, cond, faces)
    assert d_kept < 0.5 * d_carried, (d_kept, d_carried)
    assert kept.report["edge_distortion"]["refined"] == pytest.approx(d_kept)
    assert kept.report["edge_distortion"]["model"] == pytest.approx(edge_distortion(start, cond, faces))


def test_building_blocks() -> None:
    # Rotations: orthonormal, identity at zero, the right angle.
    w = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, np.pi / 2], [0.3, -0.2, 0.5]])
    R = _rodrigues(w)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3).expand(3, 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(R[0], torch.eye(3), atol=1e-6, rtol=0)
    torch.testing.assert_close(R[1] @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6, rtol=0)
    # Blend weights: rows sum to one, only the k nearest nodes count, nearer nodes weigh more.
    d = np.array([[0.0, 1.0, 2.0, 3.0], [1.0, 0.0, 1.0, 2.0], [3.0, 2.0, 1.0, 0.0]])  # 3 nodes, 4 vertices
    W = _blend_weights(d, 2)
    np.testing.assert_allclose(W.sum(axis=1), 1.0)
    assert (np.count_nonzero(W, axis=1) <= 2).all() and W[0, 0] > W[0, 1]
    # Edges of one triangle pair; distortion of a uniformly scaled copy.
    faces = np.array([[0, 1, 2], [2, 1, 3]])
    assert mesh_edges(faces).tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]]
    v = np.random.default_rng(1).normal(size=(4, 3))
    assert edge_distortion(np.stack([v, 1.1 * v]), v, faces) == pytest.approx(0.05)


def _body_and_head() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two parts that touch (a capsule body, a sphere head sunk a little into its top; no shared vertex) and a
    motion of them as one: the upper half bends, the whole sways and slides. -> rest, faces, seq (T, N, 3)."""
    body = trimesh.creation.capsule(height=1.2, radius=0.25, count=[12, 12])
    head = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    head.apply_translation([0.0, 0.0, 0.6 + 0.25 + 0.27])
    v = np.concatenate([body.vertices, head.vertices])[:, [0, 2, 1]]  # along +y
    f = np.concatenate([body.faces, head.faces + len(body.vertices)])
    seq = []
    for p in np.linspace(0.0, 1.0, T):
        x = v.copy()
        up = x[:, 1] > 0
        x[up] = x[up] @ _rot_z(40.0 * np.sin(2 * np.pi * p)).T
        seq.append(x @ _rot_z(15.0 * np.sin(np.pi * p)).T + [0.4 * p, 0.0, 0.0])
    return v, f, np.stack(seq)


def test_contact_edges_join_touching_parts_only() -> None:
    v, f, _ = _body_and_head()
    c = (v - v.mean(axis=0)) / np.abs(v - v.mean(axis=0)).max()
    e = contact_edges(c, mesh_edges(f), 0.05)
    n_body = int(f[: len(f) - 320].max()) + 1  # the icosphere of subdivision 2 has 320 faces
    assert len(e) and (e[:, 0] < n_body).all() and (e[:, 1] >= n_body).all()  # each joins the body to the head
    assert (np.linalg.norm(c[e[:, 0]] - c[e[:, 1]], axis=1) < 0.05).all()
    assert len(contact_edges(c, mesh_edges(f), 1e-4)) == 0  # nothing that close
    box_v, box_f = _bar()
    assert len(contact_edges(box_v, mesh_edges(box_f), 0.5)) == 0  # one part


def test_touching_parts_stay_together() -> None:
    """Refined from the static mesh onto the silhouettes of the two parts moving as one, the head stays on the
    body with contact edges (``contact_radius``, on in the modes); without them it came off (session 30)."""
    torch.set_num_threads(1)
    v, f, seq = _body_and_head()
    masks = render_framed_silhouettes(seq, f, S).masks
    static = np.repeat(v[None], T, axis=0)
    on = refine_sequence(v, f, static, masks, "fast").frames
    off = refine_sequence(v, f, static, masks, settings("fast", contact_radius=0.0)).frames
    sep_on, sep_off, truth = part_separation(on, v, f), part_separation(off, v, f), part_separation(seq, v, f)
    assert truth < 1e-6
    assert sep_on < 0.1 * sep_off, (sep_on, sep_off)  # 0.002 against 0.104 (session 30)
    iou = silhouette_iou(render_framed_silhouettes(on, f, S).masks, masks).mean()
    assert iou > 0.9  # 0.969


def test_pipeline_reports_the_refinement(tmp_path) -> None:
    runner = ModelRunner.untrained("small", seed=0)
    src = tmp_path / "nodes.glb"
    src.write_bytes(GOOD_CASES["nodes_with_transforms.glb"]())
    video = ROOT / "tests" / "data" / "video" / "square_24fps.mp4"
    seen: list[str] = []
    res = animate(src, video, AnimateParams(steps=2, preview=False, refine="fast"), tmp_path / "r.glb",
                  runner=runner, progress=lambda s, f: seen.append(s))
    r = res.report["refine"]
    n = res.report["output"]["frames"]
    assert r["mode"] == "fast" and r["start"] in ("model", "static")
    assert len(r["silhouette_iou_before"]["per_frame"]) == n == len(r["silhouette_iou_after"]["per_frame"])
    kept = r["silhouette_iou_after"]["mean"] if r["used"] else r["silhouette_iou_before"]["mean"]
    assert res.report["silhouette_iou"]["mean"] == pytest.approx(kept, abs=1e-9)
    assert res.report["silhouette_iou"]["mean"] >= r["silhouette_iou_before"]["mean"] - 1e-9
    assert "refine" in res.report["timings_s"] and "refine" in seen and list(dict.fromkeys(seen)) == list(STAGES)
    assert set(r["part_separation"]) == {"model", "refined"} and min(r["part_separation"].values()) >= 0.0
    off = animate(src, video, AnimateParams(steps=2, preview=False, refine="off"), tmp_path / "o.glb", runner=runner)
    assert off.report["refine"] is None


def test_outline_term_holds_the_truth(scene) -> None:
    """From the true sequence the silhouette terms drift off it (their optimum is not the truth); the outline
    term (``w_boundary``) pushes each outline point towards the mask's own 0.5 level and keeps the fit closer."""
    cond, faces, seq, masks = scene["cond"], scene["faces"], scene["seq"], scene["masks"]
    # the last state of each run, not the best one seen (that would be the truth itself)
    cfg = replace(QUICK, frame_grad=False, keep_best=False)
    plain = refine_sequence(cond, faces, seq, masks, replace(cfg, w_boundary=0.0), seed=0)
    outline = refine_sequence(cond, faces, seq, masks, replace(cfg, w_boundary=10.0), seed=0)
    a, b = _iou(plain.frames, faces, masks).mean(), _iou(outline.frames, faces, masks).mean()
    print(f"\nfrom the truth: IoU {a:.3f} without the outline term, {b:.3f} with it")
    assert b > a + 0.01 and b > 0.95, (a, b)
    assert outline.losses["boundary"] != 0.0 and plain.losses["boundary"] == 0.0


def test_outline_points_lie_on_the_outer_outline_and_point_out() -> None:
    from worker.refine import _Masks, _outline_points, _Problem

    v, f = _bar()
    x = np.repeat(v[None], 2, axis=0)
    masks = render_framed_silhouettes(x, f, S).masks
    pb = _Problem(v, f, x, _Masks.of(masks), replace(QUICK, w_boundary=1.0), seed=0)
    xn = pb.x0.double().numpy()
    covered = pb.render(xn)
    uv_all = pb.refit(xn) * pb.a + pb.b
    _, x0, nrm, ds = (t.numpy() for t in _outline_points(pb, xn, uv_all, covered, 1.0))
    keep = ds[0] > 0
    uv = uv_all[0]
    pts = pb.project(torch.as_tensor(x0[0, keep], dtype=torch.float64)).numpy()
    centre = uv.mean(axis=0)
    # The bar's outline is a rectangle: every point is near its border, its normal points away from the centre,
    # and the points' spacing adds up to about the rectangle's perimeter.
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    border = np.minimum(np.abs(pts - lo), np.abs(pts - hi)).min(axis=1)
    assert border.max() < 1.0, border.max()
    assert np.all(((pts - centre) * nrm[0, keep]).sum(axis=1) > 0)
    perimeter = 2 * float((hi - lo).sum())
    assert 0.9 * perimeter < ds[0, keep].sum() < 1.3 * perimeter, (ds[0, keep].sum(), perimeter)


def test_framing_is_the_refit_and_carries_the_gradient(scene) -> None:
    """The framing of the video (union box of the projections, DESIGN.md §3) as a function of the four extreme
    points: the same similarity as the refit's closed form, and moving an extreme point moves every frame."""
    from worker.refine import _Masks, _Problem

    cond, faces, seq, masks = scene["cond"], scene["faces"], scene["seq"], scene["masks"]
    pb = _Problem(cond, faces, seq, _Masks.of(masks), QUICK, seed=0)
    x = pb.x0.double()
    et, en = pb.extremes(pb.refit(x.numpy()))
    pts = x[torch.as_tensor(et), torch.as_tensor(en)].clone().requires_grad_(True)
    a, b = pb.framing(pb.camera_pixels(pts))
    np.testing.assert_allclose(float(a.detach()), pb.a, rtol=1e-9)
    np.testing.assert_allclose(b.detach().numpy(), pb.b, rtol=1e-9, atol=1e-9)
    # The rightmost point moved further right widens the box: the scale falls and the frame shifts.
    a.backward()
    assert pts.grad is not None and float(pts.grad[1].abs().sum()) > 0


def test_edge_faces_of_an_open_mesh() -> None:
    from worker.refine import _edge_faces

    edges, ef = _edge_faces(np.array([[0, 1, 2], [0, 2, 3]]))
    by_edge = {tuple(e): tuple(sorted(f)) for e, f in zip(edges.tolist(), ef.tolist(), strict=True)}
    assert by_edge == {(0, 1): (-1, 0), (1, 2): (-1, 0), (0, 2): (0, 1), (2, 3): (-1, 1), (0, 3): (-1, 1)}


def test_sparse_blend_weights_deform_as_the_dense_ones() -> None:
    """The sparse paths of the embedded deformation (shared points, and points of their own per frame) give
    the dense product's positions."""
    import torch

    from worker.refine import _apply, _FrameWeights, _rodrigues

    g = torch.Generator().manual_seed(0)
    T, P, K = 5, 40, 128
    W = torch.rand(P, K, generator=g) * (torch.rand(P, K, generator=g) < 0.05)
    W[:, 0] += 1e-3
    W /= W.sum(1, keepdim=True)
    Rn = _rodrigues(0.3 * torch.randn(T, K, 3, generator=g))
    cn = torch.randn(T, K, 3, generator=g)
    x0 = torch.randn(T, P, 3, generator=g)
    dense = _apply(W, x0, Rn, cn)
    torch.testing.assert_close(_apply(W.to_sparse().coalesce(), x0, Rn, cn), dense)
    Wt = W[torch.randperm(P, generator=g)][None].repeat(T, 1, 1)  # (T, P, K): other weights per frame
    Wt[1] = W
    rows = torch.arange(T * P).repeat_interleave(K).reshape(T, P, K)
    cols = (torch.arange(T)[:, None, None] * K + torch.arange(K)).expand(T, P, K)
    m = torch.sparse_coo_tensor(torch.stack([rows.reshape(-1), cols.reshape(-1)]), Wt.reshape(-1), (T * P, T * K),
                                check_invariants=True)
    torch.testing.assert_close(_apply(_FrameWeights(m.coalesce(), P), x0, Rn, cn), _apply(Wt, x0, Rn, cn))


def test_the_sparse_path_refines_as_the_dense_one(scene, monkeypatch) -> None:
    """A level of 128 nodes (sparse blend weights, the outline's included) ends where the same level with dense
    weights does, to float rounding over its iterations; both are deterministic."""
    import worker.refine as refine

    cond, faces, masks = scene["cond"], scene["faces"], scene["masks"]
    static = np.repeat(cond[None], T, axis=0)
    cfg = settings("full", samples=400, edge_subset=300, iters_global=0, iters=12, coarse=(), max_seconds=None)
    assert cfg.nodes >= refine.SPARSE_FROM_NODES and cfg.w_boundary > 0
    sparse = refine_sequence(cond, faces, static, masks, cfg, seed=1)
    np.testing.assert_array_equal(sparse.frames, refine_sequence(cond, faces, static, masks, cfg, seed=1).frames)
    monkeypatch.setattr(refine, "SPARSE_FROM_NODES", 10**9)
    dense = refine_sequence(cond, faces, static, masks, cfg, seed=1)
    scale = np.abs(cond).max()
    assert np.abs(sparse.frames - dense.frames).max() <= 1e-4 * scale
    assert np.abs(sparse.frames - static).max() > 1e-2 * scale  # and it moved


def test_a_level_returns_its_best_fit_not_its_last(scene) -> None:
    """From the truth, a level drifts off it (the test above); keeping the best state seen at a refit returns the
    truth's fit instead, and never less than the level's start."""
    cond, faces, seq, masks = scene["cond"], scene["faces"], scene["seq"], scene["masks"]
    cfg = replace(QUICK, frame_grad=False, w_boundary=0.0)
    last = refine_sequence(cond, faces, seq, masks, replace(cfg, keep_best=False), seed=0)
    best = refine_sequence(cond, faces, seq, masks, cfg, seed=0)
    assert last.iou_end.mean() < best.iou_end.mean() == pytest.approx(best.iou_start.mean())
    np.testing.assert_allclose(_iou(best.frames, faces, masks), best.iou_end, atol=0.02)
