"""Response schemas of the API (separate from the routes, FastAPI's "bigger applications" layout)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from worker.params import AnimateParams

JobStatus = Literal["queued", "running", "succeeded", "failed", "canceled"]
TERMINAL = ("succeeded", "failed", "canceled")


class Progress(BaseModel):
    """Where the job is: a pipeline stage and the overall fraction done."""

    stage: str = Field(description="queued, a pipeline stage (load_mesh … report), or done.")
    fraction: float = Field(ge=0.0, le=1.0)
    window: int | None = Field(None, ge=1, description="The window running (1-based), once the job has started.")
    windows: int | None = Field(None, ge=1, description="Windows of the job (chained windows of a long video).")
    updated_at: str | None = None


class JobError(BaseModel):
    """Why a job failed or was canceled (the same codes as problem documents)."""

    code: str = Field(
        description="invalid_mesh, invalid_video, no_foreground, timeout, worker_lost, canceled, …"
    )
    reason: str | None = None
    message: str | None = None


class Outputs(BaseModel):
    """Where the results are (present once the job succeeded)."""

    animation: str = Field(description="URL of the animated GLB.")
    posed: str | None = Field(None, description="URL of the static posed GLB (image inputs; else null).")
    preview: str | None = Field(None, description="URL of the preview MP4 (null when not rendered).")
    report: str = Field(description="URL of the JSON report.")


class InputFile(BaseModel):
    model_config = ConfigDict(extra="allow")

    bytes: int
    sha256: str
    format: str


class Inputs(BaseModel):
    """What was uploaded, as validated."""

    mesh: InputFile
    video: InputFile


class Metrics(BaseModel):
    """Timings of the job (seconds)."""

    model_config = ConfigDict(extra="allow")

    attempts: int = 0
    queue_time_s: float | None = None
    run_time_s: float | None = None
    compute_s: float | None = None
    job_overhead_s: float | None = None
    stages_s: dict[str, float] = Field(default_factory=dict)


class Links(BaseModel):
    get: str
    cancel: str


class Job(BaseModel):
    """An animation job (Replicate-shaped)."""

    id: str
    status: JobStatus
    progress: Progress
    queue_position: int | None = Field(None, description="0-based position while queued.")
    created_at: str
    started_at: str | None = None
    completed_at: str | None = None
    expires_at: str | None = Field(None, description="When the results (and this record) go away.")
    params: AnimateParams
    inputs: Inputs
    error: JobError | None = None
    outputs: Outputs | None = None
    metrics: Metrics
    urls: Links


class Ready(BaseModel):
    """Readiness: every dependency the API needs to accept and run jobs."""

    status: Literal["ready"]
    checks: dict[str, Any]


def _form_field(spec: dict[str, Any]) -> dict[str, Any]:
    """One AnimateParams field as a multipart text part (its JSON type; optional values may be omitted)."""
    options = [s for s in spec.get("anyOf", [spec]) if s.get("type") != "null"]
    base = {k: v for k, v in (options[0] if options else {"type": "string"}).items() if k != "title"}
    if base.get("type") == "array":  # chroma: "R,G,B"
        base = {"type": "string", "pattern": r"^\d{1,3},\d{1,3},\d{1,3}$"}
    base["description"] = spec.get("description", "")
    if spec.get("default") is not None:
        base["default"] = spec["default"]
    return base


def multipart_request_body() -> dict[str, Any]:
    """The OpenAPI request body of ``POST /animate`` (the route streams the body itself)."""
    fields = AnimateParams.model_json_schema()["properties"]
    text_fields = {name: _form_field(spec) for name, spec in fields.items()}
    return {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["mesh", "video"],
                    "properties": {
                        "mesh": {
                            "type": "string",
                            "format": "binary",
                            "description": "The static mesh: GLB, or glTF with embedded buffers.",
                        },
                        "video": {
                            "type": "string",
                            "format": "binary",
                            "description": "The motion: MP4/MOV, WebM/MKV or GIF; or a still image (PNG, "
                            "JPEG, WebP, AVIF) to pose the mesh like (sniffed, not by name).",
                        },
                        "params": {
                            "type": "string",
                            "description": "AnimateParams as a JSON object (alternative to the fields).",
                        },
                        **text_fields,
                    },
                    "additionalProperties": False,
                }
            }
        },
    }
