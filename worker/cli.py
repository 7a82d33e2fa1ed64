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

from worker.errors import RDMeshError

app = typer.Typer(
    name="rdmesh",
    help="R-DMesh: animate a static 3D mesh to follow a video.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)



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


def _existing_file(path: Path) -> Path:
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

    m = load_mesh(_existing_file(mesh), max_vertices=max_vertices)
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
