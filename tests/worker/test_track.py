"""Refinement tracked out from the key frame (worker/track.py, ``refine_start="track"``).

The scene is a bird-like bar: a body with a head on top and two wings that beat from 60° down to 60° up over 16
frames, seen from the front; the condition mesh is its pose at the last frame (wings up). Refined from the static
mesh, the first frames (wings down) stay in the condition pose's basin, as the dev flamingo did (docs/refine.md,
session 31); tracked from the last frame backwards, every frame is reached from a neighbour.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from model.silhouette import render_framed_silhouettes, silhouette_iou
from model.train.metrics import eucd_per_frame
from worker.refine import refine_for_job, refine_sequence, settings
from worker.track import fill, key_frame, shape_mask, track_sequence

S = 128
T = 16
QUICK = settings("fast", nodes=24, samples=600, edge_subset=600, iters_global=30, iters=90, coarse=())
RADII = (2, 5, 9)  # rings of 3-4 frames: 24-32° of wing beat each in this scene


def _wings(v: np.ndarray, deg: float) -> np.ndarray:
    """``v`` with each wing (|x| > 0.15) turned up by ``deg`` about its root."""
    a = np.radians(deg)
    x = v.copy()
    for side in (1.0, -1.0):
        sel = side * v[:, 0] > 0.15
        p = v[sel] - [side * 0.15, 0.0, 0.0]
        c, s = np.cos(side * a), np.sin(side * a)
        x[sel, 0] = c * p[:, 0] - s * p[:, 1] + side * 0.15
        x[sel, 1] = s * p[:, 0] + c * p[:, 1]
    return x


@pytest.fixture(scope="module")
def scene() -> dict:
    torch.set_num_threads(1)
    head = trimesh.creation.box(extents=(0.3, 0.5, 0.3), transform=trimesh.transformations.translation_matrix(
        [0.0, 0.3, 0.0]))
    m = trimesh.util.concatenate([trimesh.creation.box(extents=(2.4, 0.12, 0.3)), head]).subdivide().subdivide()
    v, faces = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
    seq = np.stack([_wings(v, d) for d in np.linspace(-60.0, 60.0, T)])
    return {"cond": seq[-1].copy(), "faces": faces, "seq": seq, "masks": render_framed_silhouettes(seq, faces, S).masks}


def _iou(seq: np.ndarray, faces: np.ndarray, masks: np.ndarray) -> np.ndarray:
    return silhouette_iou(render_framed_silhouettes(seq, faces, S).masks, masks)


def _eucd(pred: np.ndarray, gt: np.ndarray, cond: np.ndarray) -> np.ndarray:
    t = [torch.as_tensor(x)[None] for x in (pred, gt, cond)]
    return eucd_per_frame(*t)[0].numpy()


def test_shape_mask_ignores_place_and_size() -> None:
    m = np.zeros((64, 64), np.float32)
    m[10:20, 5:35] = 1.0  # a 10 x 30 bar
    moved = np.zeros((128, 128), np.float32)
    moved[70:90, 40:100] = 1.0  # the same bar, twice the size, elsewhere
    a, b = shape_mask(m), shape_mask(moved)
    assert (a & b).sum() / (a | b).sum() > 0.95
    tall = np.zeros((64, 64), np.float32)
    tall[5:35, 10:20] = 1.0  # the bar turned upright: another shape
    c = shape_mask(tall)
    assert (a & c).sum() / (a | c).sum() < 0.5
    assert not shape_mask(np.zeros((8, 8))).any()


def test_key_frame_is_the_frame_the_mesh_fits(scene) -> None:
    k, q = key_frame(scene["cond"], scene["faces"], scene["masks"])
    assert k == T - 1 and q.shape == (T,)
    assert q[0] < q[-1] - 0.2  # bent the other way: another shape
    k_first, _ = key_frame(scene["seq"][0], scene["faces"], scene["masks"])
    assert k_first == 0


def test_fill_hands_the_nearest_tracked_pose_on() -> None:
    rng = np.random.default_rng(0)
    seq = rng.normal(size=(6, 10, 3))
    tracked = np.array([False, False, True, True, False, False])
    out = fill(seq, tracked)
    np.testing.assert_allclose(out[2:4], seq[2:4])
    for t, b in ((0, 2), (1, 2), (4, 3), (5, 3)):
        np.testing.assert_allclose(out[t] - out[t].mean(0), seq[b] - seq[b].mean(0))  # the pose of frame b
        np.testing.assert_allclose(out[t].mean(0), seq[t].mean(0))  # at frame t's own place


def test_tracking_reaches_the_frames_far_from_the_condition_pose(scene) -> None:
    """From the static mesh, the first frames (wings 120° away) stay as far off as the static mesh; tracked,
    they follow the wings."""
    cond, faces, seq, masks = scene["cond"], scene["faces"], scene["seq"], scene["masks"]
    static = np.repeat(cond[None], T, axis=0)
    plain = refine_sequence(cond, faces, static, masks, QUICK, seed=0).frames
    tracked, rep = track_sequence(cond, faces, static, masks, QUICK, seed=0, radii=RADII)
    assert rep["key_frame"] == T - 1 and rep["radii"] == [2, 5, 9, T]
    e_plain, e_track = _eucd(plain, seq, cond), _eucd(tracked.frames, seq, cond)
    i_plain, i_track = _iou(plain, faces, masks), _iou(tracked.frames, faces, masks)
    print(f"\nfirst 4 frames: EucD plain {e_plain[:4].mean():.3f}, tracked {e_track[:4].mean():.3f}; "
          f"IoU plain {i_plain[:4].mean():.3f}, tracked {i_track[:4].mean():.3f}; "
          f"all frames EucD {e_plain.mean():.3f} / {e_track.mean():.3f}, "
          f"IoU {i_plain.mean():.3f} / {i_track.mean():.3f}")
    assert e_track[:4].mean() < 0.5 * e_plain[:4].mean()
    assert i_track.mean() > i_plain.mean() + 0.1 and i_track[:4].mean() > i_plain[:4].mean() + 0.15


def test_the_job_step_tracks_from_the_static_mesh(scene) -> None:
    """``refine_start="track"``: the job's step runs the tracking, reports its key frame, and in ``full``
    (there with ``refine_start="auto"``, which tracks on a single window) polishes that one start."""
    cond, faces, masks = scene["cond"], scene["faces"], scene["masks"][::2]
    static = np.repeat(cond[None], len(masks), axis=0)

    def iou_fn(x: np.ndarray) -> np.ndarray:
        return _iou(x, faces, masks)

    fast = refine_for_job(cond, faces, static, masks, iou_fn, QUICK, "track", seed=1).report
    assert fast["start"] == "track" and fast["track"]["key_frame"] == len(masks) - 1
    assert fast["track"]["radii"] == [4, len(masks)] and fast["iterations"] == fast["track"]["iterations"]
    assert fast["silhouette_iou_after"]["mean"] > fast["start_iou"]["static"]
    # ``full`` with the start left to the job tracks too, on a single window (worker.refine.full_runs)
    full = refine_for_job(cond, faces, static, masks, iou_fn, "full", "auto", seed=1).report
    assert [(r["settings"], r["start"]) for r in full["runs"]] == [("fast", "track"), ("polish", "track"),
                                                                  ("final", "track")]


def test_a_chained_window_tracks_from_its_shared_frames(scene) -> None:
    """With an anchor (a chained window's shared frames, already animated) the key frame is frame 0 and the
    anchored frames stay held to the anchor in every phase. The start is cross-faded into the anchor by its
    weights, as a chained window's is (``worker.windows.blend_into``)."""
    cond, faces, seq, masks = scene["cond"], scene["faces"], scene["seq"], scene["masks"]
    init = np.repeat(cond[None], T, axis=0)
    pinned, w = seq[:3], np.array([1.0, 1.0, 0.5])
    init[:3] = w[:, None, None] * pinned + (1.0 - w[:, None, None]) * init[:3]
    res, rep = track_sequence(cond, faces, init, masks, QUICK, seed=0, radii=RADII, anchor=(pinned, w))
    assert rep["key_frame"] == 0
    off = np.linalg.norm(res.frames[:2] - pinned[:2], axis=-1).mean(axis=-1)
    assert np.all(off < 0.05), off
    assert _iou(res.frames, faces, masks).mean() > 0.7
