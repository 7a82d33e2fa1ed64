"""The animation job, stage by stage (DESIGN.md §5), each stage timed and reporting progress.

load mesh → decode video → segment → frame silhouettes → (proxy) → model (encode video, encode mesh,
sample, decode) → export animated GLB → preview → report. ``animate`` is deterministic for a given
seed; the model is loaded once per process (:func:`get_runner`) and reused across calls.

Three kinds of job share these stages (issue 11): one window of T frames (this module), a video
longer than T in chained windows (:mod:`worker.chain`: decode → … → refine run once per window), and
a still image, pose retargeting (:mod:`worker.retarget`). :func:`animate` picks one.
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
#: ``on_window(k, L)``: window k (1-based) of L starts.
WindowFn = Callable[[int, int], None]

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
    posed: Path | None = None  # the static posed GLB of an image job

    @classmethod
    def beside(cls, glb: str | Path) -> OutputPaths:
        glb = Path(glb)
        return cls(
            glb,
            glb.with_name(glb.stem + "_preview.mp4"),
            glb.with_name(glb.stem + "_report.json"),
            glb.with_name(glb.stem + "_posed.glb"),
        )

    @classmethod
    def in_dir(cls, directory: str | Path) -> OutputPaths:
        d = Path(directory)
        return cls(d / "animation.glb", d / "preview.mp4", d / "report.json", d / "posed.glb")


@dataclass
class Result:
    """What a job produced."""

    paths: OutputPaths
    report: dict[str, Any]
    frames: np.ndarray = field(repr=False)  # (T, N, 3) original vertex order (float32 for chained windows)
    times: np.ndarray = field(repr=False)  # (T,)
    # (T, N, 3) the no-rectification baseline (jump forced to 0); None for chained windows and images
    frames_no_jump: np.ndarray | None = field(repr=False)
    posed: np.ndarray | None = field(default=None, repr=False)  # (N, 3) an image job's posed mesh


class _Clock:
    """Times stages and turns stage-local fractions into one overall progress fraction."""

    def __init__(self, progress: ProgressFn | None) -> None:
        self.progress = progress
        self.timings: dict[str, float] = {}
        self.done = 0.0

    @contextmanager
    def stage(self, name: str, part: float = 1.0) -> Iterator[Callable[[float], None]]:
        """Time stage ``name``; ``part`` < 1 for a stage run once per window (its share split, timings summed)."""
        share = STAGES[name] * part

        def report(fraction: float) -> None:
            if self.progress is not None:
                self.progress(name, min(1.0, self.done + share * max(0.0, min(1.0, fraction))))

        report(0.0)
        t0 = time.perf_counter()
        try:
            yield report
        finally:
            self.timings[name] = round(self.timings.get(name, 0.0) + time.perf_counter() - t0, 4)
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


@dataclass
class Subject:
    """The user's mesh as the model sees it: welded, rotated by ``view`` into the model's frame, and
    decimated to a proxy when it is beyond the vertex budget."""

    mesh: Any  # worker.meshio.Mesh
    rot: np.ndarray  # (3, 3) mesh frame -> model frame (about ``centre``)
    centre: np.ndarray  # (3,)
    cond: np.ndarray  # (Nw, 3) welded vertices in the model's frame
    proxy: Any = None  # worker.proxy.Proxy | None

    @property
    def vertices(self) -> np.ndarray:
        """(M, 3) what the model animates: the proxy's vertices, else the welded mesh."""
        return self.proxy.vertices if self.proxy is not None else self.cond

    @property
    def faces(self) -> np.ndarray:
        """(F, 3) faces of :attr:`vertices`."""
        return self.proxy.faces if self.proxy is not None else self.mesh.welded_faces

    def welded(self, seq: np.ndarray) -> np.ndarray:
        """(t, M, 3) model-frame frames of :attr:`vertices` -> (t, Nw, 3) welded, still in the model's frame."""
        return self.proxy.transfer(seq, self.cond) if self.proxy is not None else seq

    def to_mesh(self, seq: np.ndarray) -> np.ndarray:
        """(t, M, 3) model-frame frames -> (t, N, 3) in the mesh's own frame and original vertex order."""
        return self.mesh.unweld((self.welded(seq) - self.centre) @ self.rot + self.centre)


def prepare_subject(mesh: Any, params: AnimateParams, warnings: list[str]) -> Subject:
    """Rotate the welded mesh into the model's frame; build a proxy beyond the vertex budget."""
    rot = yaw_matrix(-params.view)  # into the model's frame: the video camera becomes the front camera
    centre = mesh.welded_vertices.mean(axis=0)
    cond = (mesh.welded_vertices - centre) @ rot.T + centre
    proxy = None
    budget = VERTEX_BUDGET.get(params.preset, 8192)
    if cond.shape[0] > budget:
        from worker.proxy import build_proxy

        proxy = build_proxy(cond, mesh.welded_faces, budget)
        warnings.append(f"{cond.shape[0]} welded vertices: animated through a {proxy.vertices.shape[0]}-vertex proxy")
    return Subject(mesh=mesh, rot=rot, centre=centre, cond=cond, proxy=proxy)


@dataclass
class WindowOutput:
    """One window through segment → frame → model → refine, in the model's frame."""

    seq: np.ndarray = field(repr=False)  # (t, M, 3) the window's real frames (refined when refinement was kept)
    seq_no_jump: np.ndarray = field(repr=False)  # (t, M, 3) the model's trajectories from the condition pose
    framed: Any = field(repr=False)  # model.silhouette.Framed of the window's t real frames
    seg: Any = field(repr=False)  # worker.video.Segmentation (full-resolution masks)
    model_out: Any = field(repr=False)  # worker.runner.ModelOutput (T frames)
    keep: np.ndarray = field(repr=False)  # (t,) positions of the real frames among the clip's frames
    runner: Any = field(repr=False)  # the model that ran (loaded on first use)
    subject: Subject = field(repr=False)
    refine: dict[str, Any] | None = None
    warnings: list[str] = field(default_factory=list)


def run_window(
    clock: _Clock,
    runner: Any,
    cfg: Any,
    mesh: Any,
    clip: Any,
    params: AnimateParams,
    *,
    subject: Subject | None = None,
    cond: np.ndarray | None = None,
    part: float = 1.0,
    segmentation: tuple[str, tuple[int, int, int] | None] | None = None,
    rectify: bool = True,
    anchor: np.ndarray | None = None,
) -> WindowOutput:
    """Animate ``mesh`` over the frames of ``clip`` from the pose ``cond`` (M, 3) in the model's frame
    (default: the mesh itself, whose pose the model rectifies).

    ``runner`` and ``subject`` are loaded/prepared in the model stage when None (the first window).
    ``segmentation`` overrides ``(mode, chroma)`` (chained windows keep the first window's method).
    Stages segment, frame, model and refine are timed on ``clock`` with the share ``part``.
    ``rectify=False`` uses the model's trajectories from ``cond`` with the jump offset forced to zero
    (a chained window whose condition pose already is its first frame), refined as usual.
    ``anchor`` (o, M, 3): a chained window's shared frames as the previous window left them. With refinement
    on, the model's frames are first translated onto them and cross-faded into them over the shared frames
    (:func:`worker.windows.blend_into`), and the refinement keeps each shared frame near them with the
    previous window's cross-fade weight, so two windows refined on their own silhouettes still meet.
    """
    from model.silhouette import frame
    from worker.video import segment

    T, S = cfg.T, cfg.image_size
    warnings: list[str] = []
    mode, chroma = segmentation or (params.segmentation, params.chroma)
    with clock.stage("segment", part):
        seg = segment(clip, mode=mode, chroma_rgb=chroma)
        warnings += seg.warnings

    with clock.stage("frame", part):
        try:
            framed = frame(seg.masks, S)
        except ValueError as exc:
            raise NoForeground("empty", f"no subject found in the video: {exc}") from None
        keep = _unique_frames(clip.indices)  # span resampling of a short clip repeats frames
        sil = framed.masks
        if sil.shape[0] < T:  # a short video: the model still sees T frames, the last one held
            warnings.append(f"the video has {sil.shape[0]} frames; the model's window is {T}, last frame repeated")
            sil = np.concatenate([sil, np.repeat(sil[-1:], T - sil.shape[0], axis=0)])

    with clock.stage("model", part):
        runner = runner or get_runner(params.preset, params.device)
        subject = subject or prepare_subject(mesh, params, warnings)
        cond = subject.vertices if cond is None else cond
        model_out = run_model(runner, cfg, params, cond, subject.faces, sil, clip.rgb, seg.masks)
        seq_nj = model_out.frames_no_jump[keep]
        seq = model_out.frames[keep] if rectify else seq_nj

    with clock.stage("refine", part) as refine_progress:
        held = None
        if anchor is not None and params.refine != "off":
            from worker.windows import blend_into

            seq, held = blend_into(anchor, seq)
        seq, refine_report = run_refine(params, cond, subject.faces, seq, framed.masks[keep], S, refine_progress,
                                        rest=subject.vertices, anchor=held)
    return WindowOutput(seq=seq, seq_no_jump=seq_nj, framed=framed, seg=seg, model_out=model_out, keep=keep,
                        runner=runner, subject=subject, refine=refine_report, warnings=warnings)


def run_model(runner: Any, cfg: Any, params: AnimateParams, cond: np.ndarray, faces: np.ndarray,
              sil: np.ndarray, rgb: np.ndarray, masks: np.ndarray) -> Any:
    """The model stage of a window or an image: ``cond`` (M, 3) animated to follow the framed silhouettes
    ``sil`` (T, S, S); a Wan video encoder (official preset) sees the RGB frames ``rgb`` with the subject
    (``masks``, the segmentation's) over black instead. -> the runner's ``ModelOutput``."""
    video_kw = {"video_rgb": _over_black(rgb, masks, cfg.T)} if cfg.video_encoder == "wan" else {}
    return runner.animate(cond, faces, sil, steps=params.steps, cfg_scale=params.cfg_scale, seed=params.seed,
                          **video_kw)


def run_refine(params: AnimateParams, cond: np.ndarray, faces: np.ndarray, seq: np.ndarray, masks: np.ndarray,
               size: int, progress: Callable[[float], None] | None = None, *,
               rest: np.ndarray | None = None, restarts: int = 1, articulate: bool = False,
               anchor: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, dict[str, Any] | None]:
    """The refine stage (``params.refine``): ``seq`` (T, M, 3) pulled onto the framed ``masks`` (T, S, S)
    -> (the sequence to export, ``report.refine`` or None when off). The model's ``seq`` comes back
    unchanged when refinement is off or did not raise the IoU. ``rest``: the shape rigidity keeps
    (default ``cond``; a chained window passes the user's mesh). ``restarts``: refinement runs with that
    many sample seeds and keeps the best fit; ``articulate``: a part search first (one frame only; both
    :func:`worker.refine.refine_for_job`); ``anchor``: (frames, weights) the first frames are held near."""
    if params.refine == "off":
        return seq, None
    from worker.refine import refine_for_job

    rf = refine_for_job(cond, faces, seq, masks, lambda q: _silhouette_iou(q, faces, masks, size),
                        params.refine, params.refine_start, rest=rest, seed=params.seed, restarts=restarts,
                        articulate=articulate, progress=progress, anchor=anchor)
    return (seq if rf.frames is None else rf.frames), rf.report


def animate(
    mesh_path: str | Path,
    video_path: str | Path,
    params: AnimateParams | None = None,
    out: OutputPaths | str | Path = "animation.glb",
    *,
    progress: ProgressFn | None = None,
    runner: Any = None,
    on_window: WindowFn | None = None,
) -> Result:
    """Animate the mesh at ``mesh_path`` to follow the video (or image) at ``video_path``; write GLB, preview,
    report (and, for an image, the posed GLB).

    ``on_window(k, L)`` is called as window ``k`` (1-based) of ``L`` starts.
    """
    from worker.media import media_kind

    params = params or AnimateParams()
    paths = out if isinstance(out, OutputPaths) else OutputPaths.beside(out)
    if media_kind(video_path) == "image":
        from worker.retarget import animate_image

        return animate_image(mesh_path, video_path, params, paths, progress=progress, runner=runner,
                             on_window=on_window)
    return _animate_video(mesh_path, video_path, params, paths, progress=progress, runner=runner,
                          on_window=on_window)


def model_config(params: AnimateParams, runner: Any) -> tuple[Any, Any]:
    """(runner or None, the preset's ModelConfig): the official preset's T comes from its checkpoint."""
    from model.config import preset

    if runner is None and params.preset == "official":  # T comes from its checkpoint's training_config.json
        runner = get_runner(params.preset, params.device)
    return runner, (runner.cfg if runner is not None else preset(params.preset))


def overlap_of(params: AnimateParams, T: int) -> int:
    """The overlap of consecutive windows: ``params.overlap``, else T / 4 (16 for T = 64)."""
    return params.overlap if params.overlap is not None else max(1, T // 4)


def plan_frames(video_path: str | Path, params: AnimateParams, T: int, limits: Any = None) -> int | None:
    """Frames the job animates in chained windows, or None for one window (``windows=single``, ``span``,
    or no more than T frames from ``start``); ``limits``: :class:`worker.video.VideoLimits`."""
    if params.windows == "single" or params.span is not None:
        return None
    if params.overlap is not None and not 1 <= params.overlap <= T // 2:
        raise InvalidParameters("overlap", f"overlap must be in [1, {T // 2}] for the model's {T}-frame window")
    from worker.video.stream import count_frames

    n = count_frames(video_path, start_s=params.start, limits=limits)
    if params.max_frames is not None:
        n = min(n, params.max_frames)
    return n if n > T else None


def _animate_video(
    mesh_path: str | Path,
    video_path: str | Path,
    params: AnimateParams,
    paths: OutputPaths,
    *,
    progress: ProgressFn | None,
    runner: Any,
    on_window: WindowFn | None,
) -> Result:
    from worker.meshio import export_animated_glb, load_mesh
    from worker.video import probe_video, read_frames

    clock = _Clock(progress)
    warnings: list[str] = []
    with clock.stage("load_mesh"):
        mesh = load_mesh(mesh_path, max_vertices=MAX_INPUT_VERTICES)
        warnings += mesh.warnings
        probe_video(video_path)  # refuse a bad video before the model is loaded
        # Frames and framing come from the preset; the model itself is loaded only once the inputs passed.
        runner, cfg = model_config(params, runner)
        T, S = cfg.T, cfg.image_size
        n_chain = plan_frames(video_path, params, T)
    if n_chain is not None:
        from worker.chain import animate_chained

        return animate_chained(clock, mesh, video_path, params, paths, n_chain, runner=runner, cfg=cfg,
                               warnings=warnings, on_window=on_window)
    if on_window is not None:
        on_window(1, 1)

    with clock.stage("decode_video"):
        num = T if params.span is not None or params.max_frames is None else min(T, params.max_frames)
        clip = read_frames(video_path, num_frames=num, start_s=params.start, span_s=params.span)
        warnings += clip.warnings

    win = run_window(clock, runner, cfg, mesh, clip, params)
    warnings += win.warnings
    subject = win.subject
    keep, seq_view, view_faces = win.keep, win.seq, subject.faces
    frames = subject.to_mesh(seq_view)  # back to the mesh's own frame and vertex order
    frames_nj = subject.to_mesh(win.model_out.frames_no_jump[keep]).astype(np.float32)
    times = clip.times[keep]

    with clock.stage("export"):
        stats = export_animated_glb(mesh, frames, times, paths.animation, quantize=params.quantize)

    iou = _silhouette_iou(seq_view, view_faces, win.framed.masks[keep], S)
    with clock.stage("preview"):
        if params.preview:
            from worker.preview import write_preview

            write_preview(paths.preview, clip.rgb[keep], win.framed, seq_view, view_faces, S, fps=clip.fps or 30.0)

    with clock.stage("report"):
        report = base_report(params, cfg, win.model_out.num_tokens, mesh, subject, warnings)
        report["input"]["video"] = video_report(clip, win.seg, len(keep))
        report["output"] = output_report(times, stats)
        report["silhouette_iou"] = {"per_frame": [round(float(x), 4) for x in iou], "mean": float(np.mean(iou))}
        report["refine"] = win.refine
        report["windows"] = None
        report["seams"] = []
    report["timings_s"] = {**clock.timings, **{f"model.{k}": round(v, 4) for k, v in win.model_out.timings.items()}}
    write_report(paths.report, report)
    return Result(paths=paths, report=report, frames=frames, times=times, frames_no_jump=frames_nj)


def base_report(
    params: AnimateParams, cfg: Any, num_tokens: int, mesh: Any, subject: Subject, warnings: list[str]
) -> dict[str, Any]:
    """The report's parts every kind of job has (the caller fills video, output, IoU, refine, timings)."""
    return {
        "params": params.model_dump(mode="json"),
        "model": {"preset": cfg.name, "T": cfg.T, "image_size": cfg.image_size, "num_tokens": num_tokens},
        "input": {
            "mesh": {
                "vertices": mesh.n_vertices,
                "welded_vertices": mesh.n_welded,
                "faces": int(mesh.faces.shape[0]),
                "proxy_vertices": None if subject.proxy is None else int(subject.proxy.vertices.shape[0]),
            },
        },
        "timings_s": {},
        "warnings": warnings,
        "environment": {"python": platform.python_version(), "machine": platform.machine()},
    }


def video_report(clip: Any, seg: Any, frames_used: int, mean_area: float | None = None) -> dict[str, Any]:
    """``input.video`` of the report."""
    return {
        "kind": "video",
        "width": int(clip.rgb.shape[2]),
        "height": int(clip.rgb.shape[1]),
        "fps": clip.fps,
        **display_orientation(clip),
        "frames_used": frames_used,
        "segmentation": seg.method,
        "mean_subject_area": float(np.mean(seg.area)) if mean_area is None else mean_area,
    }


def display_orientation(clip: Any) -> dict[str, Any]:
    """The display rotation (counter-clockwise degrees) and mirror applied to the decoded frames."""
    info = getattr(clip, "info", None)
    return {"rotation": int(getattr(info, "rotation", 0)), "mirrored": bool(getattr(info, "mirrored", False))}


def output_report(times: np.ndarray, stats: Any) -> dict[str, Any]:
    """``output`` of the report: frames, keyframe times, GLB bytes."""
    return {
        "frames": int(len(times)),
        "times": [round(float(t), 6) for t in times],
        "bytes": stats.bytes,
        "bytes_per_vertex_frame": stats.bytes_per_vertex_frame,
    }


def relative_jump(jump: np.ndarray, cond: np.ndarray) -> float:
    """Mean length of the jump offset ``jump`` (M, 3) over the mesh's scale (largest centred |coordinate| of
    ``cond`` (M, 3), the DMesh normalisation): 0 when the model keeps the condition pose."""
    scale = float(np.abs(cond - cond.mean(axis=0)).max()) or 1.0
    return round(float(np.linalg.norm(jump, axis=-1).mean()) / scale, 6)


def write_report(path: Path, report: dict[str, Any]) -> None:
    """Write the report JSON atomically (a reader never sees half of it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2))
    tmp.replace(path)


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
