"""The FastAPI application factory (FastAPI's "bigger applications" layout: one router per resource).

``create_app()`` only wires things; the lifespan connects to Redis, starts the upload-validation
children and one background thread that reaps jobs of dead workers and sweeps expired results.
Importing this module starts nothing and imports no torch.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from service import __version__
from service.limits import BodyLimitMiddleware
from service.metrics import RequestMetrics, RequestMetricsMiddleware
from service.problems import Problem, install_handlers
from service.routers import animate, health, jobs
from service.settings import Settings, get_settings

log = logging.getLogger("rdmesh.api")
STATIC = Path(__file__).resolve().parent / "static"


class Housekeeper:
    """Background duties of an API process: reap jobs of dead workers, sweep expired results."""

    def __init__(self, settings: Settings, redis: Any, storage: Any) -> None:
        self.settings = settings
        self.redis = redis
        self.storage = storage
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="rdmesh-housekeeper", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=10)

    def _run(self) -> None:
        import time

        from worker.jobs import reap_abandoned

        next_sweep = 0.0
        while not self.stop.is_set():
            if self.settings.run_reaper:
                try:
                    reap_abandoned(self.redis, self.settings.preset_queues(), self.settings.reaper_grace_s)
                except Exception as exc:  # noqa: BLE001 - Redis down: try again next round
                    log.debug("reaper: %s", exc)
            if time.monotonic() >= next_sweep:
                try:
                    rep = self.storage.sweep()
                    if rep.expired_jobs or rep.removed_tombstones or rep.removed_uploads:
                        log.info("sweep: %s", rep)
                except Exception as exc:  # noqa: BLE001
                    log.warning("sweep failed: %s", exc)
                next_sweep = time.monotonic() + self.settings.sweep_interval_s
            self.stop.wait(self.settings.reaper_interval_s)


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    from redis import Redis

    from service.jobstore import JobService
    from service.validator import ValidatorPool
    from worker.jobs import QueueSettings, WorkerSettings, configure_worker

    settings: Settings = app.state.settings
    # Failure callbacks of reaped jobs run in this process: give them this process's settings.
    configure_worker(WorkerSettings(**settings.model_dump(include=set(QueueSettings.model_fields))))
    redis = Redis.from_url(
        settings.redis_url, socket_connect_timeout=2, socket_timeout=10, health_check_interval=15
    )
    storage = settings.storage()
    app.state.redis = redis
    app.state.storage = storage
    app.state.jobs = JobService(settings, redis, storage)
    app.state.validator = ValidatorPool(
        settings.validation_workers,
        timeout_s=settings.validation_timeout_s,
        startup_s=settings.validation_startup_s,
    )
    app.state.validator.start()
    keeper = Housekeeper(settings, redis, storage)
    keeper.start()
    try:
        yield
    finally:
        keeper.close()
        app.state.validator.close()
        redis.close()


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the API app (nothing is started until its lifespan runs)."""
    settings = settings or get_settings()
    app = FastAPI(
        title="R-DMesh animation service",
        version=__version__,
        description="Animate a static 3D mesh (GLB) to follow a monocular video. Jobs are queued and polled. "
        "Every error is application/problem+json with a stable `code` (docs/errors.md).",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.request_metrics = RequestMetrics()
    install_handlers(app, settings.retry_after_s)
    app.include_router(animate.router)
    app.include_router(jobs.router)
    app.include_router(health.router)
    _mount_page(app)

    upload_cap = settings.max_upload_bytes

    def cap_for(method: str, path: str) -> int:
        return upload_cap if method == "POST" and path == "/animate" else settings.max_body_bytes

    app.add_middleware(BodyLimitMiddleware, cap_for=cap_for)
    if settings.cors_origin_list:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origin_list,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Content-Type", "Idempotency-Key", "X-API-Key", "Range"],
            expose_headers=["Location", "Retry-After", "Idempotency-Replayed", "Content-Range"],
        )
    app.add_middleware(RequestMetricsMiddleware, metrics=app.state.request_metrics)
    _document_problems(app)
    return app


def _mount_page(app: FastAPI) -> None:
    """The try-it page at ``/`` and its files (with the vendored three.js) under ``/static``."""

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")


def _document_problems(app: FastAPI) -> None:
    """Add the Problem schema to components and drop FastAPI's default (non-problem) 422 schemas."""
    original = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        schema = original()
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        comps["Problem"] = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
        for name in ("HTTPValidationError", "ValidationError"):
            comps.pop(name, None)
        # API keys are optional (only when the server is configured with some): anonymous is allowed too.
        for path in schema.get("paths", {}).values():
            for op in path.values():
                if isinstance(op, dict) and op.get("security") and {} not in op["security"]:
                    op["security"] = [*op["security"], {}]
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


app = create_app()
