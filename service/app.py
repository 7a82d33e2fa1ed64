"""The FastAPI application factory (FastAPI's "bigger applications" layout: one router per resource)."""

from __future__ import annotations

from fastapi import FastAPI

from service import __version__
from service.routers import health


def create_app() -> FastAPI:
    """Build the API app; routers are added per resource as the service grows."""
    app = FastAPI(
        title="R-DMesh animation service",
        version=__version__,
        description="Animate a static 3D mesh (GLB) to follow a monocular video. Jobs are queued and polled.",
    )
    app.include_router(health.router)
    return app


app = create_app()
