"""Liveness of the API process."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel

router = APIRouter(tags=["health"])


class Health(BaseModel):
    """The API answers."""

    status: str = "ok"
    version: str


@router.get("/healthz", response_model=Health)
def healthz() -> Health:
    from service import __version__

    return Health(version=__version__)
