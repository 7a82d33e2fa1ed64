"""``rdmesh animate`` (the main job, with a progress bar) and ``rdmesh eval`` (the dev-clip table)."""

from __future__ import annotations

import json
import sys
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

        self.bar = tqdm(total=1000, unit="‰", disable=not enabled, bar_format="{desc:<14}{bar}| {elapsed}")

    def __call__(self, stage: str, fraction: float) -> None:
        self.bar.set_description_str(stage)
        self.bar.update(max(0, int(fraction * 1000) - self.bar.n))

    def close(self) -> None:
        self.bar.close()


def animate(
    mesh: Annotated[Path, typer.Argument(help="The static mesh: .glb or .gltf with embedded buffers.")],
    video: Annotated[Path, typer.Argument(help="The motion: .mp4, .mov, .webm or .gif.")],
    out: Annotated[Path, typer.Option("-o", "--out", help="The animated GLB to write.")] = Path("animation.glb"),
    preset: Annotated[
        str, typer.Option(help="small (the bundled CPU model) or official (released checkpoints + Wan2.2).")
    ] = "small",
    steps: Annotated[int | None, typer.Option(help="Sampler grid points (default: the preset's).")] = None,
    cfg_scale: Annotated[float | None, typer.Option(help="Classifier-free guidance scale.")] = None,
    seed: Annotated[int, typer.Option(help="Random seed: same seed, same result.")] = 0,
    start: Annotated[float, typer.Option(help="Start time in the video (s).")] = 0.0,
    span: Annotated[float | None, typer.Option(help="Resample this many seconds into the model's frames.")] = None,
    segmentation: Annotated[str, typer.Option(help="auto, alpha, threshold or chroma.")] = "auto",
    chroma: Annotated[str | None, typer.Option(help="Background colour R,G,B for chroma.")] = None,
    view: Annotated[float, typer.Option(help="Camera yaw around the subject (deg): 0 front, 90 its left.")] = 0.0,
    device: Annotated[str, typer.Option(help="cpu, cuda or auto.")] = "cpu",
    quantize: Annotated[str, typer.Option(help="Morph targets as float32 or int16.")] = "float32",
    preview: Annotated[bool, typer.Option(help="Write the preview MP4.")] = True,
    weights: Annotated[Path | None, typer.Option(help="Model weights (default: the bundled small model).")] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Animate MESH to follow VIDEO: writes OUT.glb, OUT_preview.mp4 and OUT_report.json."""
    from worker.cli import _existing_file
    from worker.pipeline import OutputPaths, get_runner
    from worker.pipeline import animate as run

    params = _params(
        preset=preset,
        steps=steps,
        cfg_scale=cfg_scale,
        seed=seed,
        start=start,
        span=span,
        segmentation=segmentation,
        chroma=_parse_chroma(chroma),
        view=view,
        device=device,
        quantize=quantize,
        preview=preview,
    )
    _existing_file(mesh)
    _existing_file(video)
    runner = get_runner(params.preset, params.device, weights) if weights is not None else None
    bar = _Bar(progress and sys.stderr.isatty())
    try:
        result = run(mesh, video, params, OutputPaths.beside(out), progress=bar, runner=runner)
    finally:
        bar.close()
    rep = result.report
    total = sum(v for k, v in rep["timings_s"].items() if "." not in k)
    typer.echo(f"animated {rep['input']['mesh']['vertices']:,} vertices over {rep['output']['frames']} frames")
    typer.echo(f"  mean silhouette IoU {rep['silhouette_iou']['mean']:.3f}, {total:.2f} s")
    for w in rep["warnings"]:
        typer.echo(f"  warning: {w}")
    typer.echo(f"wrote {result.paths.animation}")
    if params.preview:
        typer.echo(f"wrote {result.paths.preview}")
    typer.echo(f"wrote {result.paths.report}")


def evaluate(
    clips_dir: Annotated[Path, typer.Argument(help="Folders in the dev-clip format (mesh.glb, video.mp4, gt.npz).")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Report directory.")] = Path("out/eval"),
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    steps: Annotated[int | None, typer.Option(help="Sampler grid points.")] = None,
    weights: Annotated[Path | None, typer.Option(help="Model weights (default: bundled).")] = None,
) -> None:
    """Run the pipeline on every clip and write a markdown table, per-clip PNG strips and a JSON summary."""
    import numpy as np
    import torch

    from model.train.metrics import eucd_per_frame
    from worker.pipeline import OutputPaths, get_runner
    from worker.pipeline import animate as run

    clips = sorted(p for p in clips_dir.iterdir() if (p / "mesh.glb").is_file() and (p / "gt.npz").is_file())
    if not clips:
        raise InvalidParameters("no_clips", f"no clip folders (mesh.glb + video.mp4 + gt.npz) under {clips_dir}")
    runner = get_runner("small", "cpu", weights)
    params = _params(seed=seed, steps=steps)
    rows = []
    for clip in clips:
        gt = np.load(clip / "gt.npz")
        res = run(clip / "mesh.glb", clip / "video.mp4", params, OutputPaths.in_dir(out / clip.name), runner=runner)
        T = min(len(res.frames), gt["seq"].shape[0])
        rest = gt["rest"].astype(np.float64)
        seq = gt["seq"][:T].astype(np.float64)
        def per_frame(pred: np.ndarray, seq: np.ndarray = seq, rest: np.ndarray = rest) -> np.ndarray:
            t = [torch.as_tensor(np.asarray(x, dtype=np.float64))[None] for x in (pred, seq, rest)]
            return eucd_per_frame(*t)[0].numpy()

        e = per_frame(res.frames[:T])
        e_static = per_frame(np.repeat(rest[None], T, axis=0))
        e_nj = per_frame(res.frames_no_jump[:T])
        row = {
            "clip": clip.name,
            "eucd": float(e.mean()),
            "eucd_frame1": float(e[0]),
            "iou": res.report["silhouette_iou"]["mean"],
            "static_eucd": float(e_static.mean()),
            "static_eucd_frame1": float(e_static[0]),
            "no_rect_eucd": float(e_nj.mean()),
            "no_rect_eucd_frame1": float(e_nj[0]),
            "seconds": sum(v for k, v in res.report["timings_s"].items() if "." not in k),
        }
        rows.append(row)
        _strip(out / f"{clip.name}.png", res, gt)
        typer.echo(f"{clip.name}: EucD {row['eucd']:.4f} (static {row['static_eucd']:.4f}), IoU {row['iou']:.3f}")
    _write_table(out, rows)
    typer.echo(f"wrote {out / 'eval.md'} and {out / 'eval.json'}")


def _write_table(out: Path, rows: list[dict[str, Any]]) -> None:
    import numpy as np

    keys = ["eucd", "eucd_frame1", "iou", "static_eucd", "static_eucd_frame1", "no_rect_eucd", "no_rect_eucd_frame1"]
    mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    lines = [
        "| clip | EucD | EucD frame 1 | silhouette IoU | static EucD | static frame 1 | no-rect. EucD "
        "| no-rect. frame 1 |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in [*rows, {"clip": "**mean**", **mean}]:
        lines.append(f"| {r['clip']} | " + " | ".join(f"{r[k]:.4f}" for k in keys) + " |")
    ratio = mean["eucd"] / mean["static_eucd"] if mean["static_eucd"] else float("nan")
    lines += ["", f"Mean EucD / static baseline: {ratio:.3f}."]
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.md").write_text("\n".join(lines) + "\n")
    (out / "eval.json").write_text(json.dumps({"clips": rows, "mean": mean, "ratio_to_static": ratio}, indent=2))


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
