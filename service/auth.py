"""Optional API keys: when ``RDMESH_API_KEYS`` is set, every job route needs ``X-API-Key``.

Keys are compared in constant time; a caller only sees its own jobs (the job's manifest records a
hash of the key that created it). Health, readiness and metrics stay open for probes.
"""

from __future__ import annotations

import hmac

from fastapi import Request, Security
from fastapi.security import APIKeyHeader

from service.jobstore import owner_of
from service.problems import ProblemError

api_key_header = APIKeyHeader(
    name="X-API-Key", auto_error=False, description="Needed when the server has API keys."
)


def caller(request: Request, key: str | None = Security(api_key_header)) -> str:
    """The owner id of the caller ("" when the server has no keys); 401 on a missing or wrong key."""
    keys: list[str] = request.app.state.settings.api_key_list
    if not keys:
        return ""
    if key is None or not any(hmac.compare_digest(key.encode(), k.encode()) for k in keys):
        raise ProblemError(
            "unauthorized",
            "api_key",
            "a valid X-API-Key header is required",
            headers={"WWW-Authenticate": "APIKey"},
        )
    return owner_of(key)
