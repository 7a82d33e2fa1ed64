"""Job parameters of an animation, shared by the CLI, the pipeline and the HTTP service (no torch here)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class AnimateParams(BaseModel):
    """What a user may choose for one animation job; every field has a safe default."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: Literal["small", "official"] = Field(
        "small", description="Model preset: the bundled CPU model or the paper's."
    )
    steps: int | None = Field(None, ge=2, le=256, description="Sampler grid points; default: the preset's.")
    cfg_scale: float | None = Field(None, ge=0.0, le=20.0, description="Classifier-free guidance; default: preset's.")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="Seed of every random draw: same seed, same result.")
    start: float = Field(0.0, ge=0.0, le=3600.0, description="Start time in the video, seconds.")
    span: float | None = Field(
        None,
        gt=0.0,
        le=3600.0,
        description="Resample this many seconds into the model's T frames: one window (default: every frame).",
    )
    windows: Literal["auto", "single"] = Field(
        "auto",
        description="auto: every frame from start at the video's own rate, in chained windows of T frames when "
        "there are more than T; single: one window, the first T frames (or span resampled into T).",
    )
    overlap: int | None = Field(
        None,
        ge=1,
        le=128,
        description="Frames shared by consecutive windows, cross-faded (at most T/2; default T/4: 16 for T = 64).",
    )
    max_frames: int | None = Field(
        None, ge=1, le=3600, description="Animate at most this many video frames (default: all; not with span)."
    )
    transition: float = Field(
        1.0,
        ge=0.0,
        le=10.0,
        description="Image input (pose retargeting): seconds the animation takes from the mesh's pose to the image's.",
    )
    segmentation: Literal["auto", "alpha", "threshold", "chroma"] = Field(
        "auto", description="How the subject is separated from the background."
    )
    chroma: tuple[int, int, int] | None = Field(None, description="Background colour for segmentation=chroma (RGB).")
    view: float = Field(
        0.0, ge=-360.0, le=360.0, description="Camera yaw around the subject in degrees: 0 front, 90 its left side."
    )
    device: Literal["cpu", "cuda", "auto"] = Field("cpu", description="Where the model runs.")
    quantize: Literal["float32", "int16"] = Field("float32", description="Encoding of the morph targets.")
    preview: bool = Field(True, description="Render the preview MP4.")
    refine: Literal["off", "fast", "full"] = Field(
        "off", description="Test-time silhouette refinement of the model's output (docs/refine.md)."
    )
    refine_start: Literal["auto", "model", "static", "track"] = Field(
        "auto", description="Refine from the model's output, the static mesh, or whichever fits the video better"
        " (refine=full on one window: track); track: from the static mesh, tracked outwards in time from the frame"
        " it fits (about 2x the time of fast)."
    )

    @field_validator("chroma")
    @classmethod
    def _chroma_range(cls, v: tuple[int, int, int] | None) -> tuple[int, int, int] | None:
        if v is not None and not all(0 <= c <= 255 for c in v):
            raise ValueError("chroma components must be in 0..255")
        return v

    @model_validator(mode="after")
    def _chroma_needed(self) -> AnimateParams:
        if self.segmentation == "chroma" and self.chroma is None:
            raise ValueError("segmentation=chroma needs a chroma colour")
        if self.span is not None and self.max_frames is not None:
            raise ValueError("span resamples the video into the model's T frames: max_frames does not apply")
        return self
