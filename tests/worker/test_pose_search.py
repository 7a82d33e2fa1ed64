"""Articulated pose search (worker/pose_search.py): whole-part turns that the silhouette refinement cannot find.

The scene: a bar bent at its middle by 60° in the image plane, seen from the front; the start is the
straight bar. Its silhouette is known exactly, so the search has to find the bend.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from model.silhouette import render_framed_silhouettes, silhouette_iou
from worker.pose_search import mesh_parts, move_rotations, search_pose
from worker.refine import AFTER_SEARCH_SOFTER, MODES, after_search, refine_for_job, settings

S = 128
QUICK = settings("fast", nodes=24, samples=600, edge_subset=600, iters_global=20, iters=60, coarse=())


@pytest.fixture(scope="module")
def bent() -> dict:
    torch.set_num_threads(1)
    m = trimesh.creation.box(extents=(1.2, 0.15, 0.15)).subdivide().subdivide().subdivide()
    v, f = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
    right = v[:, 0] > 0.0
    pose = v.copy()
    turn = trimesh.transformations.rotation_matrix(np.radians(60.0), [0.0, 0.0, 1.0])[:3, :3]
    pose[right] = v[right] @ turn.T  # the right half turned 60° about z, about the middle
    mask = render_framed_silhouettes(pose[None], f, S).masks
    return {"v": v, "f": f, "target": pose, "mask": mask}


def _iou_fn(f: np.ndarray, mask: np.ndarray):
    return lambda p: float(silhouette_iou(render_framed_silhouettes(p[None], f, S).masks, mask)[0])


def test_parts_are_the_smaller_side_of_a_bisector(bent) -> None:
    parts = mesh_parts(bent["v"], bent["f"])
    assert len(parts) >= 4
    assert parts.weights.min() >= 0.0 and parts.weights.max() <= 1.0
    assert (parts.weights.sum(axis=1) <= 0.5 * parts.weights.shape[1] + 1e-9).all()
    # among them, both halves of the bar: weight ~1 on one side of a cut across it, ~0 on the other
    x = bent["v"][:, 0]
    halves = [w for w in parts.weights if min(w[x < -0.4].mean(), w[x > 0.4].mean()) < 0.05
              and max(w[x < -0.4].mean(), w[x > 0.4].mean()) > 0.95]
    assert halves
    assert len({tuple(np.round(w, 2)) for w in parts.weights}) == len(parts)  # no part twice


def test_rotations_are_proper() -> None:
    R = move_rotations((-90.0, 30.0))
    assert R.shape == (6, 3, 3)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(R[2] @ [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], atol=1e-12)  # -90° about y
    np.testing.assert_allclose(R[4] @ [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], atol=1e-12)  # -90° about z
    np.testing.assert_allclose(R[1] @ [0.0, 1.0, 0.0], [0.0, np.cos(np.pi / 6), np.sin(np.pi / 6)], atol=1e-12)

def test_search_finds_the_bend(bent) -> None:
    v, f, mask = bent["v"], bent["f"], bent["mask"]
    iou = _iou_fn(f, mask)
    parts = mesh_parts(v, f)
    seen: list[float] = []
    res = search_pose(v, f, parts, mask[0], iou, progress=seen.append)
    print(f"bent bar: IoU {res.iou_start:.3f} -> {res.iou:.3f} in {len(res.moves)} moves, "
          f"{res.candidates} screened, {res.seconds:.1f} s")
    assert res.iou_start < 0.6
    assert res.iou > 0.75 and res.iou == pytest.approx(iou(res.pose), abs=1e-9)
    ious = [m["iou"] for m in res.moves]
    assert ious == sorted(ious) and len(ious) >= 1
    assert seen[-1] == 1.0 and seen == sorted(seen)
    # deterministic
    again = search_pose(v, f, parts, mask[0], iou)
    np.testing.assert_array_equal(again.pose, res.pose)
    # already at the target: no move raises the IoU enough, the pose is left as it is
    stay = search_pose(bent["target"], f, parts, mask[0], iou)
    assert stay.moves == [] and np.array_equal(stay.pose, bent["target"])


def test_job_step_with_articulate_keeps_the_best_pose_seen(bent) -> None:
    v, f, mask = bent["v"], bent["f"], bent["mask"]

    def iou_fn(x: np.ndarray) -> np.ndarray:
        return silhouette_iou(render_framed_silhouettes(x, f, S).masks, mask)

    plain = refine_for_job(v, f, v[None], mask, iou_fn, QUICK, "static", seed=0)
    seen: list[float] = []
    art = refine_for_job(v, f, v[None], mask, iou_fn, QUICK, "static", seed=0, restarts=2, articulate=True,
                         progress=seen.append)
    rp, ra = plain.report, art.report
    a = ra["articulate"]
    print(f"bent bar: refine alone {rp['silhouette_iou_after']['mean']:.3f}, with the part search "
          f"{ra['silhouette_iou_after']['mean']:.3f} (steps {a['iou']}, {len(a['moves'])} moves)")
    kept = ra["silhouette_iou_after"]["mean"]
    candidates = (ra["restart_iou"] + [a["iou"][k] for k in ("search", "fast", "search_2", "unsearched")]
                  + a["iou"]["polish"])
    assert kept == pytest.approx(max(candidates), abs=1e-4)
    assert kept == pytest.approx(float(iou_fn(art.frames).mean()), abs=1e-9)
    assert kept > rp["silhouette_iou_after"]["mean"] and kept > 0.85
    # the unsearched start refined with the same seed is the plain one-run result, so the search never loses
    assert a["iou"]["unsearched"] == pytest.approx(rp["silhouette_iou_after"]["mean"], abs=1e-4)
    assert a["parts"] >= 4 and a["moves"] and a["candidates"] > 0
    soft = after_search(QUICK)  # the restarts and the polish refined the searched pose with these settings
    assert a["after_search"] == {"nodes": soft.nodes, "coarse": [], "w_edge": soft.w_edge, "w_arap": soft.w_arap}
    assert seen == sorted(seen) and seen[-1] <= 1.0
    with pytest.raises(ValueError, match="single frame"):
        refine_for_job(v, f, np.repeat(v[None], 2, axis=0), np.repeat(mask, 2, axis=0), iou_fn, QUICK, "static",
                       articulate=True)


def test_after_search_settings_skip_the_coarsest_pass_and_soften_rigidity() -> None:
    full = MODES["full"]
    soft = after_search(full)
    assert soft.coarse == full.coarse[1:] and soft.nodes == full.nodes and soft.iters == full.iters
    assert soft.w_edge == pytest.approx(full.w_edge / AFTER_SEARCH_SOFTER["w_edge"])
    assert soft.w_arap == pytest.approx(full.w_arap / AFTER_SEARCH_SOFTER["w_arap"])
    assert soft.w_out == full.w_out and soft.w_cov == full.w_cov and soft.samples == full.samples
    assert after_search(MODES["fast"]).coarse == ()
