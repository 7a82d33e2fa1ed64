"""Benchmark of silhouette rendering and framing (issue 2, part 4).

Prints the numba renderer's frames/s for a 10,000-face mesh at 256x256 (median of several runs,
after a warm-up, with 2 numba threads by default), its IoU against the numpy cross-check
renderer, and the cost of ``frame()``.

    .venv/bin/python bench/bench_silhouette.py [--frames 64] [--size 256] [--threads 2] [--runs 7]

Acceptance: >= 1,000 frames/s and IoU >= 0.999.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.camera import fit_camera  # noqa: E402
from model.silhouette import frame, render_silhouettes, render_silhouettes_reference  # noqa: E402


def torus_sequence(frames: int, n_major: int = 100, n_minor: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """A wobbling, tumbling torus: seq [T, n_major*n_minor, 3], faces [2*n_major*n_minor, 3]."""
    u = np.linspace(0.0, 2 * np.pi, n_major, endpoint=False)[:, None]
    v = np.linspace(0.0, 2 * np.pi, n_minor, endpoint=False)[None, :]
    a = np.arange(n_major)[:, None]
    b = np.arange(n_minor)[None, :]
    i00 = a * n_minor + b
    i10 = ((a + 1) % n_major) * n_minor + b
    i01 = a * n_minor + (b + 1) % n_minor
    i11 = ((a + 1) % n_major) * n_minor + (b + 1) % n_minor
    faces = np.concatenate(
        [np.stack([i00, i10, i11], -1).reshape(-1, 3), np.stack([i00, i11, i01], -1).reshape(-1, 3)]
    ).astype(np.int32)
    seq = []
    for t in range(frames):
        ph = 2 * np.pi * t / frames
        r_minor = 0.3 + 0.08 * np.sin(3 * u + ph)
        p = np.stack(
            [
                (1.0 + r_minor * np.cos(v)) * np.cos(u),
                (1.0 + r_minor * np.cos(v)) * np.sin(u),
                r_minor * np.sin(v) * np.ones_like(u),
            ],
            -1,
        ).reshape(-1, 3)
        ax, ay = 0.9 * np.sin(ph), ph
        rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
        ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
        seq.append(p @ (ry @ rx).T + np.array([0.3 * np.sin(ph), 0.2 * np.cos(2 * ph), 0.0]))
    return np.stack(seq).astype(np.float32), faces


def iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a > 0.5, b > 0.5
    return float((a & b).sum() / max((a | b).sum(), 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--frame-size", type=int, default=64, help="S of the frame() timing")
    args = ap.parse_args()

    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    seq, faces = torus_sequence(args.frames)
    cam = fit_camera(seq, size=(args.size, args.size))
    print(
        f"mesh: {seq.shape[1]} vertices, {faces.shape[0]} faces; {args.frames} frames at "
        f"{args.size}x{args.size}; numba threads {numba.get_num_threads()}; "
        f"load average {os.getloadavg()[0]:.2f}"
    )

    t0 = time.perf_counter()
    masks = render_silhouettes(seq, faces, cam)  # warm-up (loads or compiles the cached kernel)
    print(f"warm-up call: {time.perf_counter() - t0:.2f} s")
    times = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        masks = render_silhouettes(seq, faces, cam)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    print(
        f"render_silhouettes: {args.frames / med:,.0f} frames/s (median of {args.runs}; "
        f"best {args.frames / min(times):,.0f}, worst {args.frames / max(times):,.0f})"
    )

    t0 = time.perf_counter()
    ref = render_silhouettes_reference(seq, faces, cam)
    t_ref = time.perf_counter() - t0
    per_frame = [iou(masks[t], ref[t]) for t in range(args.frames)]
    print(
        f"IoU vs numpy cross-check: {iou(masks, ref):.6f} overall, min over frames "
        f"{min(per_frame):.6f} (cross-check {args.frames / t_ref:,.0f} frames/s); "
        f"pixels differing {int(((masks > 0.5) != (ref > 0.5)).sum())} of {int((ref > 0.5).sum())}"
    )

    times = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        framed = frame(masks, args.frame_size)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    print(
        f"frame({args.frames}x{args.size}x{args.size} -> {args.frame_size}): {1e3 * med:.1f} ms "
        f"({1e3 * med / args.frames:.3f} ms/frame); box {tuple(round(v, 2) for v in framed.box)}"
    )


if __name__ == "__main__":
    main()
