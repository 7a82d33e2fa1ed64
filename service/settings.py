"""Service settings, read from environment variables prefixed ``RDMESH_`` (pydantic-settings).

The queue, storage, timeout and retention settings are shared with the workers
(:class:`worker.jobs.QueueSettings`); this adds what only the HTTP API uses.
"""

from __future__ import annotations

from functools import lru_cache

from worker.jobs import QueueSettings
from worker.validation import UploadLimits


class Settings(QueueSettings):
    """Everything the API process can be configured with."""

    # uploads
    max_mesh_bytes: int = 64 << 20
    max_video_bytes: int = 512 << 20
    max_body_bytes: int = 1 << 20  # every route except POST /animate
    max_field_bytes: int = 64 << 10  # a text field (params JSON)
    max_vertices: int = 1_000_000
    max_video_duration_s: float = 60.0
    max_video_frames: int = 3600
    max_video_pixels: int = 3840 * 2160
    max_video_side: int = 4096
    # admission
    max_queue_depth: int = 100
    retry_after_s: int = 10
    idempotency_wait_s: float = 10.0
    # validation children (torch and FFmpeg stay out of the API process)
    validation_workers: int = 1
    validation_timeout_s: float = 30.0
    validation_startup_s: float = 180.0
    # access
    api_keys: str = ""  # comma-separated; empty = no key needed
    cors_origins: str = ""  # comma-separated origins; empty = no CORS
    # background duties of the API process
    sweep_interval_s: float = 300.0
    run_reaper: bool = True
    worker_stale_s: float = 180.0  # a worker without heartbeat for this long is not counted by /readyz

    @property
    def max_upload_bytes(self) -> int:
        """The whole multipart body of POST /animate: both files, the text fields, and framing."""
        return self.max_mesh_bytes + self.max_video_bytes + 4 * self.max_field_bytes + (64 << 10)

    @property
    def api_key_list(self) -> list[str]:
        return [k.strip() for k in self.api_keys.split(",") if k.strip()]

    @property
    def cors_origin_list(self) -> list[str]:
        return [o.strip() for o in self.cors_origins.split(",") if o.strip()]

    def upload_limits(self) -> UploadLimits:
        return UploadLimits(
            max_vertices=self.max_vertices,
            max_mesh_bytes=self.max_mesh_bytes,
            max_video_duration_s=self.max_video_duration_s,
            max_video_frames=self.max_video_frames,
            max_video_pixels=self.max_video_pixels,
            max_video_side=self.max_video_side,
        )

    def preset_queues(self) -> list[str]:
        return [self.queue_name(p) for p in ("small", "official")]


@lru_cache
def get_settings() -> Settings:
    return Settings()
