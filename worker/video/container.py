"""Sniffing a video container from its first bytes and bounded parsing of the frame size its header claims.

Runs before FFmpeg sees the file, so a header claiming 20000×20000 is refused without decoding anything."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import BinaryIO

from worker.errors import VideoTooLong
from worker.video.types import VideoLimits

_BMFF_TOP = {b"ftyp", b"moov", b"mdat", b"wide", b"free", b"skip", b"pnot", b"styp", b"uuid"}
_STILL_BRANDS = {b"heic", b"heix", b"heim", b"heis", b"mif1", b"msf1", b"avif", b"avio"}
_EBML_MAGIC = b"\x1a\x45\xdf\xa3"
#: Bytes read from the start of a file to sniff its container.
SNIFF_BYTES = 64
_MOOV_PARSE_CAP = 32 << 20  # bytes of moov read into memory for the size check
_EBML_SCAN_BYTES = 1 << 20  # Matroska track headers sit in the first MiB in practice


def ftyp_brands(head: bytes) -> list[bytes]:
    """The brands of an ISO-BMFF file's leading ``ftyp`` box in ``head`` (its first bytes): the major brand, then
    the compatible brands that lie inside both the box and ``head``; [] when ``head`` does not start with one."""
    if len(head) < 12 or head[4:8] != b"ftyp":
        return []
    size = struct.unpack(">I", head[:4])[0]
    return [head[8:12]] + [head[i : i + 4] for i in range(16, min(size, len(head)) - 3, 4)]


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
        if first and set(ftyp_brands(hdr)[:1]) & _STILL_BRANDS:  # the major brand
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


def scan_header(f: BinaryIO, kind: str, file_size: int) -> _HeaderScan:
    """What the header of a ``kind`` container claims (frame sizes; truncated, corrupt, still), by bounded reads."""
    if kind == "mov":
        return _scan_bmff(f, file_size)
    if kind == "matroska":
        return _scan_matroska(f, file_size)
    f.seek(6)
    w, h = struct.unpack("<HH", f.read(4).ljust(4, b"\0"))
    return _HeaderScan(dims=[(w, h)])


def check_dims(w: int, h: int, limits: VideoLimits, where: str) -> None:
    """Raise ``video_too_long`` when a frame size (from a header or a decoded frame) is over ``limits``."""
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
