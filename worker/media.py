"""What a job's "video" input is: a video (worker/video/) or a still image (worker/image.py).

Both the pipeline and the upload validation ask :func:`probe_media`, so a file is read the same way
before it is queued and when the job runs. The kind is sniffed from the bytes, never the name.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal

from worker.errors import UnsupportedMediaType
from worker.image import ImageInfo, image_format, probe_image
from worker.video import VideoInfo, VideoLimits, probe_video

MediaKind = Literal["video", "image"]


@dataclass(frozen=True)
class MediaInfo:
    """A probed input: its kind and the reader's description."""

    kind: MediaKind
    video: VideoInfo | None = None
    image: ImageInfo | None = None

    @property
    def container(self) -> str:
        """The sniffed format: "mov", "matroska", "gif", "png", "jpeg", "webp" or "avif"."""
        return self.video.container if self.video is not None else self.image.format  # type: ignore[union-attr]


def media_kind(path: str | os.PathLike[str]) -> MediaKind:
    """"image" for a PNG, JPEG, WebP or AVIF file, else "video" (whose reader refuses what it cannot read)."""
    return "image" if image_format(path) is not None else "video"


def probe_media(path: str | os.PathLike[str], limits: VideoLimits | None = None) -> MediaInfo:
    """Check the input against ``limits`` and describe it; typed errors as :func:`probe_video` /
    :func:`worker.image.probe_image`, with ``unrecognized_format`` naming both families."""
    if media_kind(path) == "image":
        return MediaInfo("image", image=probe_image(path, limits))
    try:
        return MediaInfo("video", video=probe_video(path, limits))
    except UnsupportedMediaType as exc:
        if exc.reason != "unrecognized_format":
            raise
        raise UnsupportedMediaType(
            "unrecognized_format",
            "neither a video (MP4/MOV, WebM/Matroska, GIF) nor an image (PNG, JPEG, WebP, AVIF)",
        ) from None
