"""Streaming reads of long videos: count frames without decoding, decode window by window.

:func:`count_frames` demuxes the packets of the video stream (no decoding) and counts those at or
after a start time: the job plans its windows (and the service reports their number) from it.
:func:`iter_windows` decodes the video once, in order, and yields the frames of each window of a
:func:`worker.windows.plan_windows` plan as :class:`worker.video.VideoFrames`; it keeps one window
of frames in memory (T × H × W × 3 bytes, plus 4 bytes per pixel of alpha), whatever the length of
the video. Every limit and typed error of :mod:`worker.video` applies.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator

import av
import numpy as np

from worker.errors import InvalidParameters, InvalidVideo, VideoTooLong
from worker.video.decode import convert_frame, has_alpha_format, opened, output_size
from worker.video.types import VideoFrames, VideoLimits
from worker.windows import Window

_EPS_T = 1e-6


def count_frames(
    path: str | os.PathLike[str], *, start_s: float = 0.0, limits: VideoLimits | None = None
) -> int:
    """Frames of the video stream whose time is at or after ``start_s`` (from packet timestamps).

    Packets without a timestamp count as frames in the span. Raises ``start_past_end`` when no frame
    is at or after ``start_s`` and the limits' errors (``too_many_frames``, ``too_long``) as decoding would.
    """
    limits = limits or VideoLimits()
    if not math.isfinite(start_s) or start_s < 0:
        raise InvalidParameters("start_s", "start_s must be a finite number >= 0")
    with opened(path, limits) as v:  # header checks only: decoding is the reader's job
        tb, origin = v.time_base, v.start_pts
        pts: list[int] = []
        untimed = 0
        try:
            for packet in v.container.demux(v.stream):
                if packet.size == 0:  # the demuxer's flush packet
                    continue
                if packet.pts is None:
                    untimed += 1
                else:
                    pts.append(int(packet.pts))
                if len(pts) + untimed > limits.max_frames:
                    raise VideoTooLong("too_many_frames", f"the video has more than {limits.max_frames} frames")
        except av.FFmpegError as e:
            raise InvalidVideo("decode_error", f"the video cannot be demuxed: {e}") from None
    if pts:
        first = origin if origin is not None else min(pts)
        times = (np.asarray(pts, dtype=np.float64) - first) * float(tb)
        if times.max() > limits.max_duration_s + 1e-6:
            raise VideoTooLong("too_long", f"the video runs past {limits.max_duration_s:g} s")
        n = int(np.count_nonzero(times >= start_s - _EPS_T)) + (untimed if start_s <= _EPS_T else 0)
    else:
        n = untimed if start_s <= _EPS_T else 0
    if n == 0:
        raise InvalidParameters("start_past_end", f"the video has no frame at or after start_s={start_s:g} s")
    return n


def iter_windows(
    path: str | os.PathLike[str],
    plan: list[Window],
    *,
    start_s: float = 0.0,
    limits: VideoLimits | None = None,
    max_output_side: int | None = None,
) -> Iterator[tuple[Window, VideoFrames]]:
    """Decode the video once and yield ``(window, frames)`` for each window of ``plan``, in order.

    Frame 0 of the plan is the first frame at or after ``start_s``. ``frames`` holds the window's real
    frames (``window.frames`` of them, fewer when the video ends sooner than the plan said: then the
    plan's later windows are not yielded). Alpha is returned for every window of a stream whose
    decoded frames carry an alpha plane, so a segmentation mode chosen on the first window holds for
    all.
    """
    limits = limits or VideoLimits()
    if not plan:
        return
    n_plan = plan[-1].stop
    with opened(path, limits) as v:
        v.first()
        info = v.info()
        size = output_size(info.width, info.height, max_output_side)
        buf: list[tuple[int, float, np.ndarray, np.ndarray | None]] = []  # frames of the current window
        k = 0  # next window to yield
        offset = 0  # span index of buf[0]
        count = 0  # span frames decoded
        for index, t, frame in v.frames():
            if t < start_s - _EPS_T:
                continue
            if count >= n_plan:
                break
            rgb, a = convert_frame(frame, size, v.orientation)
            if a is None and has_alpha_format(frame.format):
                a = np.full(rgb.shape[:2], 255, np.uint8)
            buf.append((index, t, rgb, a))
            count += 1
            w = plan[k]
            if offset + len(buf) == w.stop:
                yield w, _frames(buf, info, size, v.warnings, w.size)
                k += 1
                if k == len(plan):
                    return
                drop = plan[k].start - offset
                del buf[:drop]
                offset = plan[k].start
        if k < len(plan) and len(buf) > (plan[k].overlap if k else 0):
            w = plan[k]
            short = Window(index=w.index, start=w.start, stop=offset + len(buf), size=w.size, overlap=w.overlap)
            yield short, _frames(buf, info, size, v.warnings, w.size)


def _frames(
    buf: list[tuple[int, float, np.ndarray, np.ndarray | None]],
    info: object,
    size: tuple[int, int],
    warnings: list[str],
    requested: int,
) -> VideoFrames:
    rgb = np.stack([b[2] for b in buf])
    alphas = [b[3] for b in buf]
    alpha = None
    if any(a is not None for a in alphas):
        alpha = np.stack([a if a is not None else np.full(rgb.shape[1:3], 255, np.uint8) for a in alphas])
        alpha = alpha.astype(np.float32) / 255.0
    times = np.array([b[1] for b in buf], np.float64)
    fps = float(getattr(info, "fps", 0.0))
    if fps <= 0 and len(times) > 1:
        diffs = np.diff(np.unique(times))
        fps = float(1.0 / np.median(diffs)) if diffs.size else 0.0
    return VideoFrames(
        rgb=rgb,
        alpha=alpha,
        times=times,
        indices=np.array([b[0] for b in buf], np.int64),
        fps=fps,
        requested=requested,
        short=len(buf) < requested,
        scale=size[0] / max(1, int(getattr(info, "width", size[0]))),
        info=info,  # type: ignore[arg-type]
        warnings=list(warnings),
    )
