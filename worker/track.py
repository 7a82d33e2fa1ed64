"""Refinement tracked out from the frame the mesh already fits (``refine_start="track"``, issue 9).

From the static mesh every frame of a video starts in the condition pose. Frames whose pose is far from it
land in the wrong minimum of the silhouette fit: the dev flamingo's condition has its wings up, its first
frame has them down, and refined from the static mesh the wings end up pinched together above the body (the
framed outline of wings hanging down is about as narrow). Frames near the condition pose do not have that
problem. So the refinement starts there and grows outwards in time, as a tracker does:

1. the *key frame* is the frame whose mask has the shape of the condition mesh's silhouette (each framed by
   its own box, so the subject's place in the video does not count): :func:`key_frame`;
2. a rigid stage (``iters_global``: per-frame roll and shift) of the whole clip puts every frame in its place;
3. phase by phase, the frames within ``radius`` of the key frame are the tracked ones. Each phase is one
   :func:`~worker.refine.refine_sequence` of those frames only, in the view (camera and framing) of the whole
   clip as it stands at the phase's start, with a free zoom of that framing (``context``: while the frames not
   tracked yet stand in a pose from elsewhere in the clip, its box is not the video's). Frames tracked by the
   previous phase are held at their result (the refinement's anchor term, weight 1), and every frame not
   tracked yet starts from the nearest tracked frame's pose, moved to its own centroid (:func:`fill`);
4. the last phase refines the whole clip, every frame tracked and held, in its own view; its result is the
   refinement's.

Why these radii (4, 12, 28, then all): a ring of 6 frames and then 14 (radii 6, 20, all) lost the flamingo's
wings again (EucD 0.362 = the static mesh's), as the pose changes too much across a ring for the nearest
tracked pose to be in the right basin. Measured in session 31 (docs/refine.md), every phase then a refinement of
the whole clip: GT-rendered masks of the dev clips, ``fast``, EucD 0.223 → 0.169, IoU 0.850 → 0.902; about 3.5 ×
the time of one ``fast``. Only the span of each phase (session 32), the same figures for 0.6 × that time: 16
engine clips, ``fast``, EucD 0.143 against 0.153 (static 0.184), IoU 0.920 against 0.929, edge distortion 0.033
against 0.040, 21.7 s against 26.0 s per clip; the 64-frame capsule of ``bench/bench_refine.py``, 31-35 s against
42-47 s; the dev videos (seed 0) EucD 0.166 against 0.156, IoU 0.909 against 0.906, 2.1 × the static start's
refinement against 3.5 ×. Without the zoom the span phases' fixed framing moved a chained window's anchored frames
off the anchor: 0.055 (0.041 with it, 0.025 refining the whole clip; ``tests/worker/test_track.py``).
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np
from scipy import ndimage

from worker.refine import RefineResult, RefineSettings, refine_sequence

#: Radii of the tracked span around the key frame, one phase each; a last phase tracks every frame.
TRACK_RADII = (4, 12, 28)
#: Side of the square in which :func:`key_frame` compares shapes.
SHAPE_SIDE = 64


def shape_mask(mask: np.ndarray, side: int = SHAPE_SIDE) -> np.ndarray:
    """The foreground of ``mask`` (H, W) cropped to its bounding box and scaled into a ``side`` square,
    centred, aspect kept -> bool (side, side); all False for an empty mask."""
    ys, xs = np.nonzero(mask > 0.5)
    out = np.zeros((side, side), dtype=bool)
    if not len(ys):
        return out
    crop = np.asarray(mask, dtype=np.float32)[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]
    z = ndimage.zoom(crop, (side - 2) / max(crop.shape), order=1)[:side, :side]
    h, w = z.shape
    oy, ox = (side - h) // 2, (side - w) // 2
    out[oy : oy + h, ox : ox + w] = z > 0.5
    return out


def key_frame(cond: np.ndarray, faces: np.ndarray, masks: np.ndarray) -> tuple[int, np.ndarray]:
    """The frame of ``masks`` (T, S, S) whose shape is most like the silhouette of ``cond`` (N, 3) by the camera of
    DESIGN.md §3 -> (its index, the shape IoU of every frame (T,))."""
    from model.silhouette import render_framed_silhouettes

    own = shape_mask(render_framed_silhouettes(np.asarray(cond, np.float64)[None], faces, masks.shape[-1]).masks[0])
    q = np.zeros(len(masks))
    for t, m in enumerate(masks):
        s = shape_mask(m)
        q[t] = np.logical_and(own, s).sum() / max(int(np.logical_or(own, s).sum()), 1)
    return int(np.argmax(q)), q


def fill(seq: np.ndarray, tracked: np.ndarray) -> np.ndarray:
    """``seq`` (T, N, 3) with every frame not ``tracked`` (T,) bool set to the nearest tracked frame's pose,
    moved onto its own centroid (a frame's place is easy to fit, its pose is what the tracking hands on)."""
    idx = np.flatnonzero(tracked)
    out = np.array(seq, dtype=np.float64, copy=True)
    for t in np.flatnonzero(~tracked):
        b = idx[np.argmin(np.abs(idx - t))]
        out[t] = seq[b] - seq[b].mean(axis=0) + seq[t].mean(axis=0)
    return out


def track_sequence(
    cond: np.ndarray,
    faces: np.ndarray,
    init: np.ndarray,
    masks: np.ndarray,
    cfg: RefineSettings,
    *,
    seed: int = 0,
    progress: Any = None,
    anchor: tuple[np.ndarray, np.ndarray] | None = None,
    depth_ref: np.ndarray | None = None,
    radii: tuple[int, ...] = TRACK_RADII,
) -> tuple[RefineResult, dict[str, Any]]:
    """:func:`~worker.refine.refine_sequence` of ``init`` (T, N, 3), tracked out from the key frame (module
    docstring) -> (the last phase's frames, with the whole start's IoU and every phase's iterations and time;
    ``{"key_frame", "radii", "iterations"}``).

    ``anchor`` (a chained window's shared frames, the first A): the key frame is then frame 0, since those
    frames are already animated, and they stay held to the anchor with its own weights in every phase.
    """
    init = np.asarray(init, dtype=np.float64)
    masks = np.asarray(masks, dtype=np.float32)
    T = init.shape[0]
    k = 0 if anchor is not None else key_frame(cond, faces, masks)[0]
    steps = [r for r in radii if r < T - 1] + [T]
    n_parts = len(steps) + 1
    t0 = time.perf_counter()
    iterations = 0

    def run(i: int, lo: int, hi: int, x: np.ndarray, held: np.ndarray | None, c: RefineSettings,
            context: np.ndarray | None = None) -> RefineResult:
        nonlocal iterations
        w = np.zeros(T) if held is None else held.astype(np.float64)
        frames = x.copy()
        if anchor is not None:  # the chain's own anchor wins on its frames
            a = len(anchor[1])
            frames[:a] = np.where(np.asarray(anchor[1])[:, None, None] > 0, anchor[0], frames[:a])
            w[:a] = np.maximum(w[:a], anchor[1])
        w, frames = w[lo:hi], frames[lo:hi]
        part = None if progress is None else (lambda f: progress((i + f) / n_parts))
        res = refine_sequence(cond, faces, x[lo:hi], masks[lo:hi], c, seed=seed, progress=part,
                              anchor=None if not w.any() else (frames, w), context=context,
                              depth_ref=None if depth_ref is None else depth_ref[lo:hi])
        iterations += res.iterations
        return res

    # the rigid stage of the whole clip places every frame (nodes as the first pass; its start IoU is the result's)
    rigid = run(0, 0, T, init, None, replace(cfg, nodes=cfg.coarse[0][0] if cfg.coarse else cfg.nodes, coarse=(),
                                             iters=0))
    cur = rigid.frames
    held, deform = None, replace(cfg, iters_global=0)
    for i, r in enumerate(steps):
        lo, hi = max(k - r, 0), min(k + r + 1, T)
        context = np.concatenate([cur[:lo], cur[hi:]]) if hi - lo < T else None
        res = run(i + 1, lo, hi, cur, held, deform, context)
        cur[lo:hi] = res.frames  # ``cur`` is this function's own array (the rigid stage's result, then fill's)
        held = np.abs(np.arange(T) - k) <= r
        cur = fill(cur, held)
    # the last phase's result (the whole clip), with the whole tracking's start IoU, iterations and time
    res = replace(res, iou_start=rigid.iou_start, iterations=iterations, seconds=time.perf_counter() - t0)
    return res, {"key_frame": k, "radii": steps, "iterations": iterations}
