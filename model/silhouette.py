"""Silhouette rendering and framing: the model's video input (DESIGN.md §3).

- :func:`render_silhouettes` rasterises binary coverage masks of a vertex sequence for a
  :class:`~model.camera.Camera` with a numba scanline rasteriser (parallel over frames).
  Coverage rule: pixel (i, j) is 1 when its centre ``(j + 0.5, i + 0.5)`` lies inside or on the
  edge of any triangle (both faces count: a silhouette has no back faces). Triangles reaching
  behind the camera are clipped against the near plane; off-screen parts are skipped.
- :func:`render_silhouettes_reference` is an independent, slow numpy edge-function rasteriser
  with the same coverage rule, kept as a cross-check for tests and the benchmark.
- :func:`frame` is the one framing code path, shared by rendered training data and user videos.
- :func:`render_framed_silhouettes` is the training-data recipe: fit the camera, render at
  ``oversample x S`` and frame down to ``S x S`` (so rendered masks get the same area-averaged
  edges as a framed user video).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from model.camera import Camera, fit_camera

#: A pixel is foreground for the framing box when its mask value exceeds this.
FOREGROUND_THRESHOLD = 0.5
#: Default margin of the framing box around the union bounding box (DESIGN.md §3).
FRAME_MARGIN = 1.2
#: Default supersampling factor of :func:`render_framed_silhouettes`.
OVERSAMPLE = 4


# --------------------------------------------------------------------------------------------
# Numba scanline rasteriser
# --------------------------------------------------------------------------------------------
@numba.njit(cache=True)
def _fill_triangle(buf, x0, y0, x1, y1, x2, y2):
    """OR into ``buf`` [H,W] (uint8) the pixels whose centres lie in the triangle (pixel coords).

    Edge functions at every pixel centre of the clamped bounding box; the stores are branchless
    (``|=`` of the test) because the inside/outside outcome of these tiny loops is unpredictable.
    """
    H, W = buf.shape
    # clamp before converting so far off-screen coordinates cannot overflow the integers
    ymin = max(min(y0, y1, y2), -1.0)
    ymax = min(max(y0, y1, y2), H + 1.0)
    xmin = max(min(x0, x1, x2), -1.0)
    xmax = min(max(x0, x1, x2), W + 1.0)
    # rows / columns whose centres fall inside the bounding box
    i_lo = max(int(np.ceil(ymin - 0.5)), 0)
    i_hi = min(int(np.floor(ymax - 0.5)), H - 1)
    j_lo = max(int(np.ceil(xmin - 0.5)), 0)
    j_hi = min(int(np.floor(xmax - 0.5)), W - 1)
    if i_lo > i_hi or j_lo > j_hi:
        return
    area2 = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    if area2 == 0.0:
        return
    if area2 < 0.0:  # make the vertex order positive so that "inside" means every edge >= 0
        x1, y1, x2, y2 = x2, y2, x1, y1
    # edge a -> b: E(x, y) = (bx - ax)(y - ay) - (by - ay)(x - ax) = A x + B y + C >= 0 inside
    A0 = y0 - y1
    B0 = x1 - x0
    C0 = -B0 * y0 - A0 * x0
    A1 = y1 - y2
    B1 = x2 - x1
    C1 = -B1 * y1 - A1 * x1
    A2 = y2 - y0
    B2 = x0 - x2
    C2 = -B2 * y2 - A2 * x2
    for i in range(i_lo, i_hi + 1):
        y = i + 0.5
        e0 = B0 * y + C0
        e1 = B1 * y + C1
        e2 = B2 * y + C2
        for j in range(j_lo, j_hi + 1):
            x = j + 0.5
            buf[i, j] |= (A0 * x + e0 >= 0.0) & (A1 * x + e1 >= 0.0) & (A2 * x + e2 >= 0.0)


@numba.njit(cache=True)
def _render_frame(buf, verts, faces, R, pos, fx, fy, cx, cy, near):
    """Rasterise one frame ``verts`` [N,3] into ``buf`` [H,W] uint8 (zeroed by the caller)."""
    N = verts.shape[0]
    cam = np.empty((N, 3))  # camera coordinates
    uv = np.empty((N, 2))  # pixel coordinates, valid where depth > near
    for n in range(N):
        px = verts[n, 0] - pos[0]
        py = verts[n, 1] - pos[1]
        pz = verts[n, 2] - pos[2]
        xc = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz
        yc = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz
        zc = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz
        cam[n, 0] = xc
        cam[n, 1] = yc
        cam[n, 2] = zc
        d = -zc
        if d > near:
            uv[n, 0] = cx + fx * xc / d
            uv[n, 1] = cy - fy * yc / d
    poly = np.empty((4, 3))  # a triangle clipped by one plane has at most 4 vertices
    puv = np.empty((4, 2))
    for f in range(faces.shape[0]):
        a = faces[f, 0]
        b = faces[f, 1]
        c = faces[f, 2]
        ina = -cam[a, 2] > near
        inb = -cam[b, 2] > near
        inc = -cam[c, 2] > near
        if ina and inb and inc:
            _fill_triangle(buf, uv[a, 0], uv[a, 1], uv[b, 0], uv[b, 1], uv[c, 0], uv[c, 1])
            continue
        if not (ina or inb or inc):
            continue
        # Sutherland-Hodgman against the near plane (depth = near), in camera space
        m = 0
        idx = (a, b, c)
        for k in range(3):
            p = idx[k]
            q = idx[(k + 1) % 3]
            dp = -cam[p, 2] - near
            dq = -cam[q, 2] - near
            if dp > 0.0:
                poly[m, 0] = cam[p, 0]
                poly[m, 1] = cam[p, 1]
                poly[m, 2] = cam[p, 2]
                m += 1
            if (dp > 0.0) != (dq > 0.0):
                t = dp / (dp - dq)
                for e in range(3):
                    poly[m, e] = cam[p, e] + t * (cam[q, e] - cam[p, e])
                m += 1
        for k in range(m):
            d = max(-poly[k, 2], near)
            puv[k, 0] = cx + fx * poly[k, 0] / d
            puv[k, 1] = cy - fy * poly[k, 1] / d
        for k in range(1, m - 1):
            _fill_triangle(buf, puv[0, 0], puv[0, 1], puv[k, 0], puv[k, 1], puv[k + 1, 0], puv[k + 1, 1])


@numba.njit(parallel=True, cache=True)
def rasterise_sequence(out, seq, faces, R, pos, fx, fy, cx, cy, near):
    """Rasterise every frame of ``seq`` [T,N,3] into ``out`` [T,H,W] float32, frames in parallel."""
    H, W = out.shape[1], out.shape[2]
    for t in numba.prange(seq.shape[0]):
        buf = np.zeros((H, W), dtype=np.uint8)
        _render_frame(buf, seq[t], faces, R, pos, fx, fy, cx, cy, near)
        frame_out = out[t]
        for i in range(H):
            for j in range(W):
                frame_out[i, j] = buf[i, j]


def _check_inputs(seq: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(seq, dtype=np.float64)
    if s.ndim == 2:
        s = s[None]
    if s.ndim != 3 or s.shape[-1] != 3:
        raise ValueError(f"seq must be [T,N,3], got shape {np.shape(seq)}")
    if not np.isfinite(s).all():
        raise ValueError("seq contains non-finite coordinates")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be [F,3], got shape {f.shape}")
    f = f.astype(np.int64)
    if f.size and (f.min() < 0 or f.max() >= s.shape[1]):
        raise ValueError("faces index vertices outside seq")
    return np.ascontiguousarray(s), np.ascontiguousarray(f)


def render_silhouettes(
    seq: np.ndarray, faces: np.ndarray, camera: Camera, size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Binary silhouettes of ``seq`` [T,N,3] (or [N,3]) with ``faces`` [F,3] -> float32 [T,H,W].

    ``size = (H, W)`` overrides the camera's resolution (same FOV). Runs on numba's thread pool
    (``numba.set_num_threads``), one frame per task; compiled code is cached on disk.
    """
    s, f = _check_inputs(seq, faces)
    cam = camera if size is None else camera.with_size(*size)
    fx, fy = cam.focal
    cx, cy = cam.principal_point
    out = np.empty((s.shape[0], cam.height, cam.width), dtype=np.float32)
    R = np.ascontiguousarray(cam.rotation(), dtype=np.float64)
    pos = np.asarray(cam.position, dtype=np.float64)
    rasterise_sequence(out, s, f, R, pos, fx, fy, cx, cy, cam.near)
    return out


# --------------------------------------------------------------------------------------------
# Cross-check renderer
# --------------------------------------------------------------------------------------------
def render_silhouettes_reference(
    seq: np.ndarray, faces: np.ndarray, camera: Camera, size: tuple[int, int] | None = None,
    chunk_pixels: int = 1 << 21,
) -> np.ndarray:
    """Slow, independent cross-check of :func:`render_silhouettes` (tests and benchmarks only).

    Vectorised numpy edge functions evaluated at every pixel centre of each triangle's bounding
    box. Triangles with a vertex at or behind the near plane are skipped (not clipped), so compare
    it with the main renderer only on scenes entirely in front of the camera.
    """
    s, f = _check_inputs(seq, faces)
    cam = camera if size is None else camera.with_size(*size)
    H, W = cam.height, cam.width
    out = np.zeros((s.shape[0], H, W), dtype=np.float32)
    for t in range(s.shape[0]):
        uv = cam.project(s[t])
        front = cam.depth(s[t]) > cam.near
        tri = uv[f[front[f].all(axis=1)]]  # [F',3,2]
        lo = tri.min(axis=1)
        hi = tri.max(axis=1)
        j0 = np.maximum(np.ceil(lo[:, 0] - 0.5), 0).astype(np.int64)
        j1 = np.minimum(np.floor(hi[:, 0] - 0.5), W - 1).astype(np.int64)
        i0 = np.maximum(np.ceil(lo[:, 1] - 0.5), 0).astype(np.int64)
        i1 = np.minimum(np.floor(hi[:, 1] - 0.5), H - 1).astype(np.int64)
        keep = (j1 >= j0) & (i1 >= i0)
        tri, j0, j1, i0, i1 = tri[keep], j0[keep], j1[keep], i0[keep], i1[keep]
        nx, ny = j1 - j0 + 1, i1 - i0 + 1
        order = np.argsort(nx * ny, kind="stable")
        nxs, nys = nx[order], ny[order]
        start = 0
        while start < order.size:  # chunks of similar-sized boxes, about chunk_pixels each
            cost = (np.maximum.accumulate(nxs[start:]) * np.maximum.accumulate(nys[start:])
                    * np.arange(1, order.size - start + 1))
            end = start + max(int(np.searchsorted(cost, chunk_pixels, side="right")), 1)
            sel = order[start:end]
            start = end
            gx = np.arange(nx[sel].max())
            gy = np.arange(ny[sel].max())
            jj = j0[sel, None, None] + gx[None, None, :]  # [C,1,X]
            ii = i0[sel, None, None] + gy[None, :, None]  # [C,Y,1]
            px = jj + 0.5
            py = ii + 0.5
            v = tri[sel]
            sides = []
            for a, b in ((0, 1), (1, 2), (2, 0)):
                ax, ay = v[:, a, 0, None, None], v[:, a, 1, None, None]
                bx, by = v[:, b, 0, None, None], v[:, b, 1, None, None]
                sides.append((bx - ax) * (py - ay) - (by - ay) * (px - ax))
            e = np.stack(sides)  # [3,C,Y,X]
            inside = (e >= 0).all(axis=0) | (e <= 0).all(axis=0)
            area = (v[:, 1, 0] - v[:, 0, 0]) * (v[:, 2, 1] - v[:, 0, 1]) - (
                v[:, 2, 0] - v[:, 0, 0]) * (v[:, 1, 1] - v[:, 0, 1])
            inside &= (area != 0)[:, None, None]
            inside &= (jj <= j1[sel, None, None]) & (ii <= i1[sel, None, None])
            c_idx, y_idx, x_idx = np.nonzero(inside)
            out[t, i0[sel][c_idx] + y_idx, j0[sel][c_idx] + x_idx] = 1.0
    return out


# --------------------------------------------------------------------------------------------
# Framing
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Framed:
    """Framed silhouettes and the square box they were cut from."""

    masks: np.ndarray  # [T,S,S] float32 in [0, 1]
    box: tuple[float, float, float]  # (x0, y0, side) in source pixels: columns x0..x0+side, rows y0..


def _area_weights(start: float, side: float, n_out: int, n_in: int) -> np.ndarray:
    """W [n_out, n_in]: output bin q covers [start + q·side/n_out, start + (q+1)·side/n_out);
    W[q, i] = |bin q ∩ [i, i+1)| / bin width (source pixels outside [0, n_in) count as 0)."""
    step = side / n_out
    edges = start + step * np.arange(n_out + 1, dtype=np.float64)
    px = np.arange(n_in, dtype=np.float64)
    overlap = np.minimum(edges[1:, None], px[None, :] + 1.0) - np.maximum(edges[:-1, None], px[None, :])
    return (np.clip(overlap, 0.0, None) / step).astype(np.float32)


def crop_and_resize(images: np.ndarray, box: tuple[float, float, float], size: int) -> np.ndarray:
    """Cut the square ``box = (x0, y0, side)`` out of ``images`` [T,H,W] (zero outside the image)
    and resize it to [T, size, size] by exact area averaging (two matrix products)."""
    x0, y0, side = (float(v) for v in box)
    if side <= 0 or size <= 0:
        raise ValueError("box side and size must be positive")
    imgs = np.asarray(images, dtype=np.float32)
    T, H, W = imgs.shape
    # only the source rows/columns the box overlaps take part
    r0, r1 = max(int(np.floor(y0)), 0), min(int(np.ceil(y0 + side)), H)
    c0, c1 = max(int(np.floor(x0)), 0), min(int(np.ceil(x0 + side)), W)
    if r0 >= r1 or c0 >= c1:
        return np.zeros((T, size, size), dtype=np.float32)
    Ay = _area_weights(y0 - r0, side, size, r1 - r0)  # [S, h]
    Ax = _area_weights(x0 - c0, side, size, c1 - c0)  # [S, w]
    sub = imgs[:, r0:r1, c0:c1]  # [T, h, w]
    out = np.matmul(Ay, np.matmul(sub, Ax.T))  # [T, S, S]
    return np.clip(out, 0.0, 1.0, out=out)


def frame(masks: np.ndarray, size: int, margin: float = FRAME_MARGIN) -> Framed:
    """Frame silhouettes ``masks`` [T,H,W] (float in [0, 1]) into [T, size, size] (DESIGN.md §3).

    The box is the union over frames of the bounding box of the pixels with mask > 0.5
    (:data:`FOREGROUND_THRESHOLD`), in pixel-edge coordinates (pixel (i, j) spans
    [j, j+1) x [i, i+1)); a square with the same centre and side = the larger side x ``margin``;
    cropped with zero padding outside the image and area-averaged to ``size x size``.
    Raises ``ValueError`` when no pixel is foreground (the worker reports ``no_foreground``).
    """
    m = np.asarray(masks, dtype=np.float32)
    if m.ndim != 3:
        raise ValueError(f"masks must be [T,H,W], got shape {m.shape}")
    fg = m > FOREGROUND_THRESHOLD
    rows = np.flatnonzero(fg.any(axis=(0, 2)))
    cols = np.flatnonzero(fg.any(axis=(0, 1)))
    if rows.size == 0:
        raise ValueError("no foreground: every mask value is <= 0.5")
    y_lo, y_hi = float(rows[0]), float(rows[-1] + 1)
    x_lo, x_hi = float(cols[0]), float(cols[-1] + 1)
    side = max(x_hi - x_lo, y_hi - y_lo) * float(margin)
    box = (0.5 * (x_lo + x_hi) - 0.5 * side, 0.5 * (y_lo + y_hi) - 0.5 * side, side)
    return Framed(masks=crop_and_resize(m, box, size), box=box)


def render_framed_silhouettes(
    seq: np.ndarray, faces: np.ndarray, size: int, oversample: int = OVERSAMPLE,
    yfov_deg: float = 40.0, fill: float = 0.8,
) -> Framed:
    """Training-data recipe: ``fit_camera`` at ``oversample·size`` pixels, render, then :func:`frame`.

    Rendering above the target size and framing down gives area-averaged (anti-aliased) edges,
    like a framed user video; the box of the result is in the oversampled render's pixels.
    """
    r = int(size) * int(oversample)
    cam = fit_camera(seq, yfov_deg=yfov_deg, fill=fill, size=(r, r))
    return frame(render_silhouettes(seq, faces, cam), size)


def silhouette_iou(a: np.ndarray, b: np.ndarray, threshold: float = FOREGROUND_THRESHOLD) -> np.ndarray:
    """Per-frame IoU of two mask stacks (T, H, W) binarised at ``threshold``; empty against empty counts as 1."""
    a = np.asarray(a) > threshold
    b = np.asarray(b) > threshold
    inter = (a & b).sum(axis=(-2, -1))
    union = (a | b).sum(axis=(-2, -1))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)
