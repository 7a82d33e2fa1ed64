"""Liveness (``/healthz``: the process answers), readiness (``/readyz``: it can run jobs), metrics."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse
from pydantic import BaseModel

from service.problems import PROBLEM_MEDIA_TYPE, problem_body, problem_responses
from service.schemas import Ready

router = APIRouter(tags=["health"])


class Health(BaseModel):
    """The API answers."""

    status: str = "ok"
    version: str


@router.get("/healthz", response_model=Health)
def healthz() -> Health:
    from service import __version__

    return Health(version=__version__)


def alive_workers(redis: Any, stale_s: float) -> list[dict[str, Any]]:
    """Workers whose last heartbeat is younger than ``stale_s``."""
    from rq import Worker

    from worker.jobs import utcnow

    out = []
    now = utcnow()
    for w in Worker.all(connection=redis):
        hb = w.last_heartbeat
        if hb is None:
            continue
        age = (now - (hb if hb.tzinfo else hb.replace(tzinfo=now.tzinfo))).total_seconds()
        if age <= stale_s:
            out.append(
                {
                    "name": w.name,
                    "queues": w.queue_names(),
                    "state": w.get_state(),
                    "heartbeat_age_s": round(age, 1),
                }
            )
    return out


@router.get("/readyz", response_model=Ready, responses=problem_responses(503))
def readyz(request: Request) -> JSONResponse:
    """Ready when Redis answers, storage is writable, a worker is alive and upload validation is up."""
    state = request.app.state
    checks: dict[str, Any] = {}
    ok = True
    try:
        t0 = time.perf_counter()
        state.redis.ping()
        checks["redis"] = {"ok": True, "latency_ms": round(1000 * (time.perf_counter() - t0), 2)}
        workers = alive_workers(state.redis, state.settings.worker_stale_s)
        checks["workers"] = {"ok": bool(workers), "alive": len(workers)}
        ok &= bool(workers)
    except Exception as exc:  # noqa: BLE001 - any Redis failure means not ready
        checks["redis"] = {"ok": False, "error": type(exc).__name__}
        ok = False
    writable = state.storage.writable()
    checks["storage"] = {"ok": writable}
    validators = state.validator.alive()
    checks["validator"] = {"ok": validators > 0, "alive": validators}
    ok &= writable and validators > 0
    if ok:
        return JSONResponse({"status": "ready", "checks": checks})
    body = problem_body(
        "queue_unavailable",
        503,
        "not_ready",
        "a dependency of the service is not ready",
        "/readyz",
        checks=checks,
    )
    return JSONResponse(
        body,
        status_code=503,
        media_type=PROBLEM_MEDIA_TYPE,
        headers={"Retry-After": str(state.settings.retry_after_s)},
    )


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    responses={
        200: {
            "content": {"text/plain": {"schema": {"type": "string"}}},
            "description": "Prometheus text exposition format 0.0.4",
        }
    },
)
def metrics(request: Request) -> PlainTextResponse:
    """Prometheus metrics: requests, job outcomes, durations per stage, queue depth, workers."""
    from service.metrics import job_metrics

    state = request.app.state
    lines = state.request_metrics.render()
    try:
        workers = len(alive_workers(state.redis, state.settings.worker_stale_s))
        lines += job_metrics(state.redis, state.settings.preset_queues(), workers)
        up = 1
    except Exception:  # noqa: BLE001 - report what this process knows
        up = 0
    lines += [
        "# HELP rdmesh_redis_up Whether Redis answered this scrape.",
        "# TYPE rdmesh_redis_up gauge",
        f"rdmesh_redis_up {up}",
    ]
    return PlainTextResponse("\n".join(lines) + "\n", media_type="text/plain; version=0.0.4")
