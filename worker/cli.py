"""The ``rdmesh`` command line: inspect meshes, show what the model sees of a video, and (later) animate.

Every user error is printed as ``error[code/reason]: message`` on stderr with exit status 2; an
unexpected failure prints one line and exits with 70 (no traceback unless ``RDMESH_DEBUG=1``).
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from functools import wraps
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from worker.cli_data import data_app
from worker.cli_train import train_app
from worker.errors import RDMeshError

app = typer.Typer(
    name="rdmesh",
    help="R-DMesh: animate a static 3D mesh to follow a video.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.add_typer(data_app, name="data")
app.add_typer(train_app, name="train")


@app.callback()
def _root() -> None:
    """R-DMesh: animate a static 3D mesh to follow a video."""


EXIT_USER_ERROR = 2
EXIT_INTERNAL = 70
F = TypeVar("F", bound=Callable[..., Any])


def _fail(message: str, code: int) -> None:
    typer.echo(message, err=True)
    raise typer.Exit(code)


def user_errors(fn: F) -> F:
    """Turn typed input errors (and anything unexpected) into one line on stderr and an exit status."""

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except RDMeshError as exc:
            _fail(f"error[{exc.code}/{exc.reason}]: {exc.message}", EXIT_USER_ERROR)
        except (typer.Exit, typer.Abort, KeyboardInterrupt):
            raise
        except Exception as exc:
            if os.environ.get("RDMESH_DEBUG"):
                raise
            _fail(f"internal error: {type(exc).__name__}: {exc} (set RDMESH_DEBUG=1 for a traceback)", EXIT_INTERNAL)

    return wrapper  # type: ignore[return-value]


def existing_file(path: Path) -> Path:
    """``path`` when it is a file, else the CLI's ``invalid_parameters`` error (also used by cli_animate)."""
    if not path.is_file():
        from worker.errors import InvalidParameters

        raise InvalidParameters("no_such_file", f"{path} does not exist or is not a file")
    return path


# ---------------------------------------------------------------------- inspect
@app.command()
@user_errors
def inspect(
    mesh: Annotated[Path, typer.Argument(help="A .glb or .gltf (embedded buffers) file.")],
    max_vertices: Annotated[int, typer.Option(help="Refuse meshes with more vertices than this.")] = 500_000,
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON object instead of text.")] = False,
) -> None:
    """Counts, bounding box, welded vertex count and limits of a mesh."""
    from worker.meshio import load_mesh

    m = load_mesh(existing_file(mesh), max_vertices=max_vertices)
    lo, hi = m.bbox
    doc = m.document.json
    info = {
        "file": str(mesh),
        "format": "glb" if m.document.is_glb else "gltf",
        "bytes": m.document.file_size,
        "mesh_nodes": len({i.node for i in m.instances}),
        "primitives": len(m.instances),
        "vertices": m.n_vertices,
        "faces": int(m.faces.shape[0]),
        "welded_vertices": m.n_welded,
        "welded_faces": int(m.welded_faces.shape[0]),
        "materials": len(doc.get("materials", []) or []),
        "textures": len(doc.get("textures", []) or []),
        "animations_in_file": len(doc.get("animations", []) or []),
        "skinned": bool(doc.get("skins")),
        "bbox_min": lo.tolist(),
        "bbox_max": hi.tolist(),
        "bbox_diagonal": m.bbox_diagonal,
        "limits": {"max_vertices": max_vertices, "within": m.n_vertices <= max_vertices},
        "warnings": m.warnings,
    }
    if as_json:
        typer.echo(json.dumps(info, indent=2))
        return
    typer.echo(f"{mesh}: {info['format'].upper()}, {info['bytes']:,} bytes")
    typer.echo(f"  {info['mesh_nodes']} mesh node(s), {info['primitives']} triangle primitive(s)")
    typer.echo(f"  vertices {info['vertices']:,} (welded {info['welded_vertices']:,}), faces {info['faces']:,}")
    typer.echo(f"  materials {info['materials']}, textures {info['textures']}, skinned {info['skinned']}")
    typer.echo(f"  bbox min {_fmt(lo)} max {_fmt(hi)} diagonal {info['bbox_diagonal']:.4g}")
    typer.echo(f"  within limits: yes (max {max_vertices:,} vertices)")
    for w in m.warnings:
        typer.echo(f"  warning: {w}")


# ---------------------------------------------------------------------- silhouettes
@app.command()
@user_errors
def silhouettes(
    video: Annotated[Path, typer.Argument(help="An .mp4, .mov, .webm (alpha kept) or .gif file.")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Where to write the framed silhouette MP4.")],
    mode: Annotated[str, typer.Option(help="auto, alpha, threshold (black background) or chroma.")] = "auto",
    chroma: Annotated[str | None, typer.Option(help="Background colour for --mode chroma, as R,G,B (0-255).")] = None,
    frames: Annotated[int, typer.Option(help="Number of frames T the model sees.")] = 64,
    start: Annotated[float, typer.Option(help="Start time in seconds.")] = 0.0,
    span: Annotated[float | None, typer.Option(help="Resample this many seconds into T frames.")] = None,
    size: Annotated[int, typer.Option(help="Side S of the framed square silhouettes.")] = 256,
    with_input: Annotated[bool, typer.Option(help="Put the framed input frames beside the silhouettes.")] = False,
) -> None:
    """Write the framed silhouettes the model sees for a video (segmentation + shared framing)."""
    import numpy as np

    from model.silhouette import crop_and_resize, frame
    from worker.errors import InvalidParameters, NoForeground
    from worker.video import read_frames, segment
    from worker.video_out import write_mp4

    if mode not in ("auto", "alpha", "threshold", "chroma"):
        raise InvalidParameters("bad_mode", f"--mode must be auto, alpha, threshold or chroma, not {mode!r}")
    if not 1 <= frames <= 4096 or not 16 <= size <= 1024:
        raise InvalidParameters("out_of_range", "--frames must be in 1..4096 and --size in 16..1024")
    chroma_rgb = _parse_rgb(chroma) if chroma is not None else None
    if mode == "chroma" and chroma_rgb is None:
        raise InvalidParameters("missing_chroma", "--mode chroma needs --chroma R,G,B")
    clip = read_frames(existing_file(video), num_frames=frames, start_s=start, span_s=span)
    seg = segment(clip, mode=mode, chroma_rgb=chroma_rgb)
    try:
        framed = frame(seg.masks, size)
    except ValueError as exc:
        raise NoForeground("empty", f"no subject found in the video: {exc}") from None
    picture = framed.masks
    if with_input:
        grey = clip.rgb.astype(np.float32).mean(axis=-1) / 255.0
        picture = np.concatenate([crop_and_resize(grey, framed.box, size), picture], axis=2)
    write_mp4(out, picture, clip.fps or 30.0)
    x0, y0, side = framed.box
    typer.echo(
        f"{video}: {len(clip.times)} frames ({clip.times[0]:.3f}-{clip.times[-1]:.3f} s at {clip.fps:.3g} fps), "
        f"{clip.rgb.shape[2]}x{clip.rgb.shape[1]}, segmentation {seg.method}"
    )
    typer.echo(f"  framing box x0={x0:.1f} y0={y0:.1f} side={side:.1f} px -> {size}x{size}")
    typer.echo(f"  mean subject area {float(np.mean(seg.area)):.1%} of the frame")
    for w in [*clip.warnings, *seg.warnings]:
        typer.echo(f"  warning: {w}")
    if clip.short:
        typer.echo(f"  warning: the video has only {len(clip.times)} of the {frames} frames asked for")
    typer.echo(f"wrote {out}")


def _parse_rgb(text: str) -> tuple[int, int, int]:
    from worker.errors import InvalidParameters

    try:
        r, g, b = (int(x) for x in text.split(","))
    except ValueError:
        raise InvalidParameters("bad_chroma", f"--chroma must be R,G,B with integers 0-255, not {text!r}") from None
    if not all(0 <= c <= 255 for c in (r, g, b)):
        raise InvalidParameters("bad_chroma", "--chroma components must be in 0..255")
    return r, g, b


# ---------------------------------------------------------------------- animate / eval
def _register_job_commands() -> None:
    from worker.cli_animate import animate, evaluate

    app.command("animate")(user_errors(animate))
    app.command("eval")(user_errors(evaluate))


_register_job_commands()


@app.command("import-official")
@user_errors
def import_official(
    src: Annotated[Path, typer.Argument(help="The official R-DMesh checkpoint directory (its ckpts/ layout).")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Our safetensors file to write.")],
    rf_exp: Annotated[str, typer.Option(help="DiT experiment folder name.")] = "rdmeshdit",
    rf_epoch: Annotated[str, typer.Option(help="DiT epoch tag (rf_epoch_<tag>.pth).")] = "f",
) -> None:
    """Convert the released checkpoints (loaded with weights_only=True) into our safetensors layout."""
    from model.weights import OfficialCheckpointError
    from model.weights import import_official as run
    from worker.errors import InvalidParameters

    if not src.is_dir():
        raise InvalidParameters("no_such_directory", f"{src} is not a directory")
    try:
        loaded = run(src, out, rf_exp=rf_exp, rf_epoch=rf_epoch)
    except OfficialCheckpointError as exc:
        raise InvalidParameters("bad_checkpoint", str(exc)) from None
    typer.echo(f"wrote {out} (preset {loaded.cfg.name}, T={loaded.cfg.T})")


# ---------------------------------------------------------------------- worker / serve / openapi
def _register_service_commands() -> None:
    from worker.cli_service import openapi, serve, worker

    app.command("worker")(user_errors(worker))
    app.command("serve")(user_errors(serve))
    app.command("openapi")(user_errors(openapi))


_register_service_commands()


def _fmt(v: Any) -> str:
    return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
