"""The HTTP service: FastAPI app, routes, schemas and settings. Never imports torch."""

__version__ = "0.1.0"
