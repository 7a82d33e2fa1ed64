"""``rdmesh worker``, ``rdmesh serve`` and ``rdmesh openapi``: the service's commands.

Plain functions, registered on the ``rdmesh`` typer app by ``worker/cli.py``. Every setting also comes
from an ``RDMESH_*`` environment variable (see ``worker.jobs.QueueSettings``); an option given on the
command line wins.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Annotated, Any

import typer


def _overrides(**kwargs: Any) -> dict[str, Any]:
    return {k: v for k, v in kwargs.items() if v is not None}


def worker(
    redis_url: Annotated[str | None, typer.Option(help="Redis URL (env RDMESH_REDIS_URL).")] = None,
    storage_root: Annotated[
        Path | None, typer.Option(help="Shared storage directory (env RDMESH_STORAGE_ROOT).")
    ] = None,
    preset: Annotated[str | None, typer.Option(help="Model preset whose queue this worker serves.")] = None,
    device: Annotated[str | None, typer.Option(help="cpu, cuda or auto.")] = None,
    weights: Annotated[Path | None, typer.Option(help="Model weights (default: the bundled file).")] = None,
    burst: Annotated[bool, typer.Option(help="Exit when the queue is empty.")] = False,
    max_jobs: Annotated[int | None, typer.Option(help="Exit after this many jobs (recycling).")] = None,
    name: Annotated[str | None, typer.Option(help="Worker name (default: random).")] = None,
    log_level: Annotated[str, typer.Option(help="Logging level.")] = "INFO",
) -> None:
    """Run an RQ worker: load the model once, then animate queued jobs until SIGTERM (finishes its job)."""
    from pydantic import ValidationError

    from worker.errors import InvalidParameters
    from worker.jobs import WorkerSettings
    from worker.rqworker import run_worker

    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        settings = WorkerSettings(
            **_overrides(
                redis_url=redis_url, storage_root=storage_root, preset=preset, device=device, weights=weights
            )
        )
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first.get("loc", ())) or "settings"
        raise InvalidParameters("invalid_value", f"{where}: {first.get('msg')}") from None
    code = run_worker(settings, burst=burst, max_jobs=max_jobs, name=name, logging_level=log_level.upper())
    raise typer.Exit(code)


def serve(
    host: Annotated[str, typer.Option(help="Address the API listens on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port the API listens on.")] = 8000,
    workers: Annotated[int, typer.Option(help="Number of worker processes.")] = 1,
    redis_url: Annotated[
        str | None, typer.Option(envvar="REDIS_URL", help="Use this Redis instead of starting a private one.")
    ] = None,
    storage_root: Annotated[Path, typer.Option(help="Where jobs and results are kept.")] = Path(
        "data/storage"
    ),
    weights: Annotated[Path | None, typer.Option(help="Model weights (default: the bundled file).")] = None,
) -> None:
    """API + worker(s) + Redis on one machine; Ctrl-C stops everything."""
    from worker.serve import ServeConfig, run_serve

    logging.basicConfig(level="INFO", format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = ServeConfig(
        host=host, port=port, workers=workers, redis_url=redis_url, storage_root=storage_root, weights=weights
    )
    raise typer.Exit(run_serve(cfg))


def openapi() -> None:
    """Print the HTTP API's OpenAPI schema as YAML (``rdmesh openapi > openapi.yaml``)."""
    from service.openapi import openapi_yaml

    sys.stdout.write(openapi_yaml())
