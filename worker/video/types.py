"""The data types of video decoding and segmentation: limits, probe results, frames, masks."""

from __future__ import annotations

from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np


@dataclass(frozen=True)
class VideoLimits:
    """Limits applied to every video; a video beyond one is refused with ``video_too_long``."""

    max_duration_s: float = 60.0
    max_frames: int = 3600
    max_pixels: int = 4096 * 4096  # width * height
    max_side: int = 8192


@dataclass(frozen=True)
class VideoInfo:
    """What :func:`probe_video` learnt about a video."""

    container: str  # sniffed family: "mov" (MP4/MOV), "matroska" (MKV/WebM) or "gif"
    format_name: str  # FFmpeg's demuxer name, e.g. "mov,mp4,m4a,3gp,3g2,mj2"
    codec: str  # FFmpeg codec name, e.g. "h264", "vp9", "gif"
    decoder: str  # decoder actually used ("libvpx-vp9" for VP9 with alpha)
    width: int  # as displayed, of the first decoded frame when it was decoded, else of the header (as coded)
    height: int
    fps: float  # average frame rate; 0.0 when unknown
    duration_s: float | None  # stream duration, else container duration; None when unknown
    frame_count: int | None  # container's count, else round(duration * fps); an estimate
    has_alpha: bool  # decoded pixels carry alpha (may still be fully opaque)
    pix_fmt: str  # decoded pixel format, e.g. "yuv420p", "yuva420p", "bgra"
    time_base: Fraction  # of the stream's timestamps
    # display orientation applied to the decoded pixels (worker/video/orientation.py; known once the first
    # frame is decoded): counter-clockwise degrees (0, 90, 180, 270), then a horizontal mirror
    rotation: int = 0
    mirrored: bool = False


@dataclass
class VideoFrames:
    """Decoded frames, in presentation order.

    ``times`` are the chosen frames' own timestamps (pts × time_base, seconds from the stream
    start), also when resampling a span; ``target_times`` then holds the uniform target times.
    """

    rgb: np.ndarray  # uint8 [T, H, W, 3], sRGB as decoded
    alpha: np.ndarray | None  # float32 [T, H, W] in [0, 1]; None without alpha or all opaque
    times: np.ndarray  # float64 [T], seconds
    indices: np.ndarray  # int64 [T], presentation index of each frame in the stream (0 = first)
    fps: float  # the stream's average rate, else estimated from the decoded times
    requested: int  # num_frames asked for
    short: bool  # fewer than ``requested`` frames are returned (the video ended)
    target_times: np.ndarray | None = None  # float64 [requested] when resampling a span
    scale: float = 1.0  # output size / decoded size (< 1 when downscaled by ``max_output_side``)
    info: VideoInfo | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return int(self.rgb.shape[0])

    @classmethod
    def from_arrays(cls, rgb: np.ndarray, alpha: np.ndarray | None = None, fps: float = 30.0) -> VideoFrames:
        """Wrap in-memory frames (uint8 [T,H,W,3], optional float alpha [T,H,W]) for :func:`segment`."""
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"rgb must be [T,H,W,3], got {rgb.shape}")
        if alpha is not None:
            alpha = np.asarray(alpha, dtype=np.float32)
            if alpha.shape != rgb.shape[:3]:
                raise ValueError(f"alpha must be {rgb.shape[:3]}, got {alpha.shape}")
        T = rgb.shape[0]
        return cls(
            rgb=rgb,
            alpha=alpha,
            times=np.arange(T, dtype=np.float64) / fps,
            indices=np.arange(T, dtype=np.int64),
            fps=fps,
            requested=T,
            short=False,
        )


@dataclass
class Segmentation:
    """Float silhouettes and figures describing how trustworthy they are."""

    masks: np.ndarray  # float32 [T, H, W] in [0, 1], 1 = subject
    method: str  # "alpha" | "threshold" | "chroma" | "uniform_background" | "background_subtraction"
    area: np.ndarray  # float64 [T], mean of each mask (fraction of the frame)
    edge_contact: float  # fraction of frames whose mask (>= 0.5) touches the image border
    temporal_iou: float  # mean IoU of consecutive binarised masks (1.0 for a single frame)
    background_rgb: tuple[int, int, int] | None = None  # key colour (chroma, uniform_background)
    warnings: list[str] = field(default_factory=list)
