"""RFC 9457 ``application/problem+json`` errors with the stable codes of DESIGN.md §6.

Every non-2xx answer of the API goes through here: our own :class:`ProblemError`, the typed input
errors of ``worker.errors`` (same ``code`` and ``reason`` as the CLI prints), FastAPI's request
validation (422 ``invalid_parameters``), Starlette's HTTP errors (404, 405), Redis being unreachable
(503 ``queue_unavailable``) and anything unexpected (500 ``internal_error``, no internals shown).
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from worker.errors import HTTP_STATUS, RDMeshError

log = logging.getLogger("rdmesh.api")
PROBLEM_MEDIA_TYPE = "application/problem+json"

#: Codes of the HTTP layer beyond DESIGN.md §6 (the job error codes live in worker.jobs).
SERVICE_STATUS: dict[str, int] = {
    "bad_request": 400,
    "unauthorized": 401,
    "not_found": 404,
    "output_not_found": 404,
    "method_not_allowed": 405,
    "job_expired": 410,
    "range_not_satisfiable": 416,
    "internal_error": 500,
}
TITLES = {
    "invalid_mesh": "The mesh is invalid",
    "mesh_too_large": "The mesh is too large",
    "invalid_video": "The video is invalid",
    "video_too_long": "The video is too long or too large",
    "no_foreground": "No subject in the video",
    "unsupported_media_type": "Unsupported media type",
    "payload_too_large": "Payload too large",
    "invalid_parameters": "Invalid parameters",
    "queue_unavailable": "The queue is unavailable",
    "job_not_found": "No such job",
    "job_not_finished": "The job has not succeeded",
    "bad_request": "Bad request",
    "unauthorized": "Unauthorized",
    "not_found": "Not found",
    "output_not_found": "The job has no such output",
    "method_not_allowed": "Method not allowed",
    "job_expired": "The job's results have expired",
    "range_not_satisfiable": "Range not satisfiable",
    "internal_error": "Internal error",
}


def status_of(code: str) -> int:
    return SERVICE_STATUS.get(code) or HTTP_STATUS.get(code, 422)


class Problem(BaseModel):
    """An RFC 9457 problem document with our stable ``code`` and finer ``reason``."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="A URI naming the problem type: urn:rdmesh:error:<code>.")
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
    code: str = Field(description="Stable machine-readable code (docs/errors.md).")
    reason: str | None = Field(None, description="Finer stable reason within the code.")


class ProblemError(Exception):
    """Raise anywhere in a request to answer with a problem document."""

    def __init__(
        self,
        code: str,
        reason: str | None = None,
        detail: str | None = None,
        *,
        status: int | None = None,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ) -> None:
        super().__init__(detail or code)
        self.code = code
        self.reason = reason
        self.detail = detail
        self.status = status or status_of(code)
        self.headers = headers or {}
        self.extra = extra


def problem_body(
    code: str, status: int, reason: str | None, detail: str | None, instance: str | None, **extra: Any
) -> dict[str, Any]:
    body = {
        "type": f"urn:rdmesh:error:{code}",
        "title": TITLES.get(code, code.replace("_", " ").capitalize()),
        "status": status,
        "detail": detail,
        "instance": instance,
        "code": code,
        "reason": reason,
    }
    body.update(extra)
    return body


def problem_response(exc: ProblemError, instance: str | None = None) -> JSONResponse:
    body = problem_body(exc.code, exc.status, exc.reason, exc.detail, instance, **exc.extra)
    return JSONResponse(body, status_code=exc.status, headers=exc.headers, media_type=PROBLEM_MEDIA_TYPE)


def from_rdmesh(exc: RDMeshError) -> ProblemError:
    return ProblemError(
        exc.code, exc.reason, exc.message, **{k: v for k, v in exc.details.items() if _jsonable(v)}
    )


def _jsonable(v: Any) -> bool:
    return isinstance(v, str | int | float | bool) or v is None


def install_handlers(app: FastAPI, retry_after_s: int = 10) -> None:
    """Route every error to a problem document."""

    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(exc, request.url.path)

    @app.exception_handler(RDMeshError)
    async def _typed(request: Request, exc: RDMeshError) -> JSONResponse:
        return problem_response(from_rdmesh(exc), request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {
                "loc": [str(x) for x in e.get("loc", ())],
                "msg": str(e.get("msg", "")),
                "type": str(e.get("type", "")),
            }
            for e in exc.errors()
        ]
        first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
        detail = f"{'.'.join(first['loc'])}: {first['msg']}"
        return problem_response(
            ProblemError("invalid_parameters", "invalid_value", detail, errors=errors), request.url.path
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed", 401: "unauthorized", 400: "bad_request"}.get(
            exc.status_code, "bad_request" if exc.status_code < 500 else "internal_error"
        )
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # Starlette names only the first matching route's methods
            headers["Allow"] = ", ".join(_allowed_methods(request))
        p = ProblemError(code, None, str(exc.detail), status=exc.status_code, headers=headers)
        return problem_response(p, request.url.path)

    try:
        from redis.exceptions import ConnectionError as RedisConnectionError
        from redis.exceptions import TimeoutError as RedisTimeoutError
    except ImportError:  # pragma: no cover - redis is a service dependency
        pass
    else:

        async def _redis(request: Request, exc: Exception) -> JSONResponse:
            log.warning("redis unavailable: %s", exc)
            p = ProblemError(
                "queue_unavailable",
                "redis_unreachable",
                "the job queue cannot be reached; retry later",
                headers={"Retry-After": str(retry_after_s)},
            )
            return problem_response(p, request.url.path)

        app.add_exception_handler(RedisConnectionError, _redis)
        app.add_exception_handler(RedisTimeoutError, _redis)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(ProblemError("internal_error", None, "unexpected error"), request.url.path)


def _allowed_methods(request: Request) -> list[str]:
    """Every method some route serves at this path."""
    from starlette.routing import Match

    methods: set[str] = set()
    for route in request.app.router.routes:
        route_methods = getattr(route, "methods", None)
        if route_methods and route.matches(request.scope)[0] != Match.NONE:
            methods |= set(route_methods)
    return sorted(methods)


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries documenting problem+json bodies for these statuses."""
    desc = {
        400: "Malformed request",
        401: "Missing or wrong API key",
        404: "Not found",
        409: "Not finished",
        410: "Expired",
        413: "Payload too large",
        415: "Unsupported media type",
        416: "Range not satisfiable",
        422: "Invalid input",
        503: "Queue unavailable or full (see Retry-After)",
    }
    return {
        s: {
            "description": desc.get(s, "Error"),
            "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}},
        }
        for s in statuses
    }
