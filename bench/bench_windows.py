"""Benchmark of chained windows (issue 11): peak memory of a job on a 30 s video against a 10 s one.

The bundled robot example's 64 frames are looped forth and back into 10 s and 30 s videos at 30 fps
(384 × 384, H.264); each job (bundled model, ``--steps`` sampler steps, preview on, as the service
runs it) runs in a fresh process, which reports its peak resident set size (``ru_maxrss``: model,
decoder, one window's frames and tensors, the output arrays and the export). Prints every run, the
medians, the ratio 30 s / 10 s and the part the output itself accounts for (12 bytes per vertex-frame
for the mesh's animation plus 12 for the model-frame sequence).

    .venv/bin/python bench/bench_windows.py [--runs 3] [--steps 4] [--threads 1] [--seconds 10,30]

Acceptance (issue 11): the 30 s peak within 20 % of the 10 s peak.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
EXAMPLE = ROOT / "examples" / "robot_dance"


def child(video: str, steps: int, threads: int, out: str) -> None:
    """One job in this process; prints a JSON line with its peak RSS."""
    import torch

    torch.set_num_threads(threads)
    from worker.params import AnimateParams
    from worker.pipeline import OutputPaths, animate

    t0 = time.perf_counter()
    res = animate(EXAMPLE / "mesh.glb", video, AnimateParams(steps=steps), OutputPaths.in_dir(out))
    rep = res.report
    print(json.dumps({
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "seconds": time.perf_counter() - t0,
        "frames": rep["output"]["frames"],
        "windows": len(rep["windows"] or [None]),
        "vertices": rep["input"]["mesh"]["vertices"],
        "welded": rep["input"]["mesh"]["welded_vertices"],
        "glb_mb": rep["output"]["bytes"] / 1e6,
        "max_seam_ratio": (rep.get("motion") or {}).get("max_seam_ratio"),
        "stages": {k: v for k, v in rep["timings_s"].items() if "." not in k},
    }))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seconds", default="10,30")
    ap.add_argument("--child", nargs=2, metavar=("VIDEO", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], args.steps, args.threads, args.child[1])
        return
    from tests.worker.media_cases import looped_video

    lengths = [float(s) for s in args.seconds.split(",")]
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "NUMBA_NUM_THREADS": str(args.threads)}
    results: dict[float, list[dict]] = {s: [] for s in lengths}
    with tempfile.TemporaryDirectory() as tmp:
        videos = {s: looped_video(Path(tmp) / f"loop_{s:g}s.mp4", seconds=s) for s in lengths}
        for run in range(args.runs):
            for s in lengths:  # interleaved, so a change of machine load hits both
                cmd = [sys.executable, __file__, "--steps", str(args.steps), "--threads", str(args.threads),
                       "--child", str(videos[s]), str(Path(tmp) / f"out_{s:g}_{run}")]
                done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
                if done.returncode != 0:
                    sys.exit(f"the {s:g} s job failed:\n{done.stderr[-3000:]}")
                r = json.loads(done.stdout.strip().splitlines()[-1])
                results[s].append(r)
                print(f"run {run + 1}, {s:g} s video: {r['frames']} frames in {r['windows']} windows, "
                      f"peak RSS {r['peak_rss_mb']:.0f} MB, {r['seconds']:.1f} s, GLB {r['glb_mb']:.1f} MB, "
                      f"max seam ratio {r['max_seam_ratio'] or 0:.2f}", flush=True)
    med = {s: statistics.median(r["peak_rss_mb"] for r in results[s]) for s in lengths}
    secs = {s: statistics.median(r["seconds"] for r in results[s]) for s in lengths}
    print("\nmedian peak RSS: " + ", ".join(f"{s:g} s video {med[s]:.0f} MB ({secs[s]:.1f} s)" for s in lengths))
    base, top = lengths[0], lengths[-1]
    r0, r1 = results[base][0], results[top][0]
    out_mb = 12 * (r1["vertices"] + r1["welded"]) * (r1["frames"] - r0["frames"]) / 2**20
    ratio = med[top] / med[base]
    print(f"ratio {top:g} s / {base:g} s: {ratio:.3f} (target <= 1.20: {'met' if ratio <= 1.2 else 'NOT met'}); "
          f"the output arrays of the {r1['frames'] - r0['frames']} extra frames account for {out_mb:.0f} MB")
    stages = {s: {k: statistics.median(r["stages"][k] for r in results[s]) for k in results[s][0]["stages"]}
              for s in lengths}
    for s in lengths:
        print(f"median stage seconds, {s:g} s video: " + ", ".join(f"{k} {v:.1f}" for k, v in stages[s].items()))


if __name__ == "__main__":
    main()
