"""Video decoding (PyAV) and segmentation of the subject into float silhouettes.

Three public steps, each typed and safe on untrusted files:

- :func:`probe_video` reads the container header (and, by default, decodes the first frame) and
  checks it against :class:`VideoLimits`; the service calls it before queueing a job.
- :func:`read_frames` decodes the first ``num_frames`` frames at or after ``start_s``, or resamples
  the span ``[start_s, start_s + span_s)`` into exactly ``num_frames`` frames; it probes first, so
  every probe error can come from it too.
- :func:`segment` turns decoded frames into float masks in [0, 1] (1 = subject).

Accepted containers, sniffed from the first bytes (the file name is never trusted): ISO base media
(``.mp4``, ``.mov``, ``.m4v``: ``ftyp``/``moov``/``mdat``/... box at offset 4), Matroska/WebM (EBML
magic ``1A 45 DF A3``) and GIF (``GIF87a``/``GIF89a``). The demuxer is forced from the sniffed family,
the file is given to FFmpeg as a Python file object (no protocols, no external references), probing
is capped (``probesize``/``analyzeduration``) and every decoder gets ``max_pixels``. Before FFmpeg sees
the file, a small bounded parser reads the frame size the container header claims (MP4 ``tkhd``
and visual ``stsd`` entries, Matroska ``PixelWidth``/``PixelHeight``, the GIF logical screen), so a
header claiming 20000×20000 is refused without decoding anything (FFmpeg itself would report such
a stream as 0×0).

VP9/VP8 in WebM with ``alpha_mode=1`` is decoded with an explicit ``libvpx-vp9``/``libvpx`` codec
context: FFmpeg's native VP9 decoder drops the alpha plane.

Timestamps are ``(pts - start) × time_base`` in seconds, where ``start`` is the stream's
``start_time`` (else the first decoded frame's pts), in presentation (decode output) order.

Error reasons (``code/reason``; stable, listed in docs/errors.md):

==========================================  =====================================================
``unsupported_media_type/empty_file``       the file has no bytes
``unsupported_media_type/unrecognized_format``  the bytes are not MP4/MOV, Matroska/WebM or GIF
                                            (text renamed ``.mp4``, random bytes, images, ...)
``unsupported_media_type/still_image``      an ISO-BMFF still image (HEIF/AVIF brand)
``invalid_video/corrupt_container``         the container cannot be parsed (FFmpeg refuses it, an
                                            MP4 without a ``moov`` box, broken box sizes)
``invalid_video/truncated``                 an MP4 box or the Matroska Segment runs past the end
                                            of the file (GIFs are left to the decoder)
``invalid_video/no_video_stream``           no video stream (audio-only file); cover art
                                            (attached pictures) does not count
``invalid_video/multiple_video_streams``    more than one video stream
``invalid_video/unsupported_codec``         no decoder for the video codec
``invalid_video/no_frames``                 a video stream without a single decodable frame
``invalid_video/decode_error``              the decoder failed on the stream's data
``invalid_video/bad_dimensions``            a decoded frame has a zero width or height
``video_too_long/too_many_pixels``          width × height above ``max_pixels`` (header or frame)
``video_too_long/side_too_large``           width or height above ``max_side``
``video_too_long/too_long``                 duration above ``max_duration_s`` (header, or a
                                            decoded frame's time)
``video_too_long/too_many_frames``          frame count above ``max_frames`` (header estimate, or
                                            frames decoded)
``no_foreground/empty``                     segmentation found no subject pixel in any frame
``no_foreground/tiny``                      mean subject area below ``MIN_AREA`` (0.1 %) of the frame
``no_foreground/fills_frame``               mean subject area above ``MAX_AREA`` (95 %) of the frame
``invalid_parameters/num_frames``           ``num_frames`` < 1 or above ``max_frames``
``invalid_parameters/start_s``              ``start_s`` negative or not finite
``invalid_parameters/span_s``               ``span_s`` not positive/finite
``invalid_parameters/start_past_end``       the video has frames, but none at or after ``start_s``
``invalid_parameters/mode``                 unknown segmentation mode
``invalid_parameters/no_alpha_channel``     ``mode="alpha"`` on frames without alpha
``invalid_parameters/chroma_rgb``           ``mode="chroma"`` without a valid ``chroma_rgb``
``invalid_parameters/threshold``            threshold or tolerance outside (0, 1)
==========================================  =====================================================

A missing path raises the usual ``FileNotFoundError`` (a caller bug, not user input).
"""

from __future__ import annotations

import contextlib
import math
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from fractions import Fraction
from typing import BinaryIO, Literal

import av
import numpy as np
from scipy import ndimage as ndi

from worker.errors import InvalidParameters, InvalidVideo, NoForeground, UnsupportedMediaType, VideoTooLong

__all__ = [
    "MAX_AREA",
    "MIN_AREA",
    "REC709",
    "Segmentation",
    "VideoFrames",
    "VideoInfo",
    "VideoLimits",
    "probe_video",
    "read_frames",
    "segment",
    "sniff_container",
]

# ----------------------------------------------------------------------------------------------
# Data types
# ----------------------------------------------------------------------------------------------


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
    width: int  # of the first decoded frame when it was decoded, else of the header
    height: int
    fps: float  # average frame rate; 0.0 when unknown
    duration_s: float | None  # stream duration, else container duration; None when unknown
    frame_count: int | None  # container's count, else round(duration * fps); an estimate
    has_alpha: bool  # decoded pixels carry alpha (may still be fully opaque)
    pix_fmt: str  # decoded pixel format, e.g. "yuv420p", "yuva420p", "bgra"
    time_base: Fraction  # of the stream's timestamps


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


# ----------------------------------------------------------------------------------------------
# Sniffing and bounded header parsing
# ----------------------------------------------------------------------------------------------

_BMFF_TOP = {b"ftyp", b"moov", b"mdat", b"wide", b"free", b"skip", b"pnot", b"styp", b"uuid"}
_STILL_BRANDS = {b"heic", b"heix", b"heim", b"heis", b"mif1", b"msf1", b"avif", b"avio"}
_EBML_MAGIC = b"\x1a\x45\xdf\xa3"
_SNIFF_BYTES = 64
_MOOV_PARSE_CAP = 32 << 20  # bytes of moov read into memory for the size check
_EBML_SCAN_BYTES = 1 << 20  # Matroska track headers sit in the first MiB in practice
_PROBE_OPTIONS = {"probesize": "5000000", "analyzeduration": "5000000"}


def sniff_container(head: bytes) -> str | None:
    """Return the container family of a file from its first bytes: "mov", "matroska", "gif" or None."""
    if head[:6] in (b"GIF87a", b"GIF89a"):
        return "gif"
    if head[:4] == _EBML_MAGIC:
        return "matroska"
    if len(head) >= 8 and head[4:8] in _BMFF_TOP:
        size = struct.unpack(">I", head[:4])[0]
        if size in (0, 1) or size >= 8:
            return "mov"
    return None


@dataclass
class _HeaderScan:
    dims: list[tuple[int, int]] = field(default_factory=list)  # claimed (width, height) per video track
    truncated: bool = False
    corrupt: str | None = None  # why the container is unusable, when the scan is sure
    still_image: bool = False


def _scan_bmff(f: BinaryIO, file_size: int) -> _HeaderScan:
    """Walk the top-level boxes; parse ``moov`` for video track sizes (tkhd, stsd)."""
    scan = _HeaderScan()
    off, moov, first = 0, None, True
    for _ in range(100_000):
        if off >= file_size:
            break
        if file_size - off < 8:
            scan.truncated = moov is None  # a few stray bytes after a complete file are tolerated
            break
        f.seek(off)
        hdr = f.read(16)
        size, typ = struct.unpack(">I4s", hdr[:8])
        hlen = 8
        if size == 1:
            if len(hdr) < 16:
                scan.truncated = True
                break
            size, hlen = struct.unpack(">Q", hdr[8:16])[0], 16
        elif size == 0:
            size = file_size - off
        if size < hlen:
            if moov is not None:
                break  # junk after the movie header: FFmpeg ignores it, so do we
            scan.corrupt = f"box {typ!r} at byte {off} has an invalid size {size}"
            return scan
        if off + size > file_size:
            scan.truncated = True
            break
        if first and typ == b"ftyp" and hdr[8:12] in _STILL_BRANDS:
            scan.still_image = True
        first = False
        if typ == b"moov" and moov is None and size <= _MOOV_PARSE_CAP:
            f.seek(off + hlen)
            moov = f.read(size - hlen)
        elif typ == b"moov":
            moov = moov if moov is not None else b""
        off += size
    if moov is None and not scan.truncated:
        scan.corrupt = "no movie header (moov box): the file is incomplete or not a video"
    if moov:
        scan.dims = _moov_video_dims(moov)
    return scan


def _iter_boxes(buf: bytes, start: int, end: int) -> Iterator[tuple[bytes, int, int]]:
    """Yield (type, payload_start, box_end) for the boxes in ``buf[start:end]``; stops at bad sizes."""
    off = start
    while off + 8 <= end:
        size, typ = struct.unpack_from(">I4s", buf, off)
        hlen = 8
        if size == 1:
            if off + 16 > end:
                return
            size, hlen = struct.unpack_from(">Q", buf, off + 8)[0], 16
        elif size == 0:
            size = end - off
        if size < hlen or off + size > end:
            return
        yield typ, off + hlen, off + size
        off += size


def _moov_video_dims(moov: bytes) -> list[tuple[int, int]]:
    dims: list[tuple[int, int]] = []
    for typ, p, e in _iter_boxes(moov, 0, len(moov)):
        if typ != b"trak":
            continue
        handler, sizes = None, []
        stack = [(p, e, 0)]
        while stack:
            s0, e0, depth = stack.pop()
            for t, q, qe in _iter_boxes(moov, s0, e0):
                if t in (b"mdia", b"minf", b"stbl") and depth < 4:
                    stack.append((q, qe, depth + 1))
                elif t == b"hdlr" and depth == 1 and qe - q >= 12:  # mdia's, not minf's (QuickTime)
                    handler = moov[q + 8 : q + 12]
                elif t == b"tkhd" and qe - q >= 84:
                    w, h = struct.unpack_from(">II", moov, qe - 8)
                    sizes.append((w >> 16, h >> 16))
                elif t == b"stsd" and qe - q >= 8:
                    count = struct.unpack_from(">I", moov, q + 4)[0]
                    for i, (_, se, see) in enumerate(_iter_boxes(moov, q + 8, qe)):
                        if i >= min(count, 16):
                            break
                        if see - se >= 28:  # visual sample entry: width, height at +24
                            sizes.append(struct.unpack_from(">HH", moov, se + 24))
        if handler == b"vide":
            dims.extend(sizes)
    return dims


def _read_vint(buf: bytes, pos: int, keep_marker: bool) -> tuple[int, int, bool] | None:
    """Read an EBML variable-size integer: (value, length, is_unknown_size) or None."""
    if pos >= len(buf):
        return None
    b0 = buf[pos]
    if b0 == 0:
        return None
    length = 8 - b0.bit_length() + 1
    if pos + length > len(buf):
        return None
    value = int.from_bytes(buf[pos : pos + length], "big")
    if not keep_marker:
        value &= (1 << (7 * length)) - 1
        return value, length, value == (1 << (7 * length)) - 1
    return value, length, False


def _scan_matroska(f: BinaryIO, file_size: int) -> _HeaderScan:
    """Find PixelWidth/PixelHeight of video TrackEntries within the first MiB; flag a Segment of
    known size that runs past the end of the file (a truncated upload)."""
    scan = _HeaderScan()
    f.seek(0)
    buf = f.read(_EBML_SCAN_BYTES)
    descend = {0x18538067, 0x1654AE6B, 0xAE, 0xE0}  # Segment, Tracks, TrackEntry, Video
    stack: list[tuple[int, int]] = [(0, len(buf))]
    track: dict[int, int] = {}
    steps = 0
    while stack and steps < 100_000:
        pos, end = stack.pop()
        while pos < end and steps < 100_000:
            steps += 1
            eid = _read_vint(buf, pos, keep_marker=True)
            if eid is None:
                break
            sz = _read_vint(buf, pos + eid[1], keep_marker=False)
            if sz is None:
                break
            start = pos + eid[1] + sz[1]
            stop = end if sz[2] else min(start + sz[0], end)
            ident = eid[0]
            if ident == 0x18538067 and not sz[2] and start + sz[0] > file_size:
                scan.truncated = True
                return scan
            if ident == 0x1F43B675:  # Cluster: track headers are behind us
                stack.clear()
                break
            if ident in descend:
                if ident == 0xAE:
                    track = {}
                stack.append((stop, end))  # continue after this element once it is done
                if ident == 0xAE:
                    stack.append((-1, -1))  # marker: end of a TrackEntry
                stack.append((start, stop))
                break
            if sz[2]:
                break
            if ident in (0x83, 0xB0, 0xBA) and 0 < stop - start <= 8:
                track[ident] = int.from_bytes(buf[start:stop], "big")
            pos = stop
        if stack and stack[-1] == (-1, -1):
            stack.pop()
            if track.get(0x83) == 1 and (0xB0 in track or 0xBA in track):
                scan.dims.append((track.get(0xB0, 0), track.get(0xBA, 0)))
    return scan


def _scan_header(f: BinaryIO, kind: str, file_size: int) -> _HeaderScan:
    if kind == "mov":
        return _scan_bmff(f, file_size)
    if kind == "matroska":
        return _scan_matroska(f, file_size)
    f.seek(6)
    w, h = struct.unpack("<HH", f.read(4).ljust(4, b"\0"))
    return _HeaderScan(dims=[(w, h)])


def _check_dims(w: int, h: int, limits: VideoLimits, where: str) -> None:
    if w * h > limits.max_pixels:
        raise VideoTooLong(
            "too_many_pixels",
            f"{where} is {w}×{h} = {w * h} pixels; the limit is {limits.max_pixels}",
            width=w,
            height=h,
        )
    if max(w, h) > limits.max_side:
        raise VideoTooLong(
            "side_too_large",
            f"{where} is {w}×{h}; the longest side may be at most {limits.max_side}",
            width=w,
            height=h,
        )


# ----------------------------------------------------------------------------------------------
# Opening and decoding
# ----------------------------------------------------------------------------------------------

_ALPHA_DECODERS = {"vp9": "libvpx-vp9", "vp8": "libvpx"}


def _has_alpha_fmt(fmt: av.VideoFormat) -> bool:
    return any(c.is_alpha for c in fmt.components)


class _Opened:
    """An opened, checked video: container, its single video stream and a decoder."""

    def __init__(self, path: str | os.PathLike[str], limits: VideoLimits) -> None:
        self.limits = limits
        self.file = open(path, "rb")  # noqa: SIM115 - closed by close()
        self.container: av.container.InputContainer | None = None
        self._first: tuple[int, float, av.VideoFrame] | None = None
        self._gen: Iterator[tuple[int, float, av.VideoFrame]] | None = None
        self.warnings: list[str] = []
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
        head = self.file.read(_SNIFF_BYTES)
        kind = sniff_container(head)
        if kind is None:
            raise UnsupportedMediaType(
                "unrecognized_format", "not a video: expected MP4/MOV, WebM/Matroska or GIF data"
            )
        self.kind = kind
        scan = _scan_header(self.file, kind, file_size)
        if scan.still_image:
            raise UnsupportedMediaType("still_image", "a still image (HEIF/AVIF), not a video")
        if scan.truncated:
            raise InvalidVideo("truncated", "the file is truncated: its header says it is longer")
        if scan.corrupt:
            raise InvalidVideo("corrupt_container", scan.corrupt)
        for w, h in scan.dims:
            _check_dims(w, h, limits, "the header's frame size")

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
            _check_dims(w, h, limits, "the video")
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
                    _check_dims(frame.width, frame.height, limits, "a decoded frame")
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
            w, h, pix, alpha = fr.width, fr.height, fr.format.name, _has_alpha_fmt(fr.format)
        else:
            cc = self.stream.codec_context
            w, h, pix = cc.width, cc.height, cc.pix_fmt or ""
            alpha = self.decoder is not cc or (bool(pix) and _has_alpha_fmt(av.VideoFormat(pix)))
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
def _opened(path: str | os.PathLike[str], limits: VideoLimits) -> Iterator[_Opened]:
    v = _Opened(path, limits)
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
    with _opened(path, limits) as v:
        if decode_first_frame:
            v.first()
        return v.info()


# ----------------------------------------------------------------------------------------------
# Reading frames
# ----------------------------------------------------------------------------------------------


def _output_size(w: int, h: int, max_output_side: int | None) -> tuple[int, int]:
    if max_output_side is None or max(w, h) <= max_output_side:
        return w, h
    s = max_output_side / max(w, h)
    return max(1, round(w * s)), max(1, round(h * s))


def _convert(frame: av.VideoFrame, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray | None]:
    """RGB uint8 [H,W,3] and alpha uint8 [H,W] (or None) at ``size`` (area-averaged when smaller)."""
    alpha = _has_alpha_fmt(frame.format)
    kw: dict[str, object] = {"format": "rgba" if alpha else "rgb24"}
    if (frame.width, frame.height) != size:
        kw.update(width=size[0], height=size[1], interpolation="AREA")
    if frame.color_range:
        kw["src_color_range"] = frame.color_range
    arr = frame.to_ndarray(**kw)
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

    with _opened(path, limits) as v:
        v.first()
        info = v.info()
        size = _output_size(info.width, info.height, max_output_side)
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
            rgb[k], a = _convert(frame, size)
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


def _pick_first(v: _Opened, n: int, start_s: float) -> tuple[list, None]:
    chosen = []
    for item in v.frames():
        if item[1] < start_s - _EPS_T:
            continue
        chosen.append(item)
        if len(chosen) == n:
            break
    return chosen, None


def _pick_span(v: _Opened, n: int, start_s: float, span_s: float) -> tuple[list, np.ndarray]:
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


# ----------------------------------------------------------------------------------------------
# Segmentation
# ----------------------------------------------------------------------------------------------

#: Rec. 709 luma weights, applied to decoded sRGB values / 255 (the dev clips' mask rule).
REC709 = np.array([0.2126, 0.7152, 0.0722], np.float64)
#: Mean subject area (fraction of the frame) outside [MIN_AREA, MAX_AREA] raises ``no_foreground``.
MIN_AREA = 0.001
MAX_AREA = 0.95
#: Border ring used to estimate a uniform background: this fraction of the shorter side (>= 2 px).
BORDER_FRACTION = 0.02
#: The border is "uniform" when this share of its pixels lies within UNIFORM_TOL of their median.
UNIFORM_SHARE = 0.9
UNIFORM_TOL = 0.08
#: Background subtraction works at most at this resolution (longer side); masks are upsampled.
WORK_SIDE = 512
_CHUNK = 8  # frames per chunk in per-pixel passes, bounding float temporaries

Mode = Literal["auto", "alpha", "threshold", "chroma"]


def _luminance_masks(rgb: np.ndarray, threshold: float) -> np.ndarray:
    out = np.empty(rgb.shape[:3], np.float32)
    for i in range(0, rgb.shape[0], _CHUNK):
        lum = (rgb[i : i + _CHUNK] / 255.0) @ REC709
        out[i : i + _CHUNK] = lum > threshold
    return out


def _distance(rgb: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Euclidean RGB distance to ``ref`` ([3] or [H,W,3], 0..255), normalised to [0, 1]."""
    out = np.empty(rgb.shape[:3], np.float32)
    ref = np.asarray(ref, np.float32)
    for i in range(0, rgb.shape[0], _CHUNK):
        d = rgb[i : i + _CHUNK].astype(np.float32) - ref
        out[i : i + _CHUNK] = np.sqrt(np.einsum("...c,...c->...", d, d))
    out *= np.float32(1.0 / (255.0 * math.sqrt(3.0)))
    return out


def _ramp(d: np.ndarray, tol: float) -> np.ndarray:
    """Soft mask: 0 below tol/2, 1 above 3·tol/2, linear between (so mask >= 0.5 <=> d >= tol)."""
    return np.clip((d - 0.5 * tol) / tol, 0.0, 1.0, out=np.empty_like(d)).astype(np.float32, copy=False)


def _border_pixels(rgb: np.ndarray) -> np.ndarray:
    """Pixels [N,3] of the border ring of (up to 16 evenly spaced) frames."""
    T, H, W, _ = rgb.shape
    b = max(2, round(BORDER_FRACTION * min(H, W)))
    sel = rgb[np.unique(np.linspace(0, T - 1, min(T, 16)).round().astype(int))]
    parts = [sel[:, :b], sel[:, -b:], sel[:, b:-b, :b], sel[:, b:-b, -b:]]
    return np.concatenate([p.reshape(-1, 3) for p in parts])


def _uniform_background(rgb: np.ndarray) -> np.ndarray | None:
    """The median border colour [3] (0..255) when the border is uniform, else None."""
    px = _border_pixels(rgb).astype(np.float32)
    key = np.median(px, axis=0)
    d = np.linalg.norm(px - key, axis=1) / (255.0 * math.sqrt(3.0))
    return key if np.mean(d <= UNIFORM_TOL) >= UNIFORM_SHARE else None


def _push_pull(img: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill unknown pixels of img [H,W,C] smoothly from known ones (pyramid push-pull)."""
    levels = [(img * known[..., None], known.astype(np.float64))]
    while max(levels[-1][1].shape) > 1:
        a, w = levels[-1]
        H, W = w.shape
        H2, W2 = (H + 1) // 2, (W + 1) // 2
        pa = np.zeros((H2 * 2, W2 * 2, a.shape[2]))
        pw = np.zeros((H2 * 2, W2 * 2))
        pa[:H, :W], pw[:H, :W] = a, w
        levels.append((pa.reshape(H2, 2, W2, 2, -1).sum((1, 3)), pw.reshape(H2, 2, W2, 2).sum((1, 3))))
    cur = None
    for a, w in reversed(levels):
        col = a / np.maximum(w, 1e-12)[..., None]
        if cur is not None:
            H, W = w.shape
            zoom = (H / cur.shape[0], W / cur.shape[1], 1)
            up = ndi.zoom(cur, zoom, order=1, mode="nearest", grid_mode=True)
            conf = np.clip(w, 0.0, 1.0)[..., None]
            col = conf * col + (1.0 - conf) * up[:H, :W]
        cur = col
    return cur


def _block_mean(rgb: np.ndarray, f: int) -> np.ndarray:
    T, H, W, C = rgb.shape
    H2, W2 = H // f, W // f
    x = rgb[:, : H2 * f, : W2 * f].reshape(T, H2, f, W2, f, C).mean((2, 4), dtype=np.float32)
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def _background_subtraction(rgb: np.ndarray, tol: float, warnings: list[str]) -> np.ndarray:
    """Masks for a static camera: temporal median background, repaired where the subject stays.

    The median of each pixel over time is the background wherever the subject is absent most of
    the time. Where the subject stays put (a walk in place), the median shows the subject; such
    pixels lie inside the envelope of everything that moved (closed, holes filled). Inside it the
    background is re-estimated by push-pull interpolation from outside, and used wherever the
    median disagrees with that estimate.
    """
    T, H, W, _ = rgb.shape
    f = max(1, math.ceil(max(H, W) / WORK_SIDE))
    work = _block_mean(rgb, f) if f > 1 else rgb
    Tw, h, w, _ = work.shape
    sel = work[np.unique(np.linspace(0, Tw - 1, min(Tw, 64)).round().astype(int))]
    med = np.median(sel, axis=0).astype(np.float32)
    r = max(1, round(min(h, w) / 80))
    # 3×3 openings frame by frame (separable min/max filters) drop isolated noisy pixels
    moving = (_distance(work, med) > tol).view(np.uint8)
    ever = ndi.maximum_filter(ndi.minimum_filter(moving, size=(1, 3, 3)), size=(1, 3, 3)).any(0)
    if not ever.any():
        warnings.append("nothing moves: background subtraction needs a moving subject or a plain backdrop")
    envelope = ndi.binary_fill_holes(ndi.binary_closing(ever, iterations=r * 4, border_value=0))
    envelope = ndi.binary_dilation(envelope, iterations=r)
    bg = med
    if envelope.any() and not envelope.all():
        fill = _push_pull(med.astype(np.float64), ~envelope).astype(np.float32)
        off = np.linalg.norm(med - fill, axis=-1) / (255.0 * math.sqrt(3.0)) > tol
        bg = np.where((envelope & off)[..., None], fill, med)
    elif envelope.all():
        warnings.append("the moving region covers the whole frame (moving camera?)")
    masks = _ramp(_distance(work, bg), tol)
    # keep soft values only near a 3×3-opened core: the opening, then a 3×3 dilation (= one 5×5 max)
    core = ndi.minimum_filter((masks >= 0.5).view(np.uint8), size=(1, 3, 3))
    masks *= ndi.maximum_filter(core, size=(1, 5, 5))
    if f > 1:
        up = np.empty((T, H, W), np.float32)
        for i in range(T):
            z = ndi.zoom(masks[i], (H / h, W / w), order=1, grid_mode=True, mode="nearest")
            up[i] = np.clip(z, 0.0, 1.0)
        masks = up
    return masks


def segment(
    frames: VideoFrames,
    mode: Mode = "auto",
    *,
    chroma_rgb: tuple[int, int, int] | None = None,
    threshold: float = 0.05,
    tolerance: float = 0.1,
    check: bool = True,
) -> Segmentation:
    """Segment the subject of every frame into a float mask in [0, 1] (1 = subject).

    Modes:
    - ``alpha``: the decoded alpha channel.
    - ``threshold``: Rec. 709 luminance of the decoded sRGB values / 255 > ``threshold`` (black
      background, the official code's rule and the dev clips' ground truth); masks are 0 or 1.
    - ``chroma``: distance to ``chroma_rgb`` (0..255), as Euclidean RGB distance / (255·√3), soft
      ramp around ``tolerance`` (mask >= 0.5 where the distance >= ``tolerance``).
    - ``auto``: ``alpha`` when the frames carry non-opaque alpha; else, when the border ring is
      uniform (≥ 90 % of its pixels within 0.08 of its median colour): ``threshold`` if that colour
      is black (luminance ≤ 0.02), else ``uniform_background`` (chroma keyed on it); else
      ``background_subtraction`` for a static camera (temporal median, repaired where the subject
      stays; needs motion), with the same ramp at ``tolerance / 2``.

    ``check``: raise ``no_foreground`` (empty / tiny / fills_frame) when the mean area is outside
    [MIN_AREA, MAX_AREA] or no pixel reaches 0.5 in any frame.
    """
    rgb = frames.rgb
    if not 0.0 < threshold < 1.0:
        raise InvalidParameters("threshold", "threshold must be in (0, 1)")
    if not 0.0 < tolerance < 1.0:
        raise InvalidParameters("threshold", "tolerance must be in (0, 1)")
    warnings: list[str] = []
    key: tuple[int, int, int] | None = None
    if mode == "alpha":
        if frames.alpha is None:
            raise InvalidParameters("no_alpha_channel", "mode 'alpha' needs a video with an alpha channel")
        masks, method = np.clip(frames.alpha, 0.0, 1.0).astype(np.float32), "alpha"
    elif mode == "threshold":
        masks, method = _luminance_masks(rgb, threshold), "threshold"
    elif mode == "chroma":
        if chroma_rgb is None or len(chroma_rgb) != 3 or not all(0 <= int(c) <= 255 for c in chroma_rgb):
            raise InvalidParameters("chroma_rgb", "mode 'chroma' needs chroma_rgb = (r, g, b) in 0..255")
        key = tuple(int(c) for c in chroma_rgb)
        masks, method = _ramp(_distance(rgb, np.array(key)), tolerance), "chroma"
    elif mode == "auto":
        if frames.alpha is not None and float(frames.alpha.min()) < 1.0:
            masks, method = np.clip(frames.alpha, 0.0, 1.0).astype(np.float32), "alpha"
        else:
            bg = _uniform_background(rgb)
            if bg is not None and float(bg @ REC709) / 255.0 <= 0.02:
                masks, method = _luminance_masks(rgb, threshold), "threshold"
            elif bg is not None:
                key = tuple(int(round(c)) for c in bg)
                masks, method = _ramp(_distance(rgb, bg), tolerance), "uniform_background"
            else:
                masks = _background_subtraction(rgb, tolerance / 2, warnings)
                method = "background_subtraction"
    else:
        raise InvalidParameters("mode", f"unknown segmentation mode {mode!r}")

    seg = _assess(masks, method, key, warnings)
    if check:
        _check_foreground(seg)
    return seg


def _assess(masks: np.ndarray, method: str, key, warnings: list[str]) -> Segmentation:
    T = masks.shape[0]
    area = masks.reshape(T, -1).mean(1, dtype=np.float64)
    binary = masks >= 0.5
    edge = binary[:, 0].any(1) | binary[:, -1].any(1) | binary[:, :, 0].any(1) | binary[:, :, -1].any(1)
    ious = []
    for i in range(T - 1):
        union = np.count_nonzero(binary[i] | binary[i + 1])
        ious.append(np.count_nonzero(binary[i] & binary[i + 1]) / union if union else 1.0)
    seg = Segmentation(
        masks=masks,
        method=method,
        area=area,
        edge_contact=float(edge.mean()),
        temporal_iou=float(np.mean(ious)) if ious else 1.0,
        background_rgb=key,
        warnings=warnings,
    )
    empty = int(np.count_nonzero(~binary.reshape(T, -1).any(1)))
    if empty and empty < T:
        warnings.append(f"{empty} of {T} frames have no subject")
    if seg.edge_contact > 0:
        warnings.append(f"the subject touches the frame border in {int(edge.sum())} of {T} frames")
    return seg


def _check_foreground(seg: Segmentation) -> None:
    mean_area = float(seg.area.mean())
    details = {"mean_area": mean_area, "method": seg.method}
    if not (seg.masks >= 0.5).any():
        raise NoForeground("empty", f"no subject found ({seg.method})", **details)
    if mean_area < MIN_AREA:
        msg = f"the subject covers {mean_area:.4%} of the frame (< {MIN_AREA:.1%})"
        raise NoForeground("tiny", msg, **details)
    if mean_area > MAX_AREA:
        raise NoForeground(
            "fills_frame",
            f"the subject covers {mean_area:.1%} of the frame (> {MAX_AREA:.0%}): no background found",
            **details,
        )
