"""``POST /animate``: stream the upload, sniff and validate it, queue the job, answer 202."""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Request
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from service.auth import caller
from service.problems import ProblemError, problem_responses
from service.schemas import Job, multipart_request_body
from service.uploads import ReceivedForm, read_form
from worker.gltf import sniff_gltf
from worker.params import AnimateParams

router = APIRouter(tags=["jobs"])
VIDEO_EXT = {"mov": "mp4", "matroska": "mkv", "gif": "gif", "png": "png", "jpeg": "jpg", "webp": "webp", "avif": "avif"}


def parse_params(fields: dict[str, str]) -> AnimateParams:
    """``params`` (a JSON object) and/or one form field per parameter → :class:`AnimateParams` (or 422)."""
    data: dict[str, Any] = {}
    fields = dict(fields)
    if "params" in fields:
        try:
            obj = json.loads(fields.pop("params") or "{}")
        except json.JSONDecodeError as exc:
            raise ProblemError(
                "invalid_parameters", "bad_params_json", f"params is not JSON: {exc.msg}"
            ) from None
        if not isinstance(obj, dict):
            raise ProblemError("invalid_parameters", "bad_params_json", "params must be a JSON object")
        data.update(obj)
    for name, value in fields.items():
        if name not in AnimateParams.model_fields:
            raise ProblemError("invalid_parameters", "unknown_field", f"unknown form field {name!r}")
        if name in data:
            raise ProblemError(
                "invalid_parameters", "duplicate_field", f"{name!r} given in params and as a field"
            )
        text = value.strip()
        if text == "":
            continue
        data[name] = None if text == "null" else _coerce(name, text)
    try:
        return AnimateParams(**data)
    except (ValidationError, TypeError) as exc:
        errors = exc.errors() if isinstance(exc, ValidationError) else [{"loc": (), "msg": str(exc)}]
        first = errors[0]
        where = ".".join(str(x) for x in first.get("loc", ())) or "params"
        raise ProblemError(
            "invalid_parameters",
            "invalid_value",
            f"{where}: {first.get('msg')}",
            errors=[{"loc": [str(x) for x in e.get("loc", ())], "msg": str(e.get("msg"))} for e in errors],
        ) from None


def _coerce(name: str, text: str) -> Any:
    if name == "chroma":
        if text.startswith("["):
            try:
                return json.loads(text)
            except json.JSONDecodeError:
                return text
        parts = text.split(",")
        try:
            return [int(p) for p in parts]
        except ValueError:
            return text
    return text


def _sniff_mesh(form: ReceivedForm) -> str:
    f = form.files["mesh"]
    if f.bytes == 0:
        raise ProblemError("unsupported_media_type", "empty_file", "the mesh file has no bytes")
    kind = sniff_gltf(f.head)
    if kind is None:
        raise ProblemError(
            "unsupported_media_type",
            "not_gltf",
            "the mesh is neither a GLB (magic glTF) nor a glTF JSON document",
        )
    return kind


@router.post(
    "/animate",
    status_code=202,
    response_model=Job,
    summary="Submit an animation job",
    openapi_extra={"requestBody": multipart_request_body()},
    responses={
        202: {
            "description": "Accepted: the job resource",
            "headers": {"Location": {"description": "URL of the job", "schema": {"type": "string"}}},
        },
        **problem_responses(400, 401, 413, 415, 422, 503),
    },
)
async def animate(
    request: Request,
    owner: Annotated[str, Depends(caller)],
    idempotency_key: Annotated[
        str | None,
        Header(
            alias="Idempotency-Key",
            min_length=1,
            max_length=200,
            description="Same key and same request: the same job; same key, other request: 422.",
        ),
    ] = None,
) -> JSONResponse:
    """Upload a mesh (``mesh``) and a video (``video``) with optional parameters; the job is queued.

    ``video`` may also be a still image (PNG, JPEG, WebP, AVIF): pose retargeting, whose results add
    ``posed.glb``. A video longer than the model's window is animated in chained windows
    (``inputs.video.windows`` says how many; ``progress.window`` which one runs).

    Parameters come as a ``params`` JSON object and/or one form field per parameter. The upload is
    refused before anything is queued when it is too big (413), not a format we read (415) or
    invalid (422); 503 with ``Retry-After`` when the queue is full or unreachable.
    """
    state = request.app.state
    settings = state.settings
    await run_in_threadpool(state.jobs.check_capacity)
    upload_dir = state.storage.new_upload_dir()
    try:
        form = await read_form(
            request,
            upload_dir,
            caps={"mesh": settings.max_mesh_bytes, "video": settings.max_video_bytes},
            max_field_bytes=settings.max_field_bytes,
            max_total_bytes=settings.max_upload_bytes,
        )
        params = parse_params(form.fields)
        mesh_kind = _sniff_mesh(form)
        mesh_path = form.files["mesh"].path.rename(upload_dir / f"mesh.{mesh_kind}")
        video_tmp = form.files["video"].path
        info = await run_in_threadpool(
            state.validator.validate,
            mesh_path,
            video_tmp,
            params.model_dump(mode="json"),
            settings.upload_limits(),
        )
        video_tmp.rename(upload_dir / f"video.{VIDEO_EXT.get(info['video']['container'], 'bin')}")
        inputs = {
            "mesh": {"bytes": form.files["mesh"].bytes, "sha256": form.files["mesh"].sha256, **info["mesh"]},
            "video": {
                "bytes": form.files["video"].bytes,
                "sha256": form.files["video"].sha256,
                "format": info["video"]["container"],
                **info["video"],
            },
        }
        resource, replayed = await run_in_threadpool(
            state.jobs.submit, upload_dir, form, params, inputs, idempotency_key=idempotency_key, owner=owner
        )
    finally:
        if upload_dir.exists():
            state.storage.discard_upload(upload_dir)
    headers = {"Location": resource["urls"]["get"]}
    if replayed:
        headers["Idempotency-Replayed"] = "true"
    return JSONResponse(
        Job.model_validate(resource).model_dump(mode="json"), status_code=202, headers=headers
    )
