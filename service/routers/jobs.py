"""``/jobs/{id}``: read, cancel, and download the results of a job."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Request
from fastapi.responses import FileResponse, JSONResponse
from starlette.concurrency import run_in_threadpool

from service.auth import caller
from service.problems import ProblemError, problem_responses
from service.schemas import TERMINAL, Job
from worker.storage import MEDIA_TYPES

router = APIRouter(tags=["jobs"])
JobId = Annotated[str, Path(pattern=r"^[A-Za-z0-9_-]{1,64}$", description="The job id from POST /animate.")]


def _job_response(resource: dict) -> JSONResponse:
    headers = {} if resource["status"] in TERMINAL else {"Retry-After": "1"}
    return JSONResponse(Job.model_validate(resource).model_dump(mode="json"), headers=headers)


@router.get(
    "/jobs/{job_id}",
    response_model=Job,
    summary="Read a job",
    responses={
        200: {
            "headers": {
                "Retry-After": {
                    "description": "Poll again after (s), while not finished",
                    "schema": {"type": "integer"},
                }
            }
        },
        **problem_responses(401, 404, 410, 422, 503),
    },
)
def get_job(request: Request, job_id: JobId, owner: Annotated[str, Depends(caller)]) -> JSONResponse:
    """Status, progress, timings, error and output links of a job."""
    return _job_response(request.app.state.jobs.resource(job_id, owner))


@router.delete(
    "/jobs/{job_id}",
    response_model=Job,
    summary="Cancel a job",
    responses=problem_responses(401, 404, 410, 422, 503),
)
def cancel_job(request: Request, job_id: JobId, owner: Annotated[str, Depends(caller)]) -> JSONResponse:
    """Queued: never starts; running: stops at its next stage boundary; finished: unchanged."""
    return _job_response(request.app.state.jobs.cancel(job_id, owner))


def check_range(header: str | None, size: int) -> None:
    """Refuse malformed (400) or unsatisfiable (416) byte ranges with a problem document."""
    if header is None:
        return
    unit, _, spec = header.partition("=")
    if unit.strip().lower() != "bytes" or not spec.strip():
        raise ProblemError("bad_request", "bad_range", "only bytes ranges are supported")
    satisfiable = False
    for part in spec.split(","):
        first, dash, last = part.strip().partition("-")
        if (
            not dash
            or not (first.isdigit() or (first == "" and last.isdigit()))
            or (last and not last.isdigit())
        ):
            raise ProblemError("bad_request", "bad_range", f"malformed range {part.strip()!r}")
        if first and last and int(last) < int(first):
            raise ProblemError("bad_request", "bad_range", f"range {part.strip()!r} ends before it starts")
        if (first and int(first) < size) or (not first and int(last) > 0 and size > 0):
            satisfiable = True
    if not satisfiable:
        raise ProblemError(
            "range_not_satisfiable",
            "out_of_range",
            f"the file has {size} bytes",
            headers={"Content-Range": f"bytes */{size}"},
        )


def _download(request: Request, job_id: str, name: str, owner: str) -> FileResponse:
    path = request.app.state.jobs.output_path(job_id, name, owner)
    check_range(request.headers.get("range"), path.stat().st_size)
    return FileResponse(path, media_type=MEDIA_TYPES[name], filename=f"{job_id}_{name}")


def _file_responses(media_type: str) -> dict:
    body = {"type": "object"} if media_type == "application/json" else {"type": "string", "format": "binary"}
    content = {media_type: {"schema": body}}
    return {
        200: {"description": "The file (Range requests answered with 206)", "content": content},
        206: {"description": "Part of the file", "content": content},
        **problem_responses(400, 401, 404, 409, 410, 416, 422, 503),
    }


@router.get(
    "/jobs/{job_id}/animation.glb",
    summary="Download the animated GLB",
    response_class=FileResponse,
    responses=_file_responses(MEDIA_TYPES["animation.glb"]),
)
async def animation(request: Request, job_id: JobId, owner: Annotated[str, Depends(caller)]) -> FileResponse:
    """The animated mesh (morph targets keyed at the video's frame times); 409 before the job succeeded."""
    return await run_in_threadpool(_download, request, job_id, "animation.glb", owner)


@router.get(
    "/jobs/{job_id}/posed.glb",
    summary="Download the posed GLB (image inputs)",
    response_class=FileResponse,
    responses=_file_responses(MEDIA_TYPES["posed.glb"]),
)
async def posed(request: Request, job_id: JobId, owner: Annotated[str, Depends(caller)]) -> FileResponse:
    """The mesh in the image's pose, static; 404 (``output_not_found``) for a job whose input was a video."""
    return await run_in_threadpool(_download, request, job_id, "posed.glb", owner)


@router.get(
    "/jobs/{job_id}/preview.mp4",
    summary="Download the preview video",
    response_class=FileResponse,
    responses=_file_responses(MEDIA_TYPES["preview.mp4"]),
)
async def preview(request: Request, job_id: JobId, owner: Annotated[str, Depends(caller)]) -> FileResponse:
    """Input frames beside the rendered result; 404 when the job ran with ``preview=false``."""
    return await run_in_threadpool(_download, request, job_id, "preview.mp4", owner)


@router.get(
    "/jobs/{job_id}/report.json",
    summary="Download the JSON report",
    response_class=FileResponse,
    responses=_file_responses(MEDIA_TYPES["report.json"]),
)
async def report(request: Request, job_id: JobId, owner: Annotated[str, Depends(caller)]) -> FileResponse:
    """Figures of the result (silhouette IoU against the video, timings, warnings)."""
    return await run_in_threadpool(_download, request, job_id, "report.json", owner)
