"""The numba kernels of :mod:`worker.meshopt`: the three stream decoders of EXT_meshopt_compression
(Appendix A of the extension). Each returns 0, or an error code when the stream is malformed; every read is
checked against the stream's end first (numba does not check bounds).

Kept apart so that reading a plain glTF (the service's upload check) does not import numba.
"""

from __future__ import annotations

import numba
import numpy as np


# ---------------------------------------------------------------------- attributes (Appendix A, mode 0)
@numba.njit(cache=True, nogil=True)
def vertex(data, count, stride, out):  # pragma: no cover - jit compiled
    n = data.shape[0]
    tail = max(stride, 32)
    if n < 1 + tail or data[0] != 0xA0:
        return 1
    end = n - tail  # attribute blocks lie in data[1:end]; the baseline element is data[n - stride:]
    prev = data[n - stride:].astype(np.int64)
    pos = 1
    block_max = min((8192 // stride) & ~15, 256)
    deltas = np.zeros(256, np.int64)
    start = 0
    while start < count:
        m = min(count - start, block_max)
        groups = (m + 15) // 16
        header_bytes = (groups + 3) // 4
        for k in range(stride):
            if pos + header_bytes > end:
                return 2
            hpos = pos
            pos += header_bytes
            for g in range(groups):
                mode = (np.int64(data[hpos + g // 4]) >> (2 * (g % 4))) & 3
                base = g * 16
                if mode == 0:
                    for j in range(16):
                        deltas[base + j] = 0
                elif mode == 3:
                    if pos + 16 > end:
                        return 2
                    for j in range(16):
                        deltas[base + j] = np.int64(data[pos + j])
                    pos += 16
                else:
                    bits = 2 if mode == 1 else 4
                    packed = 4 if mode == 1 else 8
                    if pos + packed > end:
                        return 2
                    extra = pos + packed
                    sentinel = (1 << bits) - 1
                    per_byte = 8 // bits
                    for j in range(16):
                        byte = np.int64(data[pos + j // per_byte])
                        shift = 8 - bits * (j % per_byte + 1)
                        v = (byte >> shift) & sentinel
                        if v == sentinel:
                            if extra >= end:
                                return 2
                            v = np.int64(data[extra])
                            extra += 1
                        deltas[base + j] = v
                    pos = extra
            for j in range(m):
                z = deltas[j]
                d = ((~(z >> 1)) & 0xFF) if z & 1 else (z >> 1)
                prev[k] = (prev[k] + d) & 0xFF
                out[(start + j) * stride + k] = np.uint8(prev[k])
        start += m
    if pos != end:
        return 3
    return 0


# ---------------------------------------------------------------------- triangles (Appendix A, mode 1)
@numba.njit(cache=True, nogil=True)
def _varint(data, pos, end):  # pragma: no cover - jit compiled
    """(value, next position) of an unsigned LEB128 at ``pos``; position -1 when it runs past ``end``."""
    v = np.int64(0)
    shift = 0
    while True:
        if pos >= end or shift > 28:
            return np.int64(0), -1
        b = np.int64(data[pos])
        pos += 1
        v |= (b & 0x7F) << shift
        shift += 7
        if b < 0x80:
            return v & 0xFFFFFFFF, pos


@numba.njit(cache=True, nogil=True)
def _explicit(data, pos, end, last):  # pragma: no cover - jit compiled
    """(index, next position) of an explicit index: a zigzag LEB128 delta from ``last`` (position -1: past end)."""
    v, pos = _varint(data, pos, end)
    if pos < 0:
        return last, -1
    delta = (-(v >> 1) - 1) if v & 1 else (v >> 1)
    return (last + delta) & 0xFFFFFFFF, pos


@numba.njit(cache=True, nogil=True)
def _pick(sel, nxt, verts, vo, data, dpos, aux, last):  # pragma: no cover - jit compiled
    """Index ``b`` or ``c`` of a 0xfY / 0xfe / 0xff triangle by its nibble: 0 the next new index, 1-14 the
    vertex FIFO, 15 an explicit index. Returns (index, nxt, dpos, last); dpos -1 when the data runs out."""
    if sel == 0:
        return nxt, nxt + 1, dpos, last
    if sel < 0xF:
        return verts[(vo - sel) & 15], nxt, dpos, last
    last, dpos = _explicit(data, dpos, aux, last)
    return last, nxt, dpos, last


@numba.njit(cache=True, nogil=True)
def _push_edge(edge_a, edge_b, eo, x, y):  # pragma: no cover - jit compiled
    edge_a[eo & 15] = x
    edge_b[eo & 15] = y
    return eo + 1


@numba.njit(cache=True, nogil=True)
def triangles(data, count, out):  # pragma: no cover - jit compiled
    n = data.shape[0]
    ntri = count // 3
    if n < 1 + ntri + 16 or data[0] != 0xE1:
        return 1
    aux = n - 16
    if data[aux + 14] != 0 or data[aux + 15] != 0:
        return 4
    for i in range(14):
        if (np.int64(data[aux + i]) >> 4) == 0xF or (np.int64(data[aux + i]) & 0xF) == 0xF:
            return 4
    edge_a = np.zeros(16, np.int64)
    edge_b = np.zeros(16, np.int64)
    verts = np.zeros(16, np.int64)
    eo = 0
    vo = 0
    nxt = 0
    last = 0
    dpos = 1 + ntri
    for t in range(ntri):
        code = np.int64(data[1 + t])
        hi = code >> 4
        lo = code & 0xF
        if hi < 0xF:
            a = edge_a[(eo - 1 - hi) & 15]
            b = edge_b[(eo - 1 - hi) & 15]
            if lo == 0:
                c = nxt
                nxt += 1
                verts[vo & 15] = c
                vo += 1
            elif lo < 0xD:
                c = verts[(vo - 1 - lo) & 15]
            elif lo < 0xF:
                c = (last - 1 if lo == 0xD else last + 1) & 0xFFFFFFFF
                last = c
                verts[vo & 15] = c
                vo += 1
            else:
                last, dpos = _explicit(data, dpos, aux, last)
                if dpos < 0:
                    return 2
                c = last
                verts[vo & 15] = c
                vo += 1
            eo = _push_edge(edge_a, edge_b, eo, c, b)
            eo = _push_edge(edge_a, edge_b, eo, a, c)
        else:
            if lo < 0xE:
                zw = np.int64(data[aux + lo])
                explicit_a = False
            else:
                if dpos >= aux:
                    return 2
                zw = np.int64(data[dpos])
                dpos += 1
                if zw == 0:
                    nxt = 0
                explicit_a = lo == 0xF
            z = zw >> 4
            w = zw & 0xF
            if explicit_a:
                last, dpos = _explicit(data, dpos, aux, last)
                if dpos < 0:
                    return 2
                a = last
            else:
                a = nxt
                nxt += 1
            b, nxt, dpos, last = _pick(z, nxt, verts, vo, data, dpos, aux, last)
            if dpos < 0:
                return 2
            c, nxt, dpos, last = _pick(w, nxt, verts, vo, data, dpos, aux, last)
            if dpos < 0:
                return 2
            eo = _push_edge(edge_a, edge_b, eo, b, a)
            eo = _push_edge(edge_a, edge_b, eo, c, b)
            eo = _push_edge(edge_a, edge_b, eo, a, c)
            verts[vo & 15] = a
            vo += 1
            if z == 0 or z == 0xF:
                verts[vo & 15] = b
                vo += 1
            if w == 0 or w == 0xF:
                verts[vo & 15] = c
                vo += 1
        out[3 * t] = a
        out[3 * t + 1] = b
        out[3 * t + 2] = c
    if dpos != aux:
        return 3
    return 0


# ---------------------------------------------------------------------- indices (Appendix A, mode 2)
@numba.njit(cache=True, nogil=True)
def indices(data, count, out):  # pragma: no cover - jit compiled
    n = data.shape[0]
    if n < 1 + 4 or data[0] != 0xD1:
        return 1
    end = n - 4
    last = np.zeros(2, np.int64)
    pos = 1
    for i in range(count):
        v, pos = _varint(data, pos, end)
        if pos < 0:
            return 2
        base = v & 1
        delta = (-(v >> 2) - 1) if v & 2 else (v >> 2)
        last[base] = (last[base] + delta) & 0xFFFFFFFF
        out[i] = last[base]
    if pos != end:
        return 3
    return 0
