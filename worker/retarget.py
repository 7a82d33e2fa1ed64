"""Pose retargeting: a still image as the "video" (issue 11).

What we chose, and why. The image goes through the same pipeline as a video: it is decoded
(:mod:`worker.image`), segmented exactly like a video frame (alpha channel, black or uniform
background; a single frame has no motion for background subtraction) and framed; the model sees it
repeated to T frames, i.e. a video of a subject holding the pose. Frame 1 of the model's output is
the rectified pose, the mesh moved by the predicted jump offset onto the image's pose (the paper's
pose rectification, which is what retargets a pose); with ``refine`` on it is pulled onto the
image's silhouette: a search over whole-part turns (:mod:`worker.pose_search`, from the model's pose and
from the mesh's own), a ``fast`` refinement and a second search move it out of the far pose, then the
refinement of that one frame runs :data:`IMAGE_REFINE_RESTARTS` times with different surface samples
(softer rigidity, :func:`worker.refine.after_search`) and a search-and-refine polish follows; the best fit
seen is kept (:func:`worker.refine.refine_for_job`, ``articulate``). Two outputs:

- ``posed.glb``: the input mesh in the image's pose, static (worker/posed.py);
- ``animation.glb``: the mesh moving from its own pose to the image's over ``transition`` seconds,
  keyed at 30 fps with a raised-cosine ease (vertex positions interpolated linearly between the two
  poses, which is exact at both ends; ``transition = 0`` gives the posed mesh as one keyframe).

The preview shows the image beside the transition, the report the posed mesh's silhouette IoU with
the image (``silhouette_iou``; the transition's per-frame IoU is not meaningful and not reported).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from worker.errors import NoForeground
from worker.params import AnimateParams
from worker.pipeline import (
    MAX_INPUT_VERTICES,
    OutputPaths,
    ProgressFn,
    Result,
    WindowFn,
    _Clock,
    _silhouette_iou,
    base_report,
    get_runner,
    model_config,
    output_report,
    prepare_subject,
    relative_jump,
    run_model,
    run_refine,
    write_report,
)

#: Keyframe rate of the transition animation.
TRANSITION_FPS = 30.0

#: Refinement restarts of an image job (sample seeds seed, seed + 1, ...; the best fit is kept). From a far
#: pose the fit's local minimum depends on the seed (dev clips, ``refine=full``: flamingo 0.60-0.71, robot
#: 0.61-0.73 over seeds 0-2, docs/windows.md); one frame is cheap, so an image job refines three times
#: (after the part search; five instead of three moved the dev figures by -0.01…+0.01, session 12).
IMAGE_REFINE_RESTARTS = 3


def transition_weights(seconds: float, fps: float = TRANSITION_FPS) -> tuple[np.ndarray, np.ndarray]:
    """(times (K,), weights (K,)) of a transition of ``seconds``: weights rise from 0 to 1 by
    0.5 (1 - cos(pi t / seconds)); ``seconds = 0`` gives the single keyframe (0, 1)."""
    k = int(round(seconds * fps))
    if k < 1:
        return np.zeros(1), np.ones(1)
    times = np.arange(k + 1, dtype=np.float64) / fps
    times[-1] = seconds
    return times, 0.5 * (1.0 - np.cos(np.pi * times / seconds))


def animate_image(
    mesh_path: str | Path,
    image_path: str | Path,
    params: AnimateParams,
    paths: OutputPaths,
    *,
    progress: ProgressFn | None = None,
    runner: Any = None,
    on_window: WindowFn | None = None,
) -> Result:
    """Pose the mesh at ``mesh_path`` like the subject of the image at ``image_path`` (see the module)."""
    from model.silhouette import Framed, frame
    from worker.image import probe_image, read_image, segment_image
    from worker.meshio import export_animated_glb, load_mesh
    from worker.posed import export_posed_glb

    clock = _Clock(progress)
    warnings: list[str] = []
    with clock.stage("load_mesh"):
        mesh = load_mesh(mesh_path, max_vertices=MAX_INPUT_VERTICES)
        warnings += mesh.warnings
        info = probe_image(image_path)  # refuse a bad image before the model is loaded
        runner, cfg = model_config(params, runner)
        T, S = cfg.T, cfg.image_size
    if on_window is not None:
        on_window(1, 1)

    with clock.stage("decode_video"):
        clip = read_image(image_path)
        warnings += clip.warnings

    with clock.stage("segment"):
        seg = segment_image(clip, params.segmentation, chroma_rgb=params.chroma)
        warnings += seg.warnings

    with clock.stage("frame"):
        try:
            framed = frame(seg.masks, S)  # (1, S, S)
        except ValueError as exc:
            raise NoForeground("empty", f"no subject found in the image: {exc}") from None
        sil = np.repeat(framed.masks, T, axis=0)  # a video of the subject holding the pose

    with clock.stage("model"):
        runner = runner or get_runner(params.preset, params.device)
        subject = prepare_subject(mesh, params, warnings)
        faces = subject.faces
        model_out = run_model(runner, cfg, params, subject.vertices, faces, sil, clip.rgb, seg.masks)
        posed_view = model_out.frames[:1]  # (1, M, 3): the rectified pose

    with clock.stage("refine") as refine_progress:  # that one frame onto the image's silhouette
        posed_view, refine_report = run_refine(params, subject.vertices, faces, posed_view, framed.masks, S,
                                               refine_progress, restarts=IMAGE_REFINE_RESTARTS,
                                               articulate=True)

    with clock.stage("export"):
        times, ease = transition_weights(params.transition)
        rest_view = subject.vertices[None]
        seq_view = rest_view + ease[:, None, None] * (posed_view - rest_view)  # (K, M, 3)
        posed = subject.to_mesh(posed_view)[0]  # (N, 3) mesh frame, original order
        rest = mesh.vertices
        frames = rest[None] + ease[:, None, None] * (posed - rest)[None]
        frames[-1] = posed
        stats = export_animated_glb(mesh, frames, times, paths.animation, quantize=params.quantize)
        posed_path = paths.posed or paths.animation.with_name(paths.animation.stem + "_posed.glb")
        posed_bytes = export_posed_glb(mesh, posed, posed_path)

    iou = _silhouette_iou(posed_view, faces, framed.masks, S)
    iou_rest = _silhouette_iou(rest_view, faces, framed.masks, S)
    with clock.stage("preview"):
        if params.preview:
            from worker.preview import write_preview

            K = len(times)
            rep_framed = Framed(masks=np.repeat(framed.masks, K, axis=0), box=framed.box)
            write_preview(paths.preview, np.repeat(clip.rgb, K, axis=0), rep_framed, seq_view, faces, S,
                          fps=TRANSITION_FPS)

    with clock.stage("report"):
        report = base_report(params, cfg, model_out.num_tokens, mesh, subject, warnings)
        report["input"]["video"] = {
            "kind": "image",
            "format": info.format,
            "width": int(clip.rgb.shape[2]),
            "height": int(clip.rgb.shape[1]),
            "frames_used": 1,
            "segmentation": seg.method,
            "mean_subject_area": float(np.mean(seg.area)),
        }
        report["output"] = output_report(times, stats)
        report["output"]["posed"] = {"file": posed_path.name, "bytes": posed_bytes}
        report["retarget"] = {
            "transition_s": params.transition,
            "keyframes": int(len(times)),
            "jump_offset": relative_jump(model_out.jump, subject.vertices),
            "silhouette_iou_input_pose": float(iou_rest[0]),
        }
        report["silhouette_iou"] = {"per_frame": [round(float(iou[0]), 4)], "mean": float(iou[0])}
        report["refine"] = refine_report
        report["windows"] = None
        report["seams"] = []
    report["timings_s"] = {**clock.timings, **{f"model.{k}": round(v, 4) for k, v in model_out.timings.items()}}
    write_report(paths.report, report)
    return Result(paths=paths, report=report, frames=frames, times=times, frames_no_jump=None, posed=posed)
