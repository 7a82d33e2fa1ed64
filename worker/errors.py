"""Typed errors for user input, each with a stable ``code`` (DESIGN.md §6) and a finer ``reason``.

The service maps ``code`` to an HTTP status and a problem+json body; the CLI prints
``error[code/reason]: message`` and exits non-zero. Codes and reasons are part of the public
contract (docs/errors.md lists them): never rename one.
"""

from __future__ import annotations

from typing import Any

#: code -> HTTP status used by the service.
HTTP_STATUS: dict[str, int] = {
    "invalid_mesh": 422,
    "mesh_too_large": 413,
    "invalid_video": 422,
    "video_too_long": 413,
    "no_foreground": 422,
    "unsupported_media_type": 415,
    "payload_too_large": 413,
    "invalid_parameters": 422,
    "queue_unavailable": 503,
    "job_not_found": 404,
    "job_not_finished": 409,
}


class RDMeshError(Exception):
    """An error caused by the user's input; safe to show to the user."""

    code: str = "invalid_parameters"

    def __init__(self, reason: str, message: str, **details: Any) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message
        self.details = details

    @property
    def http_status(self) -> int:
        return HTTP_STATUS.get(self.code, 422)

    def to_dict(self) -> dict[str, Any]:
        return {"code": self.code, "reason": self.reason, "message": self.message, **self.details}

    def __str__(self) -> str:
        return f"{self.code}/{self.reason}: {self.message}"


class InvalidMesh(RDMeshError):
    """The mesh file cannot be read or violates the glTF rules we accept."""

    code = "invalid_mesh"


class MeshTooLarge(RDMeshError):
    """The mesh is valid but beyond a configured size limit."""

    code = "mesh_too_large"


class UnsupportedMediaType(RDMeshError):
    """The bytes are not a format we accept (sniffed by content, not by name)."""

    code = "unsupported_media_type"


class InvalidVideo(RDMeshError):
    """The video cannot be decoded or has no usable video stream."""

    code = "invalid_video"


class VideoTooLong(RDMeshError):
    """The video is beyond a configured duration, frame-count or pixel limit."""

    code = "video_too_long"


class NoForeground(RDMeshError):
    """Segmentation found no usable subject: missing, tiny, or filling the frame."""

    code = "no_foreground"


class InvalidParameters(RDMeshError):
    """Job parameters out of range or inconsistent."""

    code = "invalid_parameters"
