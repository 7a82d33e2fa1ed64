"""Videos longer than the model's window: chained windows, cross-faded into one animation (issue 11).

The span (every frame from ``start``, at most ``max_frames``) is cut into windows of T frames that
overlap by ``overlap`` frames (:mod:`worker.windows`). Window 1 is animated from the user's mesh,
with pose rectification as for one window. Every next window is animated from the result of the
previous one at the first shared frame: its condition pose is the pose the animation already has
there, so the jump offset the model predicts (reported as ``windows[k].jump_offset``, relative to the
mesh's size) should be near zero, and the model still rectifies whatever the previous window got
wrong. Each next window is first translated as a whole so that its shared frames' mean position is
the previous window's (the framing rule fixes the subject only up to translation, and a window
refined on its own silhouettes may place it elsewhere; ``windows[k].shift`` reports that translation
relative to the mesh's size). Over the shared frames the result then fades from one window to the
next (raised cosine), which absorbs the jump the model does predict.

Why the jump is applied rather than forced to zero: forcing it (the model's trajectories from the
condition pose) makes the windows meet exactly, but then every window's error is carried into the
next and the pose drifts. Measured on the robot clip looped to 10 s (bundled model, 4 steps, 6
windows): forced to zero, the per-window silhouette IoU fell 0.17 → 0.03 by window 5 and the motion
grew window after window (mean speed 0.08 → 0.29 per frame); applied, IoU stayed at 0.13-0.21, as one
window from the user's mesh gives (0.17), and every seam stayed within 2× the windows' own speed.

With ``refine`` on, each window is refined against its own silhouettes before it is blended. A continuation
window is refined from its model frames already translated onto and cross-faded into the previous window's
shared frames, and the refinement holds each shared frame near the previous window's with that frame's
cross-fade weight (``worker.windows.blend_into``, ``RefineSettings.w_anchor``). Refined on their own, two
windows fit their silhouettes in different ways and the cross-fade between them jumped: on the robot clip
looped to 10 s (`fast`, 4 steps), seam ratios 2.98 / 6.15 / 5.98 / 0.77 / 0.38 of the windows' speed, and the
stitcher moved windows by up to 0.9 of the mesh's size. Anchored: 2.28 / 4.11 / 5.71 / 2.28 / 1.23, shifts at most
0.09; what is left is the refined motion's own jumps (2.3-3.6 inside the windows; docs/windows.md, session 24).

Memory stays flat in the number of windows: the video is decoded once, window by window
(:func:`worker.video.stream.iter_windows`), and a window's frames, masks and model tensors are
dropped once it is blended. What grows with the video is the output itself: the model-frame
sequence (n × M × 3 float32, M ≤ 8,192 model vertices) and the animation (n × N × 3 float32, N the
mesh's vertices), 12 bytes per vertex-frame each: the size of the GLB's morph targets. The preview is
a second decoding pass (:class:`worker.preview.PreviewStream`).

Silhouette IoU is measured per window as for a one-window job (the window's result and masks, each
framed by its own union box) once the window's frames are final; a frame's reported IoU is that of
the window owning it (the first half of a shared span belongs to the earlier window).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from worker.params import AnimateParams
from worker.pipeline import (
    OutputPaths,
    Result,
    WindowFn,
    _Clock,
    _silhouette_iou,
    base_report,
    display_orientation,
    output_report,
    overlap_of,
    relative_jump,
    run_window,
    write_report,
)
from worker.preview import mask_bounds, square_box, union_bounds
from worker.windows import Stitcher, Window, plan_windows, seam_velocity

#: Per-window stages (their shares of the progress are split over the windows).
WINDOW_STAGES = ("decode_video", "segment", "frame", "model", "refine")


def pinned_segmentation(seg: Any, params: AnimateParams) -> tuple[str, tuple[int, int, int] | None]:
    """The (mode, chroma) that repeats the first window's segmentation ``seg`` on every later window."""
    if seg.method == "uniform_background":
        return "chroma", seg.background_rgb
    if seg.method == "background_subtraction":
        return "auto", None  # the background is estimated again from each window's frames
    return seg.method, params.chroma


def animate_chained(
    clock: _Clock,
    mesh: Any,
    video_path: str | Path,
    params: AnimateParams,
    paths: OutputPaths,
    n: int,
    *,
    runner: Any,
    cfg: Any,
    warnings: list[str],
    on_window: WindowFn | None = None,
) -> Result:
    """Animate ``mesh`` over the first ``n`` frames (> T) from ``params.start``; see the module docstring."""
    from worker.meshio import export_animated_glb
    from worker.video.stream import iter_windows

    T, S = cfg.T, cfg.image_size
    plan = plan_windows(n, T, overlap_of(params, T))
    L = len(plan)
    part = 1.0 / L
    stitch: Stitcher | None = None
    times = np.zeros(n, dtype=np.float64)
    iou = np.zeros(n, dtype=np.float64)
    entries: list[dict[str, Any]] = []
    pending: tuple[Window, np.ndarray] | None = None  # the previous window: IoU once its tail is final
    done: list[Window] = []
    subject = None
    pin = None
    bounds = None
    first: dict[str, Any] = {}
    areas: list[float] = []
    stream = iter_windows(video_path, plan, start_s=params.start)

    def finish(w: Window, masks: np.ndarray, owner_stop: int) -> None:
        assert stitch is not None and subject is not None
        q = _silhouette_iou(stitch.seq[w.start : w.stop], subject.faces, masks, S)
        own_start = w.start + (w.overlap + 1) // 2 if w.index else 0
        iou[own_start:owner_stop] = q[own_start - w.start : owner_stop - w.start]
        entries[w.index]["silhouette_iou"] = {"per_frame": [round(float(x), 4) for x in q], "mean": float(q.mean())}

    model_timings: dict[str, float] = {}
    for _ in range(L):
        before = dict(clock.timings)
        t0 = time.perf_counter()
        with clock.stage("decode_video", part):
            item = next(stream, None)
        if item is None:
            break
        w, clip = item
        if on_window is not None:
            on_window(w.index + 1, L)
        cond = None if w.index == 0 else np.asarray(stitch.seq[w.start], dtype=np.float64)  # type: ignore[union-attr]
        shared = None if w.index == 0 else np.asarray(stitch.seq[w.start : w.start + w.overlap])  # type: ignore[union-attr]
        win = run_window(clock, runner, cfg, mesh, clip, params, subject=subject, cond=cond, part=part,
                         segmentation=pin, anchor=shared)
        runner, subject = win.runner, win.subject
        for k, v in win.model_out.timings.items():
            model_timings[f"model.{k}"] = round(model_timings.get(f"model.{k}", 0.0) + v, 4)
        if stitch is None:
            stitch = Stitcher(n, subject.vertices.shape[0])
            pin = pinned_segmentation(win.seg, params)
            first = {"width": int(clip.rgb.shape[2]), "height": int(clip.rgb.shape[1]), "fps": clip.fps,
                     **display_orientation(clip), "segmentation": win.seg.method}
        shift = stitch.add(w, win.seq.astype(np.float32), align=True)
        times[w.start : w.stop] = clip.times
        bounds = union_bounds(bounds, mask_bounds(win.seg.masks))
        areas += [float(a) for a in win.seg.area]
        warnings += [f"window {w.index + 1}/{L}: {m}" for m in win.warnings]
        entries.append(_window_entry(w, clip, win, clock.timings, before, time.perf_counter() - t0))
        entries[-1]["shift"] = relative_jump(shift[None].astype(np.float64), subject.vertices)
        if pending is not None:
            pw, pmasks = pending
            finish(pw, pmasks, w.start + (w.overlap + 1) // 2)
        pending = (w, win.framed.masks[win.keep])
        done.append(w)
        del win, clip
    if pending is None or stitch is None or subject is None:
        raise RuntimeError("the video gave no window")  # count_frames saw frames: cannot happen
    n_done = done[-1].stop
    finish(pending[0], pending[1], n_done)
    if n_done < n:
        warnings.append(f"the video ended after {n_done} of the {n} frames its header announced")
    seq_view = stitch.seq[:n_done]
    times, iou = times[:n_done], iou[:n_done]
    reference, seams = seam_velocity(seq_view, done)

    with clock.stage("export"):
        frames = np.empty((n_done, mesh.n_vertices, 3), dtype=np.float32)
        for i in range(0, n_done, 64):
            frames[i : i + 64] = subject.to_mesh(np.asarray(seq_view[i : i + 64], dtype=np.float64))
        stats = export_animated_glb(mesh, frames, times, paths.animation, quantize=params.quantize)

    with clock.stage("preview"):
        if params.preview and bounds is not None:
            _write_preview(paths.preview, video_path, done, params, pin, seq_view, subject.faces,
                           square_box(bounds), fps=first["fps"] or 30.0)

    with clock.stage("report"):
        report = base_report(params, cfg, int(entries[0]["num_tokens"]), mesh, subject, warnings)
        report["input"]["video"] = {"kind": "video", **first, "frames_used": n_done,
                                    "mean_subject_area": float(np.mean(areas))}
        report["output"] = output_report(times, stats)
        report["silhouette_iou"] = {"per_frame": [round(float(x), 4) for x in iou], "mean": float(np.mean(iou))}
        refined = [e["refine"] for e in entries if e["refine"] is not None]
        report["refine"] = None if not refined else {"mode": params.refine, "per_window": refined}
        report["windows"] = entries
        report["seams"] = [{**s, "window": k + 2} for k, s in enumerate(seams)]
        report["motion"] = {"mean_velocity_inside_windows": reference,
                            "max_seam_ratio": max((s["ratio"] for s in seams), default=0.0)}
    report["timings_s"] = {**clock.timings, **model_timings}
    write_report(paths.report, report)
    return Result(paths=paths, report=report, frames=frames, times=times, frames_no_jump=None)


def _window_entry(w: Window, clip: Any, win: Any, timings: dict[str, float], before: dict[str, float],
                  seconds: float) -> dict[str, Any]:
    """``windows[k]`` of the report (its IoU is added once the window's frames are final)."""
    rf = win.refine
    return {
        "index": w.index + 1,
        "start_frame": w.start,
        "frames": w.frames,
        "overlap": w.overlap,
        "start_s": round(float(clip.times[0]), 6),
        "end_s": round(float(clip.times[-1]), 6),
        "segmentation": win.seg.method,
        "mean_subject_area": float(np.mean(win.seg.area)),
        "condition": "mesh" if w.index == 0 else "previous_window",
        "jump_offset": relative_jump(win.model_out.jump, win.subject.vertices),
        "num_tokens": win.model_out.num_tokens,
        "refine": None if rf is None else {
            "used": rf["used"], "start": rf["start"], "seconds": rf["seconds"],
            "iou_before": rf["silhouette_iou_before"]["mean"], "iou_after": rf["silhouette_iou_after"]["mean"],
        },
        "seconds": round(seconds, 4),
        "timings_s": {
            **{k: round(timings.get(k, 0.0) - before.get(k, 0.0), 4) for k in WINDOW_STAGES},
            **{f"model.{k}": round(v, 4) for k, v in win.model_out.timings.items()},
        },
    }


def _write_preview(path: Path, video_path: str | Path, windows: list[Window], params: AnimateParams,
                   pin: Any, seq_view: np.ndarray, faces: np.ndarray, box: tuple[float, float, float],
                   *, fps: float) -> None:
    """Second pass over the video: each window's new frames (decoded and segmented again) beside the result."""
    from worker.preview import PreviewStream
    from worker.video import segment
    from worker.video.stream import iter_windows

    stream = PreviewStream(path, seq_view, faces, box, fps=fps)
    ok = False
    try:
        for w, clip in iter_windows(video_path, windows, start_s=params.start):
            seg = segment(clip, mode=pin[0], chroma_rgb=pin[1], check=False)
            new = stream.written - w.start
            stream.add(clip.rgb[new:], seg.masks[new:])
        ok = True
    finally:
        stream.close(ok)
