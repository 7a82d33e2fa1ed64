"""``rdmesh animate`` (the main job, with a progress bar) and ``rdmesh eval`` (the dev-clip table)."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import typer
from pydantic import ValidationError

from worker.errors import InvalidParameters


def _params(**kwargs: Any) -> Any:
    from worker.params import AnimateParams

    try:
        return AnimateParams(**{k: v for k, v in kwargs.items() if v is not None})
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first.get("loc", ())) or "parameters"
        raise InvalidParameters("invalid_value", f"{where}: {first.get('msg')}") from None


def _parse_chroma(text: str | None) -> tuple[int, int, int] | None:
    if text is None:
        return None
    try:
        r, g, b = (int(x) for x in text.split(","))
    except ValueError:
        raise InvalidParameters("bad_chroma", f"--chroma must be R,G,B with integers 0-255, not {text!r}") from None
    return r, g, b


class _Bar:
    """A tqdm bar driven by the pipeline's (stage, fraction) callback."""

    def __init__(self, enabled: bool) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=1000, unit="‰", disable=not enabled, bar_format="{desc:<18}{bar}| {elapsed}")

        self.windows = ""

    def __call__(self, stage: str, fraction: float) -> None:
        self.bar.set_description_str(stage + self.windows)
        self.bar.update(max(0, int(fraction * 1000) - self.bar.n))

    def window(self, k: int, total: int) -> None:
        """Window ``k`` of ``total`` starts (shown beside the stage when there are several)."""
        self.windows = f" {k}/{total}" if total > 1 else ""

    def close(self) -> None:
        self.bar.close()


def animate(
    mesh: Annotated[Path, typer.Argument(help="The static mesh: .glb or .gltf with embedded buffers.")],
    video: Annotated[
        Path, typer.Argument(help="The motion: .mp4, .mov, .webm or .gif; or a still image (.png, .jpg, .webp, .avif).")
    ],
    out: Annotated[Path, typer.Option("-o", "--out", help="The animated GLB to write.")] = Path("animation.glb"),
    preset: Annotated[
        str, typer.Option(help="small (the bundled CPU model) or official (released checkpoints + Wan2.2).")
    ] = "small",
    steps: Annotated[int | None, typer.Option(help="Sampler grid points (default: the preset's).")] = None,
    cfg_scale: Annotated[float | None, typer.Option(help="Classifier-free guidance scale.")] = None,
    seed: Annotated[int, typer.Option(help="Random seed: same seed, same result.")] = 0,
    start: Annotated[float, typer.Option(help="Start time in the video (s).")] = 0.0,
    span: Annotated[
        float | None, typer.Option(help="Resample this many seconds into the model's frames (one window).")
    ] = None,
    windows: Annotated[
        str, typer.Option(help="auto (every frame, chained windows past T) or single (the first T frames).")
    ] = "auto",
    overlap: Annotated[
        int | None, typer.Option(help="Frames shared by consecutive windows, cross-faded (default T/4: 16).")
    ] = None,
    max_frames: Annotated[int | None, typer.Option(help="Animate at most this many video frames.")] = None,
    transition: Annotated[
        float, typer.Option(help="Image input: seconds from the mesh's pose to the image's pose.")
    ] = 1.0,
    segmentation: Annotated[str, typer.Option(help="auto, alpha, threshold or chroma.")] = "auto",
    chroma: Annotated[str | None, typer.Option(help="Background colour R,G,B for chroma.")] = None,
    view: Annotated[float, typer.Option(help="Camera yaw around the subject (deg): 0 front, 90 its left.")] = 0.0,
    device: Annotated[str, typer.Option(help="cpu, cuda or auto.")] = "cpu",
    quantize: Annotated[str, typer.Option(help="Morph targets as float32 or int16.")] = "float32",
    preview: Annotated[bool, typer.Option(help="Write the preview MP4.")] = True,
    refine: Annotated[str | None, typer.Option(help="Silhouette refinement: off, fast or full (default off).")] = None,
    refine_start: Annotated[
        str | None, typer.Option(help="Refine from: auto, model, static or track (default: auto).")
    ] = None,
    weights: Annotated[Path | None, typer.Option(help="Model weights (default: the bundled small model).")] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Animate MESH to follow VIDEO: writes OUT.glb, OUT_preview.mp4 and OUT_report.json.

    A video longer than the model's window (T frames) is animated in chained windows; a still image
    retargets the pose: OUT.glb moves from the mesh's pose to the image's, OUT_posed.glb holds it.
    """
    from worker.cli import existing_file
    from worker.pipeline import OutputPaths, get_runner
    from worker.pipeline import animate as run

    params = _params(
        preset=preset,
        steps=steps,
        cfg_scale=cfg_scale,
        seed=seed,
        start=start,
        span=span,
        windows=windows,
        overlap=overlap,
        max_frames=max_frames,
        transition=transition,
        segmentation=segmentation,
        chroma=_parse_chroma(chroma),
        view=view,
        device=device,
        quantize=quantize,
        preview=preview,
        refine=refine,
        refine_start=refine_start,
    )
    existing_file(mesh)
    existing_file(video)
    runner = get_runner(params.preset, params.device, weights) if weights is not None else None
    bar = _Bar(progress and sys.stderr.isatty())
    try:
        result = run(mesh, video, params, OutputPaths.beside(out), progress=bar, runner=runner, on_window=bar.window)
    finally:
        bar.close()
    rep = result.report
    total = sum(v for k, v in rep["timings_s"].items() if "." not in k)
    if rep["input"]["video"]["kind"] == "image":
        typer.echo(f"posed {rep['input']['mesh']['vertices']:,} vertices like the image "
                   f"({rep['output']['frames']}-keyframe transition of {rep['retarget']['transition_s']:g} s)")
        typer.echo(f"  silhouette IoU of the posed mesh {rep['silhouette_iou']['mean']:.3f}, {total:.2f} s")
    else:
        typer.echo(f"animated {rep['input']['mesh']['vertices']:,} vertices over {rep['output']['frames']} frames")
        typer.echo(f"  mean silhouette IoU {rep['silhouette_iou']['mean']:.3f}, {total:.2f} s")
    if rep.get("windows"):
        ratios = ", ".join(f"{s['ratio']:.2f}" for s in rep["seams"])
        typer.echo(f"  {len(rep['windows'])} windows of {rep['model']['T']} frames, "
                   f"overlap {rep['windows'][1]['overlap']}; "
                   f"seam velocity jump / mean velocity: {ratios}")
    if rep.get("refine") and "per_window" not in rep["refine"]:
        r = rep["refine"]
        verdict = "kept" if r["used"] else "not kept (no better than the model)"
        typer.echo(f"  refinement ({r['mode']}, from {r['start']}): IoU {r['silhouette_iou_before']['mean']:.3f} -> "
                   f"{r['silhouette_iou_after']['mean']:.3f} in {r['seconds']:.1f} s, {verdict}")
    for w in rep["warnings"]:
        typer.echo(f"  warning: {w}")
    typer.echo(f"wrote {result.paths.animation}")
    if result.posed is not None:
        typer.echo(f"wrote {result.paths.posed}")
    if params.preview:
        typer.echo(f"wrote {result.paths.preview}")
    typer.echo(f"wrote {result.paths.report}")


#: The refined columns of ``rdmesh eval``: (key prefix, name).
REFINED = (("mr_", "model+refine"), ("sr_", "static+refine"), ("tr_", "track+refine"))


def evaluate(
    clips_dir: Annotated[Path, typer.Argument(help="Folders in the dev-clip format (mesh.glb, video.mp4, gt.npz).")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Report directory.")] = Path("out/eval"),
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    steps: Annotated[int | None, typer.Option(help="Sampler grid points.")] = None,
    weights: Annotated[Path | None, typer.Option(help="Model weights (default: bundled).")] = None,
    refine: Annotated[str, typer.Option(help="Refinement mode of the refined columns: fast, full or off.")] = "fast",
    image: Annotated[
        bool, typer.Option("--image", help="Pose retargeting: each clip's first video frame as the image.")
    ] = False,
    track: Annotated[
        bool, typer.Option("--track", help="A third refined column: refine_start=track (docs/refine.md).")
    ] = False,
) -> None:
    """Run the pipeline on every clip and write a markdown table, per-clip PNG strips and a JSON summary.

    Columns: the model alone, the model then refinement, and refinement starting from the static mesh
    (``--refine off`` leaves out the refined runs; ``--track`` adds refinement tracked out from the frame the
    static mesh fits, ``refine_start=track``). ``--image``: pose retargeting instead, the
    clip's first video frame as a PNG; the posed mesh's silhouette IoU with that frame, without and
    with refinement (``image.md``, ``image.json``).
    """
    import numpy as np
    import torch

    if image:
        _evaluate_images(clips_dir, out, seed=seed, steps=steps, weights=weights, refine=refine)
        return

    from model.train.metrics import eucd_per_frame
    from worker.pipeline import OutputPaths, get_runner
    from worker.pipeline import animate as run
    from worker.refine import edge_distortion, jitter, part_separation

    clips = sorted(p for p in clips_dir.iterdir() if (p / "mesh.glb").is_file() and (p / "gt.npz").is_file())
    if not clips:
        raise InvalidParameters("no_clips", f"no clip folders (mesh.glb + video.mp4 + gt.npz) under {clips_dir}")
    runner = get_runner("small", "cpu", weights)
    variants = {"": _params(seed=seed, steps=steps, refine="off")}
    if refine != "off":
        variants["mr_"] = _params(seed=seed, steps=steps, refine=refine, refine_start="model", preview=False)
        variants["sr_"] = _params(seed=seed, steps=steps, refine=refine, refine_start="static", preview=False)
        if track:
            variants["tr_"] = _params(seed=seed, steps=steps, refine=refine, refine_start="track", preview=False)
    refined = [p for p in REFINED if p[0] in variants]
    rows = []
    for clip in clips:
        gt = np.load(clip / "gt.npz")
        rest = gt["rest"].astype(np.float64)
        row: dict[str, Any] = {"clip": clip.name}
        for prefix, params in variants.items():
            res = run(clip / "mesh.glb", clip / "video.mp4", params, OutputPaths.in_dir(out / clip.name / (
                prefix.rstrip("_") or "model")), runner=runner)
            T = min(len(res.frames), gt["seq"].shape[0])
            seq = gt["seq"][:T].astype(np.float64)

            def per_frame(pred: np.ndarray, seq: np.ndarray = seq, rest: np.ndarray = rest) -> np.ndarray:
                t = [torch.as_tensor(np.asarray(x, dtype=np.float64))[None] for x in (pred, seq, rest)]
                return eucd_per_frame(*t)[0].numpy()

            e = per_frame(res.frames[:T])
            row |= {
                f"{prefix}eucd": float(e.mean()),
                f"{prefix}eucd_frame1": float(e[0]),
                f"{prefix}iou": res.report["silhouette_iou"]["mean"],
                f"{prefix}edge": edge_distortion(res.frames[:T], rest, gt["faces"]),
                f"{prefix}jitter": jitter(res.frames[:T], seq),
                f"{prefix}parts": part_separation(res.frames[:T], rest, gt["faces"]),
                f"{prefix}seconds": sum(v for k, v in res.report["timings_s"].items() if "." not in k),
            }
            if prefix:
                rep = res.report["refine"]
                row |= {f"{prefix}refine_seconds": res.report["timings_s"]["refine"], f"{prefix}used": rep["used"]}
            else:
                e_static = per_frame(np.repeat(rest[None], T, axis=0))
                e_nj = per_frame(res.frames_no_jump[:T])
                row |= {
                    "static_eucd": float(e_static.mean()),
                    "static_eucd_frame1": float(e_static[0]),
                    "no_rect_eucd": float(e_nj.mean()),
                    "no_rect_eucd_frame1": float(e_nj[0]),
                }
                _strip(out / f"{clip.name}.png", res, gt)
        rows.append(row)
        line = f"{clip.name}: EucD model {row['eucd']:.4f}"
        line += "".join(f", {name} {row[p + 'eucd']:.4f}" for p, name in refined)
        line += f" (static {row['static_eucd']:.4f}); IoU model {row['iou']:.3f}"
        line += "".join(f", {name} {row[p + 'iou']:.3f}" for p, name in refined)
        typer.echo(line)
    _write_table(out, rows, refined=refined)
    typer.echo(f"wrote {out / 'eval.md'} and {out / 'eval.json'}")


def _write_table(out: Path, rows: list[dict[str, Any]], refined: Sequence[tuple[str, str]] = ()) -> None:
    import numpy as np

    heads = {"eucd": "EucD", "eucd_frame1": "EucD frame 1", "iou": "silhouette IoU", "static_eucd": "static EucD",
             "static_eucd_frame1": "static frame 1", "no_rect_eucd": "no-rect. EucD",
             "no_rect_eucd_frame1": "no-rect. frame 1", "edge": "edge distortion", "jitter": "jitter",
             "parts": "part separation"}
    for p, name in refined:
        heads |= {f"{p}eucd": f"{name} EucD", f"{p}eucd_frame1": f"{name} frame 1", f"{p}iou": f"{name} IoU",
                  f"{p}edge": f"{name} edge dist.", f"{p}jitter": f"{name} jitter", f"{p}parts": f"{name} parts",
                  f"{p}refine_seconds": f"{name} refine s"}
    keys = list(heads)
    mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    lines = ["| clip | " + " | ".join(heads[k] for k in keys) + " |", "|" + " --- |" * (len(keys) + 1)]
    for r in [*rows, {"clip": "**mean**", **mean}]:
        lines.append(f"| {r['clip']} | " + " | ".join(f"{r[k]:.4f}" for k in keys) + " |")
    ratio = mean["eucd"] / mean["static_eucd"] if mean["static_eucd"] else float("nan")
    lines += ["", f"Mean EucD / static baseline: model {ratio:.3f}"]
    ratios = {"model": ratio}
    for p, name in refined:
        ratios[name] = mean[f"{p}eucd"] / mean["static_eucd"] if mean["static_eucd"] else float("nan")
        lines[-1] += f", {name} {ratios[name]:.3f}"
    lines[-1] += "."
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.md").write_text("\n".join(lines) + "\n")
    (out / "eval.json").write_text(json.dumps({"clips": rows, "mean": mean, "ratio_to_static": ratio,
                                               "ratios_to_static": ratios}, indent=2))


def _strip(path: Path, res: Any, gt: Any) -> None:
    """One PNG per clip: result silhouettes (top) against ground-truth silhouettes (bottom), 8 frames."""
    import numpy as np
    from PIL import Image

    from model.silhouette import render_framed_silhouettes
    from worker.meshio import load_mesh

    mesh = load_mesh(res.paths.animation)
    T = min(len(res.frames), gt["seq"].shape[0])
    pick = np.linspace(0, T - 1, 8).round().astype(int)
    top = render_framed_silhouettes(res.frames[pick], mesh.faces, 128).masks
    bottom = render_framed_silhouettes(gt["seq"][pick].astype(np.float64), gt["faces"], 128).masks
    img = np.concatenate([np.concatenate(list(top), axis=1), np.concatenate(list(bottom), axis=1)], axis=0)
    Image.fromarray((img * 255).astype(np.uint8)).save(path)


def _evaluate_images(clips_dir: Path, out: Path, *, seed: int, steps: int | None, weights: Path | None,
                     refine: str) -> None:
    """``rdmesh eval --image``: per clip, the posed mesh's silhouette IoU with the clip's first frame."""
    import numpy as np
    import torch
    from PIL import Image

    from model.train.metrics import eucd_per_frame
    from worker.pipeline import OutputPaths, get_runner
    from worker.pipeline import animate as run
    from worker.video import read_frames

    clips = sorted(p for p in clips_dir.iterdir() if (p / "mesh.glb").is_file() and (p / "video.mp4").is_file())
    if not clips:
        raise InvalidParameters("no_clips", f"no clip folders (mesh.glb + video.mp4) under {clips_dir}")
    runner = get_runner("small", "cpu", weights)
    modes = ["off"] + ([refine] if refine != "off" else [])
    rows = []
    for clip in clips:
        d = out / clip.name
        d.mkdir(parents=True, exist_ok=True)
        png = d / "image.png"
        Image.fromarray(read_frames(clip / "video.mp4", num_frames=1).rgb[0]).save(png)
        row: dict[str, Any] = {"clip": clip.name}
        for mode in modes:
            res = run(clip / "mesh.glb", png, _params(seed=seed, steps=steps, refine=mode, preview=False),
                      OutputPaths.in_dir(d / f"refine_{mode}"), runner=runner)
            rep = res.report
            key = "model" if mode == "off" else f"refine_{mode}"
            row[f"{key}_iou"] = rep["silhouette_iou"]["mean"]
            row[f"{key}_seconds"] = sum(v for k, v in rep["timings_s"].items() if "." not in k)
            row["input_pose_iou"] = rep["retarget"]["silhouette_iou_input_pose"]
            if (clip / "gt.npz").is_file():  # pose error against the frame's ground truth (EucD of frame 1)
                gt = np.load(clip / "gt.npz")
                t = [torch.as_tensor(np.asarray(x, dtype=np.float64))[None]
                     for x in (res.posed[None], gt["seq"][:1], gt["rest"])]
                row[f"{key}_eucd"] = float(eucd_per_frame(*t)[0, 0])
                row["static_eucd"] = float(eucd_per_frame(t[2][:, None], t[1], t[2])[0, 0])
        rows.append(row)
        line = f"{clip.name}: posed-mesh IoU model {row['model_iou']:.3f}"
        if refine != "off":
            line += f", model+refine({refine}) {row[f'refine_{refine}_iou']:.3f}"
        typer.echo(line + f" (input pose {row['input_pose_iou']:.3f})")
    keys = [k for k in rows[0] if k != "clip"]
    mean = {k: float(np.mean([r[k] for r in rows if k in r])) for k in keys}
    lines = ["| clip | " + " | ".join(keys) + " |", "|" + " --- |" * (len(keys) + 1)]
    for r in [*rows, {"clip": "**mean**", **mean}]:
        lines.append(f"| {r['clip']} | " + " | ".join(f"{r[k]:.4f}" if k in r else "" for k in keys) + " |")
    (out / "image.md").write_text("\n".join(lines) + "\n")
    (out / "image.json").write_text(json.dumps({"clips": rows, "mean": mean}, indent=2))
    typer.echo(f"wrote {out / 'image.md'} and {out / 'image.json'}")
