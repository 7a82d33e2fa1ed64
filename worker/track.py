"""Refinement tracked out from the frame the mesh already fits (``refine_start="track"``, issue 9).

From the static mesh every frame of a video starts in the condition pose. Frames whose pose is far from it
land in the wrong minimum of the silhouette fit: the dev flamingo's condition has its wings up, its first
frame has them down, and refined from the static mesh the wings end up pinched together above the body (the
framed outline of wings hanging down is about as narrow). Frames near the condition pose do not have that
problem. So the refinement starts there and grows outwards in time, as a tracker does:

1. the *key frame* is the frame whose mask has the shape of the condition mesh's silhouette (each framed by
   its own box, so the subject's place in the video does not count): :func:`key_frame`;
2. phase by phase, the frames within ``radius`` of the key frame are the tracked ones. Each phase is one
   :func:`~worker.refine.refine_sequence` of the whole clip (the camera and the framing are the clip's);
   frames tracked by the previous phase are held at their result (the refinement's anchor term, weight 1),
   and every frame not tracked yet starts from the nearest tracked frame's pose, moved to its own centroid
   (:func:`fill`);
3. the last phase has every frame tracked; its result is the refinement's.

Why these radii (4, 12, 28, then all): a ring of 6 frames and then 14 (radii 6, 20, all) lost the flamingo's
wings again (EucD 0.362 = the static mesh's), as the pose changes too much across a ring for the nearest
tracked pose to be in the right basin. Each phase costs one refinement, so tracking costs about 4 × ``fast``.
Measured in session 31 (docs/refine.md): GT-rendered masks of the dev clips, ``fast``, EucD 0.223 → 0.169,
IoU 0.850 → 0.902.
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
    docstring) -> (the last phase's frames, with the first phase's start IoU and every phase's iterations and
    time; ``{"key_frame", "radii", "iterations"}``).

    ``anchor`` (a chained window's shared frames, the first A): the key frame is then frame 0, since those
    frames are already animated, and they stay held to the anchor with its own weights in every phase.
    The rigid stage (``cfg.iters_global``) runs in the first phase only.
    """
    init = np.asarray(init, dtype=np.float64)
    T = init.shape[0]
    k = 0 if anchor is not None else key_frame(cond, faces, masks)[0]
    steps = [r for r in radii if r < T - 1] + [T]
    t0 = time.perf_counter()
    cur, held, res, iterations, iou_start = init, None, None, 0, None
    for i, r in enumerate(steps):
        w = np.zeros(T) if held is None else held.astype(np.float64)
        frames = cur.copy()
        if anchor is not None:  # the chain's own anchor wins on its frames
            a = len(anchor[1])
            frames[:a] = np.where(np.asarray(anchor[1])[:, None, None] > 0, anchor[0], frames[:a])
            w[:a] = np.maximum(w[:a], anchor[1])
        part = None if progress is None else (lambda f, i=i: progress((i + f) / len(steps)))
        res = refine_sequence(cond, faces, cur, masks, cfg if i == 0 else replace(cfg, iters_global=0), seed=seed,
                              progress=part, anchor=None if not w.any() else (frames, w), depth_ref=depth_ref)
        iterations += res.iterations
        iou_start = res.iou_start if iou_start is None else iou_start
        held = np.abs(np.arange(T) - k) <= r
        cur = fill(res.frames, held)
    assert res is not None
    # the last phase's result, with the whole tracking's start IoU, iterations and time
    res = replace(res, iou_start=iou_start, iterations=iterations, seconds=time.perf_counter() - t0)
    return res, {"key_frame": k, "radii": steps, "iterations": iterations}
