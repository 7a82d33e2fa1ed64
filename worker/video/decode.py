"""Opening a checked video with PyAV, probing it and reading (or resampling) its frames."""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator
from fractions import Fraction

import av
import numpy as np

from worker.errors import InvalidParameters, InvalidVideo, UnsupportedMediaType, VideoTooLong
from worker.video.container import SNIFF_BYTES, check_dims, scan_header, sniff_container
from worker.video.orientation import Orientation, orientation_of
from worker.video.types import VideoFrames, VideoInfo, VideoLimits

#: FFmpeg probing caps (bytes and microseconds) when opening a container.
_PROBE_OPTIONS = {"probesize": "5000000", "analyzeduration": "5000000"}
_ALPHA_DECODERS = {"vp9": "libvpx-vp9", "vp8": "libvpx"}


def has_alpha_format(fmt: av.VideoFormat) -> bool:
    """Whether a decoded pixel format carries an alpha plane."""
    return any(c.is_alpha for c in fmt.components)


class OpenedVideo:
    """An opened, checked video: container, its single video stream and a decoder."""

    def __init__(self, path: str | os.PathLike[str], limits: VideoLimits) -> None:
        self.limits = limits
        self.file = open(path, "rb")  # noqa: SIM115 - closed by close()
        self.container: av.container.InputContainer | None = None
        self._first: tuple[int, float, av.VideoFrame] | None = None
        self._gen: Iterator[tuple[int, float, av.VideoFrame]] | None = None
        self.warnings: list[str] = []
        #: the display orientation, read from the first decoded frame's display matrix (first())
        self.orientation = Orientation()
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    # -- header ------------------------------------------------------------------------------
    def _open(self) -> None:
        limits = self.limits
        file_size = os.fstat(self.file.fileno()).st_size
        if file_size == 0:
            raise UnsupportedMediaType("empty_file", "the video file is empty")
        head = self.file.read(SNIFF_BYTES)
        kind = sniff_container(head)
        if kind is None:
            raise UnsupportedMediaType(
                "unrecognized_format", "not a video: expected MP4/MOV, WebM/Matroska or GIF data"
            )
        self.kind = kind
        scan = scan_header(self.file, kind, file_size)
        if scan.still_image:
            raise UnsupportedMediaType(
                "still_image", "a still image (HEIF/AVIF), not a video; a job reads AVIF images, not HEIC (convert "
                "it to JPEG, PNG, WebP or AVIF)")
        if scan.truncated:
            raise InvalidVideo("truncated", "the file is truncated: its header says it is longer")
        if scan.corrupt:
            raise InvalidVideo("corrupt_container", scan.corrupt)
        for w, h in scan.dims:
            check_dims(w, h, limits, "the header's frame size")

        self.file.seek(0)
        opts = {"max_pixels": str(limits.max_pixels)}
        try:
            self.container = av.open(
                self.file,
                mode="r",
                format=kind,
                options=opts,
                container_options=dict(_PROBE_OPTIONS),
                metadata_errors="replace",  # tags are untrusted bytes, not always UTF-8
            )
        except (av.FFmpegError, ValueError) as e:  # UnicodeError is a ValueError
            raise InvalidVideo("corrupt_container", f"the container cannot be read: {e}") from None
        c = self.container
        streams = [s for s in c.streams.video if not (s.disposition & av.stream.Disposition.attached_pic)]
        if not streams:
            raise InvalidVideo("no_video_stream", "the file has no video stream")
        if len(streams) > 1:
            raise InvalidVideo(
                "multiple_video_streams",
                f"the file has {len(streams)} video streams; exactly one is accepted",
                count=len(streams),
            )
        self.stream = s = streams[0]
        cc = s.codec_context
        if cc is None or cc.codec is None:
            raise InvalidVideo("unsupported_codec", "no decoder for this video codec")
        self.codec = cc.codec.name
        w, h = cc.width, cc.height
        if w > 0 and h > 0:
            check_dims(w, h, limits, "the video")
        self.time_base = s.time_base or Fraction(1, 1_000_000)
        rate = s.average_rate or s.guessed_rate
        self.fps = float(rate) if rate else 0.0
        self.duration_s: float | None = None
        if s.duration is not None and s.duration > 0:
            self.duration_s = float(s.duration * self.time_base)
        elif c.duration is not None and c.duration > 0:
            self.duration_s = c.duration / av.time_base
        self.frame_count: int | None = s.frames if s.frames and s.frames > 0 else None
        if self.frame_count is None and self.duration_s is not None and self.fps > 0:
            self.frame_count = round(self.duration_s * self.fps)
        if self.duration_s is not None and self.duration_s > limits.max_duration_s + 1e-6:
            raise VideoTooLong(
                "too_long",
                f"the video lasts {self.duration_s:.2f} s; the limit is {limits.max_duration_s:g} s",
                duration_s=self.duration_s,
            )
        if self.frame_count is not None and self.frame_count > limits.max_frames:
            raise VideoTooLong(
                "too_many_frames",
                f"the video has about {self.frame_count} frames; the limit is {limits.max_frames}",
                frame_count=self.frame_count,
            )
        self.decoder = self._make_decoder(cc)
        self.start_pts = s.start_time

    def _make_decoder(self, cc: av.CodecContext) -> av.CodecContext:
        opts = {"max_pixels": str(self.limits.max_pixels)}
        name = _ALPHA_DECODERS.get(self.codec)
        if name is not None and self.stream.metadata.get("alpha_mode") == "1":
            try:
                ctx = av.CodecContext.create(name, "r")
                ctx.options = opts
                return ctx
            except (av.FFmpegError, ValueError):
                self.warnings.append(f"decoder {name} is missing: the alpha channel is dropped")
        cc.options = opts
        cc.thread_type = "AUTO"
        return cc

    # -- frames ------------------------------------------------------------------------------
    def frames(self) -> Iterator[tuple[int, float, av.VideoFrame]]:
        """Yield (index, time_s, frame) in presentation order, enforcing the limits."""
        if self._first is not None:
            yield self._first
        if self._gen is None:
            self._gen = self._decode()
        yield from self._gen

    def first(self) -> tuple[int, float, av.VideoFrame]:
        if self._first is None:
            self._gen = self._decode()
            self._first = next(self._gen, None)
            if self._first is None:
                raise InvalidVideo("no_frames", "the video stream has no frames")
            self.orientation = orientation_of(self._first[2])
            if not self.orientation.exact:
                self.warnings.append(
                    f"the display matrix is not a quarter turn; frames are turned by {self.orientation.degrees} "
                    "degrees, the nearest")
        return self._first

    def _decode(self) -> Iterator[tuple[int, float, av.VideoFrame]]:
        limits, tb = self.limits, self.time_base
        index, last_t = 0, None
        step = 1.0 / self.fps if self.fps > 0 else 0.0
        try:
            for packet in self.container.demux(self.stream):
                for frame in self.decoder.decode(packet):
                    if frame.width <= 0 or frame.height <= 0:
                        raise InvalidVideo("bad_dimensions", "a decoded frame has no pixels")
                    check_dims(frame.width, frame.height, limits, "a decoded frame")
                    if frame.is_corrupt and "corrupt frames" not in " ".join(self.warnings):
                        self.warnings.append("the decoder marked corrupt frames (concealed errors)")
                    pts = frame.pts if frame.pts is not None else frame.best_effort_timestamp
                    if pts is None:
                        t = 0.0 if last_t is None else last_t + step
                    else:
                        if self.start_pts is None:
                            self.start_pts = pts
                        t = float((pts - self.start_pts) * tb)
                    if index >= limits.max_frames:
                        msg = f"the video has more than {limits.max_frames} frames"
                        raise VideoTooLong("too_many_frames", msg)
                    if t > limits.max_duration_s + 1e-6:
                        raise VideoTooLong("too_long", f"the video runs past {limits.max_duration_s:g} s")
                    yield index, t, frame
                    index += 1
                    last_t = t
        except av.FFmpegError as e:
            raise InvalidVideo("decode_error", f"the video cannot be decoded: {e}") from None

    def info(self) -> VideoInfo:
        if self._first is not None:
            fr = self._first[2]
            w, h = self.orientation.display_size(fr.width, fr.height)
            pix, alpha = fr.format.name, has_alpha_format(fr.format)
        else:
            cc = self.stream.codec_context
            w, h, pix = cc.width, cc.height, cc.pix_fmt or ""
            alpha = self.decoder is not cc or (bool(pix) and has_alpha_format(av.VideoFormat(pix)))
        return VideoInfo(
            container=self.kind,
            format_name=self.container.format.name,
            codec=self.codec,
            decoder=self.decoder.name,
            width=w,
            height=h,
            fps=self.fps,
            duration_s=self.duration_s,
            frame_count=self.frame_count,
            has_alpha=alpha,
            pix_fmt=pix,
            time_base=self.time_base,
            rotation=self.orientation.degrees,
            mirrored=self.orientation.mirror,
        )

    def close(self) -> None:
        if self._gen is not None:
            with contextlib.suppress(Exception):
                self._gen.close()
        if self.container is not None:
            with contextlib.suppress(Exception):
                self.container.close()
        self.file.close()


@contextlib.contextmanager
def opened(path: str | os.PathLike[str], limits: VideoLimits) -> Iterator[OpenedVideo]:
    """Open and check a video (header limits, one video stream, a decoder); closed on exit."""
    v = OpenedVideo(path, limits)
    try:
        yield v
    finally:
        v.close()


def probe_video(
    path: str | os.PathLike[str], limits: VideoLimits | None = None, *, decode_first_frame: bool = True
) -> VideoInfo:
    """Check a video against ``limits`` and describe it.

    The container header is checked first (format, streams, frame size, duration, frame count);
    then, unless ``decode_first_frame`` is False, the first frame is decoded, which proves the
    stream decodes, gives the true frame size and tells whether alpha is present. Raises only the
    typed errors listed in the module docstring.
    """
    limits = limits or VideoLimits()
    with opened(path, limits) as v:
        if decode_first_frame:
            v.first()
        return v.info()


# ----------------------------------------------------------------------------------------------
# Reading frames
# ----------------------------------------------------------------------------------------------


def output_size(w: int, h: int, max_output_side: int | None) -> tuple[int, int]:
    """Frame size (w, h) after scaling the longer side down to ``max_output_side`` (never up)."""
    if max_output_side is None or max(w, h) <= max_output_side:
        return w, h
    s = max_output_side / max(w, h)
    return max(1, round(w * s)), max(1, round(h * s))


def convert_frame(
    frame: av.VideoFrame, size: tuple[int, int], orientation: Orientation | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """RGB uint8 [H,W,3] and alpha uint8 [H,W] (or None) at ``size`` (area-averaged when smaller), turned
    to the display ``orientation`` (``size`` is the displayed size)."""
    orientation = orientation or Orientation()
    coded = orientation.display_size(*size)  # the coded size of the displayed ``size``
    alpha = has_alpha_format(frame.format)
    kw: dict[str, object] = {"format": "rgba" if alpha else "rgb24"}
    if (frame.width, frame.height) != coded:
        kw.update(width=coded[0], height=coded[1], interpolation="AREA")
    if frame.color_range:
        kw["src_color_range"] = frame.color_range
    arr = orientation.apply(frame.to_ndarray(**kw))
    if alpha:
        return np.ascontiguousarray(arr[..., :3]), np.ascontiguousarray(arr[..., 3])
    return arr, None


def read_frames(
    path: str | os.PathLike[str],
    *,
    num_frames: int = 64,
    start_s: float = 0.0,
    span_s: float | None = None,
    limits: VideoLimits | None = None,
    max_output_side: int | None = None,
) -> VideoFrames:
    """Decode frames of a video.

    Default: the first ``num_frames`` frames whose time is at or after ``start_s``, in presentation
    order; decoding stops as soon as they are in hand.

    With ``span_s``: targets ``start_s + k * span_s / num_frames`` (k = 0..num_frames-1) each take
    the nearest decoded frame (ties go to the earlier one) among the frames in the span and the
    frame on screen at ``start_s``; a frame may be used twice when the span holds fewer frames than
    targets. Targets past the end of the video (last frame's time plus its duration) are dropped.
    ``times`` are the chosen frames' timestamps; ``target_times`` the targets.

    Fewer frames than asked (the video ends): the frames there are, with ``short=True``.
    ``max_output_side``: frames larger than this are downscaled (area averaging, aspect kept) so
    the longer side equals it; ``scale`` reports the factor. Memory is T × H × W × 3 bytes for
    ``rgb`` plus 4 bytes per pixel for ``alpha`` when present.
    """
    limits = limits or VideoLimits()
    if not isinstance(num_frames, int) or num_frames < 1 or num_frames > limits.max_frames:
        raise InvalidParameters("num_frames", f"num_frames must be in [1, {limits.max_frames}]")
    if not math.isfinite(start_s) or start_s < 0:
        raise InvalidParameters("start_s", "start_s must be a finite number >= 0")
    if span_s is not None and (not math.isfinite(span_s) or span_s <= 0):
        raise InvalidParameters("span_s", "span_s must be a finite number > 0")

    with opened(path, limits) as v:
        v.first()
        info = v.info()
        size = output_size(info.width, info.height, max_output_side)
        if span_s is None:
            chosen, targets = _pick_first(v, num_frames, start_s)
        else:
            chosen, targets = _pick_span(v, num_frames, start_s, span_s)
        if not chosen:
            msg = f"the video has no frame at or after start_s={start_s:g} s"
            raise InvalidParameters("start_past_end", msg)
        T = len(chosen)
        rgb = np.empty((T, size[1], size[0], 3), np.uint8)
        alpha = np.full((T, size[1], size[0]), 255, np.uint8)
        any_alpha = False
        converted: dict[int, int] = {}
        for k, (index, _, frame) in enumerate(chosen):
            if index in converted:
                j = converted[index]
                rgb[k], alpha[k] = rgb[j], alpha[j]
                continue
            rgb[k], a = convert_frame(frame, size, v.orientation)
            if a is not None:
                alpha[k] = a
                any_alpha = True
            converted[index] = k
        times = np.array([t for _, t, _ in chosen], np.float64)
        fps = info.fps
        if fps <= 0 and T > 1:
            diffs = np.diff(np.unique(times))
            fps = float(1.0 / np.median(diffs)) if diffs.size else 0.0
        alpha_out = alpha.astype(np.float32) / 255.0 if any_alpha and alpha.min() < 255 else None
        return VideoFrames(
            rgb=rgb,
            alpha=alpha_out,
            times=times,
            indices=np.array([i for i, _, _ in chosen], np.int64),
            fps=fps,
            requested=num_frames,
            short=len(chosen) < num_frames,
            target_times=targets,
            scale=size[0] / info.width,
            info=info,
            warnings=list(v.warnings),
        )


_EPS_T = 1e-6  # seconds: timestamps are rationals rounded to float


def _pick_first(v: OpenedVideo, n: int, start_s: float) -> tuple[list, None]:
    chosen = []
    for item in v.frames():
        if item[1] < start_s - _EPS_T:
            continue
        chosen.append(item)
        if len(chosen) == n:
            break
    return chosen, None


def _pick_span(v: OpenedVideo, n: int, start_s: float, span_s: float) -> tuple[list, np.ndarray]:
    end = start_s + span_s
    targets = start_s + np.arange(n, dtype=np.float64) * (span_s / n)
    chosen: list = []
    prev = None  # last candidate: the frame on screen at start_s, then frames inside the span
    k = 0
    ended = True
    for item in v.frames():
        t = item[1]
        if t < start_s - _EPS_T:
            prev = item
            continue
        if t >= end - _EPS_T:
            ended = False
            break
        while k < n and targets[k] <= t + _EPS_T:
            nearest = prev if prev is not None and targets[k] - prev[1] <= t - targets[k] else item
            chosen.append(nearest)
            k += 1
        prev = item
    if prev is not None and k < n:
        # remaining targets lie after the last candidate: it is the nearest one, while on screen
        if ended:
            dur = prev[2].duration
            step = float(dur * v.time_base) if dur else (1.0 / v.fps if v.fps > 0 else 0.0)
            video_end = prev[1] + step
        else:
            video_end = math.inf
        while k < n and targets[k] < video_end - _EPS_T:
            chosen.append(prev)
            k += 1
    return chosen, targets
