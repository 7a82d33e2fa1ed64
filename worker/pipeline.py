"""The animation job, stage by stage (DESIGN.md §5), each stage timed and reporting progress.

load mesh → decode video → segment → frame silhouettes → (proxy) → model (encode video, encode mesh,
sample, decode) → export animated GLB → preview → report. ``animate`` is deterministic for a given
seed; the model is loaded once per process (:func:`get_runner`) and reused across calls.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from worker.errors import InvalidParameters, NoForeground
from worker.params import AnimateParams

ProgressFn = Callable[[str, float], None]

#: Stages in order with their share of a typical job's time (for one overall progress fraction).
STAGES: dict[str, float] = {
    "load_mesh": 0.02,
    "decode_video": 0.05,
    "segment": 0.10,
    "frame": 0.02,
    "model": 0.45,
    "refine": 0.10,
    "export": 0.06,
    "preview": 0.15,
    "report": 0.05,
}
BUNDLED_WEIGHTS = Path(__file__).resolve().parents[1] / "model" / "weights" / "small.safetensors"
#: Welded vertices the model animates directly; larger meshes go through a decimated proxy.
VERTEX_BUDGET = {"small": 8192, "official": 8192}
#: Vertices of an input mesh we read at all (before welding).
MAX_INPUT_VERTICES = 1_000_000


@dataclass
class OutputPaths:
    """Where a job writes its results."""

    animation: Path
    preview: Path
    report: Path

    @classmethod
    def beside(cls, glb: str | Path) -> OutputPaths:
        glb = Path(glb)
        return cls(glb, glb.with_name(glb.stem + "_preview.mp4"), glb.with_name(glb.stem + "_report.json"))

    @classmethod
    def in_dir(cls, directory: str | Path) -> OutputPaths:
        d = Path(directory)
        return cls(d / "animation.glb", d / "preview.mp4", d / "report.json")


@dataclass
class Result:
    """What a job produced."""

    paths: OutputPaths
    report: dict[str, Any]
    frames: np.ndarray = field(repr=False)  # (T, N, 3) original vertex order
    times: np.ndarray = field(repr=False)  # (T,)
    frames_no_jump: np.ndarray = field(repr=False)  # (T, N, 3) the no-rectification baseline (jump forced to 0)


class _Clock:
    """Times stages and turns stage-local fractions into one overall progress fraction."""

    def __init__(self, progress: ProgressFn | None) -> None:
        self.progress = progress
        self.timings: dict[str, float] = {}
        self.done = 0.0

    @contextmanager
    def stage(self, name: str) -> Iterator[Callable[[float], None]]:
        share = STAGES[name]

        def report(fraction: float) -> None:
            if self.progress is not None:
                self.progress(name, min(1.0, self.done + share * max(0.0, min(1.0, fraction))))

        report(0.0)
        t0 = time.perf_counter()
        try:
            yield report
        finally:
            self.timings[name] = round(time.perf_counter() - t0, 4)
            self.done += share
            if self.progress is not None:
                self.progress(name, min(1.0, self.done))


_RUNNERS: dict[tuple[str, str], Any] = {}


def get_runner(preset: str = "small", device: str = "cpu", weights: str | Path | None = None) -> Any:
    """The process-wide model for (preset, device), loaded on first use."""
    from worker.runner import ModelRunner

    if device == "auto":
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    key = (preset, device)
    if key not in _RUNNERS:
        if preset == "official":  # the released checkpoints + Wan2.2 from local directories (worker/official.py)
            from worker.official import official_runner

            _RUNNERS[key] = official_runner(device, weights)
            return _RUNNERS[key]
        if preset != "small":
            raise InvalidParameters("preset_unavailable", f"preset {preset!r} needs its checkpoints configured")
        path = Path(weights or os.environ.get("RDMESH_WEIGHTS", BUNDLED_WEIGHTS))
        if not path.is_file():
            raise InvalidParameters("weights_missing", f"model weights not found at {path} (run `make train`)")
        _RUNNERS[key] = ModelRunner.from_bundle(path, device=device)
    return _RUNNERS[key]


def yaw_matrix(degrees: float) -> np.ndarray:
    """Rotation about +Y by ``degrees`` (right-handed)."""
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def animate(
    mesh_path: str | Path,
    video_path: str | Path,
    params: AnimateParams | None = None,
    out: OutputPaths | str | Path = "animation.glb",
    *,
    progress: ProgressFn | None = None,
    runner: Any = None,
) -> Result:
    """Animate the mesh at ``mesh_path`` to follow the video at ``video_path``; write GLB, preview, report."""
    from model.config import preset
    from model.silhouette import frame
    from worker.meshio import export_animated_glb, load_mesh
    from worker.video import probe_video, read_frames, segment

    params = params or AnimateParams()
    paths = out if isinstance(out, OutputPaths) else OutputPaths.beside(out)
    clock = _Clock(progress)
    warnings: list[str] = []
    with clock.stage("load_mesh"):
        mesh = load_mesh(mesh_path, max_vertices=MAX_INPUT_VERTICES)
        warnings += mesh.warnings
        probe_video(video_path)  # refuse a bad video before the model is loaded

    # Frames and framing come from the preset; the model itself is loaded only once the inputs passed.
    if runner is None and params.preset == "official":  # T comes from its checkpoint's training_config.json
        runner = get_runner(params.preset, params.device)
    cfg = runner.cfg if runner is not None else preset(params.preset)
    T, S = cfg.T, cfg.image_size

    with clock.stage("decode_video"):
        clip = read_frames(video_path, num_frames=T, start_s=params.start, span_s=params.span)
        warnings += clip.warnings

    with clock.stage("segment"):
        seg = segment(clip, mode=params.segmentation, chroma_rgb=params.chroma)
        warnings += seg.warnings

    with clock.stage("frame"):
        try:
            framed = frame(seg.masks, S)
        except ValueError as exc:
            raise NoForeground("empty", f"no subject found in the video: {exc}") from None
        keep = _unique_frames(clip.indices)  # span resampling of a short clip repeats frames
        n_out = len(keep)
        sil = framed.masks
        if sil.shape[0] < T:  # a short video: the model still sees T frames, the last one held
            warnings.append(f"the video has {sil.shape[0]} frames; the model's window is {T}, last frame repeated")
            sil = np.concatenate([sil, np.repeat(sil[-1:], T - sil.shape[0], axis=0)])

    with clock.stage("model"):
        runner = runner or get_runner(params.preset, params.device)
        # A Wan video encoder (official preset) sees the RGB frames with the subject over black.
        video_kw = {"video_rgb": _over_black(clip.rgb, seg.masks, T)} if cfg.video_encoder == "wan" else {}
        rot = yaw_matrix(-params.view)  # into the model's frame: the video camera becomes the front camera
        centre = mesh.welded_vertices.mean(axis=0)
        cond = (mesh.welded_vertices - centre) @ rot.T + centre
        faces = mesh.welded_faces
        budget = VERTEX_BUDGET.get(params.preset, 8192)
        proxy = None
        if cond.shape[0] > budget:
            from worker.proxy import build_proxy

            proxy = build_proxy(cond, faces, budget)
            warnings.append(
                f"{cond.shape[0]} welded vertices: animated through a {proxy.vertices.shape[0]}-vertex proxy"
            )
            model_out = runner.animate(
                proxy.vertices, proxy.faces, sil, steps=params.steps, cfg_scale=params.cfg_scale, seed=params.seed,
                **video_kw,
            )
            view_faces = proxy.faces
            welded = proxy.transfer(model_out.frames[keep], cond)
            welded_nj = proxy.transfer(model_out.frames_no_jump[keep], cond)
        else:
            model_out = runner.animate(
                cond, faces, sil, steps=params.steps, cfg_scale=params.cfg_scale, seed=params.seed, **video_kw
            )
            view_faces = faces
            welded, welded_nj = model_out.frames[keep], model_out.frames_no_jump[keep]
        # As seen by the video's camera (the proxy's surface when there is one): for IoU and preview.
        seq_view = model_out.frames[keep]
        frames = mesh.unweld((welded - centre) @ rot + centre)  # back to the mesh's own frame and vertex order
        frames_nj = mesh.unweld(((welded_nj - centre) @ rot + centre).astype(np.float32))
        del welded, welded_nj
        times = clip.times[keep]

    with clock.stage("refine") as refine_progress:
        refine_report = None
        if params.refine != "off":
            from worker.refine import refine_for_job

            rf = refine_for_job(
                proxy.vertices if proxy is not None else cond,
                view_faces, seq_view, framed.masks[keep],
                lambda seq: _silhouette_iou(seq, view_faces, framed.masks[keep], S),
                params.refine, params.refine_start, seed=params.seed, progress=refine_progress,
            )
            refine_report = rf.report
            if rf.frames is not None:
                seq_view = rf.frames
                welded = proxy.transfer(rf.frames, cond) if proxy is not None else rf.frames
                frames = mesh.unweld((welded - centre) @ rot + centre)
                del welded

    with clock.stage("export"):
        stats = export_animated_glb(mesh, frames, times, paths.animation, quantize=params.quantize)

    iou = _silhouette_iou(seq_view, view_faces, framed.masks[keep], S)
    with clock.stage("preview"):
        if params.preview:
            from worker.preview import write_preview

            write_preview(paths.preview, clip.rgb[keep], framed, seq_view, view_faces, S, fps=clip.fps or 30.0)

    with clock.stage("report"):
        report = {
            "params": params.model_dump(mode="json"),
            "model": {"preset": cfg.name, "T": T, "image_size": S, "num_tokens": model_out.num_tokens},
            "input": {
                "mesh": {
                    "vertices": mesh.n_vertices,
                    "welded_vertices": mesh.n_welded,
                    "faces": int(mesh.faces.shape[0]),
                    "proxy_vertices": None if proxy is None else int(proxy.vertices.shape[0]),
                },
                "video": {
                    "width": int(clip.rgb.shape[2]),
                    "height": int(clip.rgb.shape[1]),
                    "fps": clip.fps,
                    "frames_used": n_out,
                    "segmentation": seg.method,
                    "mean_subject_area": float(np.mean(seg.area)),
                },
            },
            "output": {
                "frames": n_out,
                "times": [round(float(t), 6) for t in times],
                "bytes": stats.bytes,
                "bytes_per_vertex_frame": stats.bytes_per_vertex_frame,
            },
            "silhouette_iou": {"per_frame": [round(float(x), 4) for x in iou], "mean": float(np.mean(iou))},
            "refine": refine_report,
            "timings_s": {},
            "warnings": warnings,
            "environment": {"python": platform.python_version(), "machine": platform.machine()},
        }
    report["timings_s"] = {**clock.timings, **{f"model.{k}": round(v, 4) for k, v in model_out.timings.items()}}
    paths.report.parent.mkdir(parents=True, exist_ok=True)
    tmp = paths.report.with_name(paths.report.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2))
    tmp.replace(paths.report)
    return Result(paths=paths, report=report, frames=frames, times=times, frames_no_jump=frames_nj)


def _over_black(rgb: np.ndarray, masks: np.ndarray, T: int) -> np.ndarray:
    """Frames (n, H, W, 3) uint8 composited over black by their masks (n, H, W); the last repeated up to T."""
    out = np.round(rgb.astype(np.float32) * masks[..., None]).astype(np.uint8)
    return np.concatenate([out, np.repeat(out[-1:], T - len(out), axis=0)]) if len(out) < T else out


def _unique_frames(indices: np.ndarray) -> np.ndarray:
    """Positions of the first occurrence of each decoded frame, in order."""
    _, first = np.unique(np.asarray(indices), return_index=True)
    return np.sort(first)


def _silhouette_iou(seq: np.ndarray, faces: np.ndarray, video_masks: np.ndarray, size: int) -> np.ndarray:
    """Per-frame IoU of the result's framed silhouettes against the video's framed masks (both > 0.5)."""
    from model.silhouette import render_framed_silhouettes, silhouette_iou

    return silhouette_iou(render_framed_silhouettes(seq, faces, size).masks, video_masks)
