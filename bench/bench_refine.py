"""Benchmark of the test-time silhouette refinement (issue 9): extra time of ``refine`` fast and full.

A 5,002-vertex capsule "arm" that swings and bends over 64 frames is rendered with the training-data
recipe (DESIGN.md §3 camera and framing, S = 128 as the small preset). What is timed is the job's refine
stage (``worker.refine.refine_for_job``, start ``auto``) with a stand-in for the model's output: the same
motion at half its amplitude. ``full`` there is the tracked plan (``full_runs``: ``auto`` on one window).
Prints, per mode, the median wall time of ``--runs`` runs (with ``--threads`` torch and numba threads), the
process CPU time, the iterations run, the silhouette IoU after, and each refinement of the stage.

    .venv/bin/python bench/bench_refine.py [--threads 2] [--runs 3] [--modes fast,full] [--start track]

``--start`` is the job's ``refine_start`` (``auto`` by default; ``track``: worker/track.py, from the static mesh).

Acceptance: median extra time <= 15 s (fast) and <= 60 s (full) on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def capsule_sequence(frames: int = 64, amplitude: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """cond (5002, 3), faces (10000, 3), seq (frames, 5002, 3): the capsule bends at its middle and swings
    (``amplitude`` scales the angles and the travel)."""
    import trimesh

    m = trimesh.creation.capsule(height=2.0, radius=0.35, count=[50, 100])
    v = np.asarray(m.vertices, dtype=np.float64)
    v = v[:, [0, 2, 1]]  # long axis along +Y
    seq = []
    for t in np.linspace(0.0, 1.0, frames):
        bend = np.radians(50.0 * amplitude * np.sin(2 * np.pi * t))
        swing = np.radians(25.0 * amplitude * np.sin(np.pi * t))
        x = v.copy()
        up = x[:, 1] > 0  # the upper half turns about z at the middle
        c, s = np.cos(bend), np.sin(bend)
        x[up, 0], x[up, 1] = c * v[up, 0] - s * v[up, 1], s * v[up, 0] + c * v[up, 1]
        c, s = np.cos(swing), np.sin(swing)
        x[:, 0], x[:, 1] = c * x[:, 0] - s * x[:, 1], s * x[:, 0] + c * x[:, 1]
        seq.append(x + [0.3 * amplitude * t, 0.0, 0.0])
    return v, np.asarray(m.faces, dtype=np.int64), np.stack(seq)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--modes", default="fast,full")
    ap.add_argument("--start", default="auto", choices=["auto", "model", "static", "track"])
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import numba
    import torch

    from model.silhouette import render_framed_silhouettes, silhouette_iou
    from worker.refine import refine_for_job, refine_sequence

    torch.set_num_threads(args.threads)
    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    cond, faces, seq = capsule_sequence()
    masks = render_framed_silhouettes(seq, faces, 128).masks
    static = np.repeat(cond[None], len(seq), axis=0)
    model_seq = capsule_sequence(amplitude=0.5)[2]

    def iou_fn(x: np.ndarray) -> np.ndarray:
        return silhouette_iou(render_framed_silhouettes(x, faces, 128).masks, masks)

    def iou(x: np.ndarray) -> float:
        return float(iou_fn(x).mean())

    refine_sequence(cond, faces, static[:4], masks[:4], "fast")  # warm-up: numba compilation, torch init
    out = {"vertices": int(cond.shape[0]), "frames": int(seq.shape[0]), "threads": args.threads, "start": args.start,
           "load_average_1min": os.getloadavg()[0], "iou_static": iou(static), "iou_model": iou(model_seq),
           "modes": {}}
    for mode in args.modes.split(","):
        walls, cpus, res = [], [], None
        for _ in range(args.runs):
            w, c = time.perf_counter(), time.process_time()
            res = refine_for_job(cond, faces, model_seq, masks, iou_fn, mode, args.start)
            walls.append(time.perf_counter() - w)
            cpus.append(time.process_time() - c)
        rep = res.report
        out["modes"][mode] = {"median_wall_s": statistics.median(walls), "walls_s": walls,
                              "median_cpu_s": statistics.median(cpus), "iterations": rep["iterations"],
                              "iou_after": rep["silhouette_iou_after"]["mean"], "runs": rep["runs"]}
        print(json.dumps({mode: out["modes"][mode]}), flush=True)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
