"""Still images (PNG, JPEG, WebP, AVIF) as the "video" of a job: pose retargeting (issue 11).

The file is sniffed from its first bytes (never its name): PNG (``89 50 4E 47 0D 0A 1A 0A``), JPEG
(``FF D8 FF``), WebP (``RIFF....WEBP``) or AVIF (an ISO-BMFF ``ftyp`` box with the ``avif`` / ``avis``
brand). Pillow opens it restricted to that one format (AVIF through its own plugin, Pillow >= 11.3); the frame
size in the header is checked against the :class:`worker.video.VideoLimits` before any pixel is
decoded; a JPEG's EXIF orientation is applied (phone photos); an animated PNG or WebP gives its
first frame (with a warning). The result is a one-frame :class:`worker.video.VideoFrames` (alpha
kept when the image has a non-opaque one), so segmentation is exactly that of video frames.

Error reasons (beyond those of the video limits, see docs/errors.md):

- ``invalid_video/corrupt_image``: the image cannot be decoded (broken or truncated data);
- ``no_foreground/cluttered_background``: ``segmentation=auto`` on an image without alpha and
  without a uniform border: a single frame has no motion to subtract a background with.
"""

from __future__ import annotations

import os
import warnings as _warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np

from worker.errors import InvalidVideo, NoForeground
from worker.video import Segmentation, VideoFrames, VideoLimits, segment
from worker.video.container import check_dims, ftyp_brands
from worker.video.segment import uniform_background

ImageFormat = Literal["png", "jpeg", "webp", "avif"]
_PIL_FORMAT = {"png": "PNG", "jpeg": "JPEG", "webp": "WEBP", "avif": "AVIF"}
#: ISO-BMFF brands of an AVIF image (a still, or an image sequence whose first frame is used)
_AVIF_BRANDS = {b"avif", b"avis"}
#: Frame rate given to the one-frame clip (only its time 0 matters).
IMAGE_FPS = 30.0


def sniff_image(head: bytes) -> ImageFormat | None:
    """The still-image format of a file from its first bytes (>= 12; an AVIF's compatible brands are looked
    for in the first 64), or None."""
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if head[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if len(head) >= 12 and head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "webp"
    if len(head) >= 16 and any(b in _AVIF_BRANDS for b in ftyp_brands(head)):
        return "avif"
    return None


def image_format(path: str | os.PathLike[str]) -> ImageFormat | None:
    """:func:`sniff_image` of the file at ``path``."""
    with open(path, "rb") as f:
        return sniff_image(f.read(64))


@dataclass(frozen=True)
class ImageInfo:
    """What :func:`probe_image` learnt about an image."""

    format: ImageFormat
    width: int  # after the EXIF orientation
    height: int
    mode: str  # Pillow's mode, e.g. "RGB", "RGBA", "P", "LA"
    has_alpha: bool
    frames: int  # > 1 for an animated PNG/WebP (only the first is used)


def _open(path: str | os.PathLike[str], limits: VideoLimits):  # noqa: ANN202 - PIL.Image.Image
    from PIL import Image, UnidentifiedImageError

    fmt = image_format(path)
    if fmt is None:
        raise InvalidVideo("corrupt_image", "not a PNG, JPEG, WebP or AVIF image")
    try:
        with _warnings.catch_warnings():
            _warnings.simplefilter("error", Image.DecompressionBombWarning)
            im = Image.open(path, formats=[_PIL_FORMAT[fmt]])
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise InvalidVideo("corrupt_image", f"the image cannot be read: {exc}") from None
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise InvalidVideo("corrupt_image", "the image claims an implausible size") from None
    w, h = im.size
    if w <= 0 or h <= 0:
        im.close()
        raise InvalidVideo("bad_dimensions", "the image has no pixels")
    try:
        check_dims(w, h, limits, "the image")
    except Exception:
        im.close()
        raise
    return fmt, im


def _oriented_size(im) -> tuple[int, int]:  # noqa: ANN001 - PIL.Image.Image
    w, h = im.size
    try:
        orientation = im.getexif().get(0x0112, 1)
    except Exception:  # noqa: BLE001 - a broken EXIF block does not make the pixels unusable
        orientation = 1
    return (h, w) if orientation in (5, 6, 7, 8) else (w, h)


def probe_image(path: str | os.PathLike[str], limits: VideoLimits | None = None) -> ImageInfo:
    """Check an image's header against ``limits`` and describe it (no pixel is decoded)."""
    limits = limits or VideoLimits()
    fmt, im = _open(path, limits)
    with im:
        w, h = _oriented_size(im)
        mode = im.mode
        alpha = mode in ("RGBA", "LA", "PA", "La", "RGBa") or (mode == "P" and "transparency" in im.info)
        return ImageInfo(fmt, w, h, mode, alpha, int(getattr(im, "n_frames", 1)))


def read_image(
    path: str | os.PathLike[str], limits: VideoLimits | None = None, *, max_output_side: int | None = None
) -> VideoFrames:
    """Decode an image into a one-frame clip: rgb (1, H, W, 3) uint8, alpha (1, H, W) float32 or None.

    ``max_output_side`` downscales (area averaging, aspect kept) so the longer side is at most that.
    """
    from PIL import Image, ImageOps

    limits = limits or VideoLimits()
    fmt, im = _open(path, limits)
    warnings: list[str] = []
    with im:
        n_frames = int(getattr(im, "n_frames", 1))
        if n_frames > 1:
            warnings.append(f"the image has {n_frames} frames (animated {fmt.upper()}): the first is used")
        try:
            im.seek(0)
            im.load()
            img = ImageOps.exif_transpose(im)
        except (OSError, SyntaxError, ValueError, EOFError) as exc:
            raise InvalidVideo("corrupt_image", f"the image cannot be decoded: {exc}") from None
        has_alpha = img.mode in ("RGBA", "LA", "PA", "La", "RGBa") or "transparency" in img.info
        img = img.convert("RGBA" if has_alpha else "RGB")
        w, h = img.size
        if max_output_side is not None and max(w, h) > max_output_side:
            s = max_output_side / max(w, h)
            img = img.resize((max(1, round(w * s)), max(1, round(h * s))), Image.Resampling.BOX)
        arr = np.asarray(img)
    rgb = np.ascontiguousarray(arr[..., :3])[None]
    alpha = None
    if has_alpha and int(arr[..., 3].min()) < 255:
        alpha = (arr[..., 3].astype(np.float32) / 255.0)[None]
    clip = VideoFrames.from_arrays(rgb, alpha, fps=IMAGE_FPS)
    clip.scale = rgb.shape[2] / w
    clip.warnings = warnings
    return clip


def segment_image(
    clip: VideoFrames, mode: str = "auto", *, chroma_rgb: tuple[int, int, int] | None = None
) -> Segmentation:
    """Segment a one-frame clip like a video frame; ``auto`` without alpha needs a uniform background.

    Background subtraction needs motion, which one image does not have, so ``auto`` on an image with
    neither an alpha channel nor a uniform border raises ``no_foreground/cluttered_background``.
    """
    if mode == "auto" and clip.alpha is None and uniform_background(clip.rgb) is None:
        raise NoForeground(
            "cluttered_background",
            "the image has no alpha channel and no uniform background: cut the subject out (PNG/WebP with "
            "alpha) or put it on a plain backdrop (segmentation=chroma with its colour)",
        )
    return segment(clip, mode=mode, chroma_rgb=chroma_rgb)  # type: ignore[arg-type]
