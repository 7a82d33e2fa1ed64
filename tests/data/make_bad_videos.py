"""Generate the video test corpus deterministically (run from anywhere; needs PyAV).

    .venv/bin/python tests/data/make_bad_videos.py

Writes:
- ``tests/data/bad/video_*`` and ``tests/data/bad/video_cases.json``: files that must be refused,
  each mapped to the error ``code``/``reason`` that ``worker.video`` gives and the ``stage`` that
  first gives it (``probe`` = :func:`probe_video`, ``read`` = only :func:`read_frames`, which
  decodes every frame it is asked for).
- ``tests/data/video/*``: tiny good videos (a white square moving over black, or over
  transparency) used to test decoding, timestamps and alpha.

Same PyAV/FFmpeg build → same bytes (bit-exact flags, single-threaded encoders, seeded noise).
"""

from __future__ import annotations

import json
import random
import struct
import zlib
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

HERE = Path(__file__).resolve().parent
BAD = HERE / "bad"
GOOD = HERE / "video"
BITEXACT = {"fflags": "+bitexact"}


# ----------------------------------------------------------------------------------------------
# Frame content
# ----------------------------------------------------------------------------------------------


def square_frame(i: int, w: int, h: int, alpha: bool = False) -> np.ndarray:
    """A 16×16 white square moving 2 px right per frame, on black (or transparent) ground."""
    img = np.zeros((h, w, 4 if alpha else 3), np.uint8)
    x = 4 + (2 * i) % max(1, w - 24)
    y = (h - 16) // 2
    img[y : y + 16, x : x + 16, :3] = 255
    if alpha:
        img[y : y + 16, x : x + 16, 3] = 255
    return img


def encode(
    path: Path,
    codec: str,
    n: int,
    rate: int,
    w: int = 64,
    h: int = 48,
    pix_fmt: str = "yuv420p",
    fmt: str | None = None,
    options: dict[str, str] | None = None,
    container_options: dict[str, str] | None = None,
    alpha: bool = False,
    pts_ms: list[int] | None = None,
) -> None:
    """Encode ``n`` square frames into ``path``; ``pts_ms`` gives variable timestamps (ms)."""
    c = av.open(str(path), "w", format=fmt, options={**BITEXACT, **(container_options or {})})
    s = c.add_stream(codec, rate=rate)
    s.width, s.height, s.pix_fmt = w, h, pix_fmt
    s.codec_context.thread_count = 1
    s.options = {"flags": "+bitexact", **(options or {})}
    if pts_ms is not None:
        s.codec_context.time_base = Fraction(1, 1000)
        s.time_base = Fraction(1, 1000)
    for i in range(n):
        img = square_frame(i, w, h, alpha)
        frame = av.VideoFrame.from_ndarray(img, format="rgba" if alpha else "rgb24")
        if pts_ms is not None:
            frame.pts, frame.time_base = pts_ms[i], Fraction(1, 1000)
        for p in s.encode(frame.reformat(format=pix_fmt) if codec == "gif" else frame):
            c.mux(p)
    for p in s.encode():
        c.mux(p)
    c.close()


# ----------------------------------------------------------------------------------------------
# Good videos
# ----------------------------------------------------------------------------------------------


def make_good() -> None:
    GOOD.mkdir(exist_ok=True)
    x264 = {"preset": "medium", "crf": "20", "bframes": "2", "threads": "1"}
    encode(GOOD / "square_24fps.mp4", "libx264", 24, 24, options=x264)
    encode(GOOD / "square_60fps.mp4", "libx264", 30, 60, options=x264)
    encode(GOOD / "square.mov", "mjpeg", 20, 25, pix_fmt="yuvj420p", fmt="mov")
    encode(GOOD / "square.gif", "gif", 10, 10, pix_fmt="rgb8")
    encode(
        GOOD / "square_alpha_vp9.webm",
        "libvpx-vp9",
        12,
        12,
        pix_fmt="yuva420p",
        alpha=True,
        options={"auto-alt-ref": "0", "row-mt": "0", "threads": "1", "lossless": "1"},
    )
    encode(
        GOOD / "square_vfr.mp4",
        "mpeg4",
        8,
        25,
        options={"qscale": "3"},
        pts_ms=[0, 40, 120, 160, 300, 333, 500, 700],
    )


# ----------------------------------------------------------------------------------------------
# Bad videos
# ----------------------------------------------------------------------------------------------


def _boxes(b: bytes, start: int, end: int):
    off = start
    while off + 8 <= end:
        size, typ = struct.unpack_from(">I4s", b, off)
        if size < 8:
            return
        yield typ, off, size
        off += size


def patch_mov_size(data: bytes, width: int, height: int) -> bytes:
    """Rewrite the frame size in every tkhd (16.16) and visual stsd entry of a .mov/.mp4."""
    b = bytearray(data)
    stack = [(0, len(b))]
    while stack:
        start, end = stack.pop()
        for typ, off, size in _boxes(b, start, end):
            if typ in (b"moov", b"trak", b"mdia", b"minf", b"stbl"):
                stack.append((off + 8, off + size))
            elif typ == b"tkhd":
                struct.pack_into(">II", b, off + size - 8, width << 16, height << 16)
            elif typ == b"stsd":
                for _, eoff, _ in _boxes(b, off + 16, off + size):
                    struct.pack_into(">HH", b, eoff + 32, width, height)
    return bytes(b)


def patch_webm_size(data: bytes, old: int, new: int) -> bytes:
    """Rewrite 2-byte PixelWidth (B0) / PixelHeight (BA) elements equal to ``old``."""
    b = data
    for eid in (0xB0, 0xBA):
        pat = bytes([eid, 0x82]) + old.to_bytes(2, "big")
        assert b.count(pat) == 1, f"element {eid:#x} not found exactly once"
        b = b.replace(pat, bytes([eid, 0x82]) + new.to_bytes(2, "big"))
    return b


def tiny_png() -> bytes:
    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))

    raw = b"".join(b"\0" + b"\x80\x80\x80" * 4 for _ in range(4))
    ihdr = struct.pack(">IIBBBBB", 4, 4, 8, 2, 0, 0, 0)
    idat = chunk(b"IDAT", zlib.compress(raw, 9))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + idat + chunk(b"IEND", b"")


def make_bad(tmp: Path) -> dict[str, dict[str, str]]:
    BAD.mkdir(exist_ok=True)
    cases: dict[str, dict[str, str]] = {}

    def case(name: str, data: bytes, code: str, reason: str, stage: str = "probe", **as_input: str) -> None:
        (BAD / name).write_bytes(data)
        cases[name] = {"code": code, "reason": reason, "stage": stage}
        if as_input:  # what a job (pipeline, service) answers when it reads the file as its "video" input
            cases[name]["as_input"] = {k.rstrip("_"): v for k, v in as_input.items()}

    case("video_empty.mp4", b"", "unsupported_media_type", "empty_file")
    case(
        "video_text.mp4",
        b"This is not a video, only text named .mp4.\n" * 20,
        "unsupported_media_type",
        "unrecognized_format",
    )
    rnd = random.Random(20240601).randbytes(4096)
    case("video_random.webm", rnd, "unsupported_media_type", "unrecognized_format")
    # Not a video for the video reader; a job takes a PNG as a still image (pose retargeting): this one,
    # 4×4 of uniform grey, has no subject.
    case("video_png_image.mp4", tiny_png(), "unsupported_media_type", "unrecognized_format",
         code_="no_foreground", reason_="empty")

    # Audio only: AAC in MP4.
    p = tmp / "audio.mp4"
    c = av.open(str(p), "w", options=BITEXACT)
    s = c.add_stream("aac", rate=8000)
    s.layout = "mono"
    s.options = {"flags": "+bitexact"}
    for i in range(4):
        t = np.arange(1024) + 1024 * i
        samples = (0.1 * np.sin(t / 5.0))[None].astype(np.float32)
        fr = av.AudioFrame.from_ndarray(samples, format="fltp", layout="mono")
        fr.sample_rate, fr.pts = 8000, 1024 * i
        for pk in s.encode(fr):
            c.mux(pk)
    for pk in s.encode():
        c.mux(pk)
    c.close()
    case("video_audio_only.mp4", p.read_bytes(), "invalid_video", "no_video_stream")

    # A video track without samples: fragmented MP4 with an empty moov and no fragments.
    for name, fmt, codec, opts in [
        ("video_zero_frames.mp4", "mp4", "mpeg4", {"movflags": "frag_keyframe+empty_moov"}),
        ("video_zero_frames.webm", "webm", "libvpx-vp9", {}),
    ]:
        p = tmp / name
        c = av.open(str(p), "w", format=fmt, options={**BITEXACT, **opts})
        s = c.add_stream(codec, rate=24)
        s.width, s.height, s.pix_fmt = 32, 32, "yuv420p"
        s.options = {"flags": "+bitexact"}
        c.start_encoding()
        c.close()
        reason = "no_frames" if fmt == "mp4" else "corrupt_container"
        case(name, p.read_bytes(), "invalid_video", reason)

    # Header claiming 20000×20000: raw RGB in MOV (no codec header to contradict the container),
    # and VP9 in WebM with PixelWidth/PixelHeight patched.
    p = tmp / "raw.mov"
    encode(p, "rawvideo", 2, 10, w=16, h=16, pix_fmt="rgb24", fmt="mov")
    huge = patch_mov_size(p.read_bytes(), 20000, 20000)
    case("video_huge_header.mov", huge, "video_too_long", "too_many_pixels")
    p = tmp / "big.webm"
    encode(p, "libvpx-vp9", 1, 10, w=256, h=256, options={"threads": "1", "row-mt": "0"})
    huge = patch_webm_size(p.read_bytes(), 256, 20000)
    case("video_huge_header.webm", huge, "video_too_long", "too_many_pixels")

    # Corrupt MP4s from one valid file (moov at the end): cut in half, the moov dropped, and
    # (moov first) 256 random bytes written over the middle of the media data.
    p = tmp / "good.mp4"
    encode(p, "mpeg4", 48, 24, options={"qscale": "4"})
    good = p.read_bytes()
    case("video_truncated.mp4", good[: len(good) // 2], "invalid_video", "truncated")
    moov = good.find(b"moov") - 4
    case("video_no_moov.mp4", good[:moov], "invalid_video", "corrupt_container")
    p = tmp / "fast.mp4"
    encode(p, "mpeg4", 48, 24, options={"qscale": "4"}, container_options={"movflags": "faststart"})
    fast = bytearray(p.read_bytes())
    mdat = fast.find(b"mdat")
    mid = mdat + (len(fast) - mdat) // 2
    fast[mid : mid + 256] = random.Random(7).randbytes(256)
    case("video_garbled.mp4", bytes(fast), "invalid_video", "decode_error", stage="read")

    # WebM cut in half (the Segment's size says more).
    p = tmp / "cut.webm"
    encode(p, "libvpx-vp9", 24, 24, options={"threads": "1", "row-mt": "0"})
    webm = p.read_bytes()
    case("video_truncated.webm", webm[: len(webm) // 2], "invalid_video", "truncated")

    # GIF cut in the middle of its first image.
    p = tmp / "g.gif"
    encode(p, "gif", 6, 10, w=32, h=32, pix_fmt="rgb8")
    gif = p.read_bytes()
    case("video_truncated.gif", gif[: len(gif) // 4], "invalid_video", "decode_error")

    # Two video streams.
    p = tmp / "two.mp4"
    c = av.open(str(p), "w", options=BITEXACT)
    streams = [c.add_stream("mpeg4", rate=24) for _ in range(2)]
    for s in streams:
        s.width, s.height, s.pix_fmt = 32, 32, "yuv420p"
        s.options = {"flags": "+bitexact"}
    for i in range(5):
        for s in streams:
            for pk in s.encode(av.VideoFrame.from_ndarray(square_frame(i, 32, 32), format="rgb24")):
                c.mux(pk)
    for s in streams:
        for pk in s.encode():
            c.mux(pk)
    c.close()
    case("video_two_streams.mp4", p.read_bytes(), "invalid_video", "multiple_video_streams")

    # 61 s at 1 fps: over the 60 s default limit.
    p = tmp / "long.mp4"
    encode(p, "mpeg4", 61, 1, w=16, h=16, options={"qscale": "10"})
    case("video_too_long.mp4", p.read_bytes(), "video_too_long", "too_long")
    return cases


def main() -> None:
    import tempfile

    make_good()
    with tempfile.TemporaryDirectory() as d:
        cases = make_bad(Path(d))
    (BAD / "video_cases.json").write_text(json.dumps(cases, indent=2, sort_keys=True) + "\n")
    for name in sorted(cases):
        size = (BAD / name).stat().st_size
        assert size < 200_000, name
        print(f"{name:28s} {size:7d} B  {cases[name]['code']}/{cases[name]['reason']}")
    total = sum(p.stat().st_size for p in GOOD.iterdir())
    print(f"good videos: {sorted(p.name for p in GOOD.iterdir())}, {total} B")


if __name__ == "__main__":
    main()
