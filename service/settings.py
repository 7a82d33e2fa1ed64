"""Service settings, read from environment variables prefixed ``RDMESH_`` (pydantic-settings)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Everything the API process can be configured with."""

    model_config = SettingsConfigDict(env_prefix="RDMESH_", env_file=None)

    storage_root: Path = Path("./data/storage")
    redis_url: str = "redis://127.0.0.1:6379/0"


@lru_cache
def get_settings() -> Settings:
    return Settings()
