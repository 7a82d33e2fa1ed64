"""Fixtures of the browser tests: the service tests' model weights (same bundle, same fallback)."""

from tests.service.conftest import model_weights  # noqa: F401 - re-exported fixture
