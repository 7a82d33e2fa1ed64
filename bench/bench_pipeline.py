"""End-to-end pipeline benchmark (DESIGN.md §7): medians of several runs and the per-stage split.

Cases: the small preset on a ~5k-vertex mesh with a 64-frame 256×256 video (budget ≤ 10 s on 2 cores),
and a ~100k-vertex mesh through the proxy (≤ 20 s, ≤ 3 GB peak RSS, measured in a child process).
Uses the bundled weights when present, else an untrained model of the same architecture (the
timings do not depend on the weights' values; the script says which it used).

    python bench/bench_pipeline.py [--runs 3] [--skip-large] [--weights FILE] [--refine off|fast|full]

``--weights`` times another bundle (for example a ``base`` one from tools/train_gpu.sh) instead of the
bundled small model; its preset travels in the file. ``--refine`` times the jobs with that refinement
(the default is the job's default, ``off``).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def make_inputs(tmp: Path, target_vertices: int) -> tuple[Path, Path]:
    """A refined copy of the bundled fox (within 5 % of target_vertices welded) and its video at 256².

    The fox is subdivided (each pass multiplies the count by about 4) until it has at least the target
    count, then decimated to the target with fast-simplification, so "100k" means 100k, not the next
    power of 4. The video is rendered once from the fox's own animation (same silhouettes).
    """
    import fast_simplification
    import trimesh

    from model.dmesh import weld
    from model.silhouette import render_framed_silhouettes
    from tests.gltf_cases import AssetWriter
    from worker.video_out import write_mp4

    gt = np.load(ROOT / "examples" / "fox_walk" / "gt.npz")
    v0, f0 = gt["rest"].astype(np.float64), gt["faces"].astype(np.int64)
    v0, f0, inv = weld(v0, f0)
    seq = gt["seq"].astype(np.float64)[:, np.unique(inv, return_index=True)[1]]
    v, f = v0, f0
    while v.shape[0] < target_vertices:
        v, f = trimesh.remesh.subdivide(v, f)
    if v.shape[0] > 1.05 * target_vertices:
        # faces ~ 2 x vertices on a closed-ish mesh: aim the face reduction at the vertex target
        reduction = 1.0 - target_vertices / v.shape[0]
        v, f = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32), target_reduction=reduction)
        v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
    w = AssetWriter()
    w.node(mesh=w.mesh([w.primitive(v.astype(np.float32), f.astype(np.uint32))]))
    mesh_path = tmp / f"mesh_{v.shape[0]}.glb"
    mesh_path.write_bytes(w.glb())
    video_path = tmp / "video_256.mp4"
    if not video_path.exists():
        masks = render_framed_silhouettes(seq, f0, 256).masks
        write_mp4(video_path, masks, 30.0)
    return mesh_path, video_path


def make_runner(weights: str | None = None):
    from worker.pipeline import BUNDLED_WEIGHTS
    from worker.runner import ModelRunner

    if weights:
        runner = ModelRunner.from_bundle(weights)
        return runner, f"weights {Path(weights).name} (preset {runner.cfg.name})"
    if BUNDLED_WEIGHTS.is_file():
        return ModelRunner.from_bundle(BUNDLED_WEIGHTS), "bundled weights"
    return ModelRunner.untrained("small"), "UNTRAINED weights"


def run_case(mesh: Path, video: Path, runs: int, weights: str | None = None, refine: str = "off") -> dict:
    import torch

    from worker.params import AnimateParams
    from worker.pipeline import OutputPaths, animate

    torch.set_num_threads(2)
    runner, which = make_runner(weights)
    out = OutputPaths.in_dir(mesh.parent / f"out_{mesh.stem}")
    totals, splits = [], []
    for i in range(runs + 1):  # the first run warms caches (numba, allocator) and is not counted
        t0 = time.perf_counter()
        res = animate(mesh, video, AnimateParams(seed=i, refine=refine), out, runner=runner)
        dt = time.perf_counter() - t0
        if i:
            totals.append(dt)
            splits.append(res.report["timings_s"])
    keys = splits[0].keys()
    split = {k: statistics.median(s[k] for s in splits) for k in keys}
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return {
        "weights": which,
        "vertices": res.report["input"]["mesh"]["welded_vertices"],
        "proxy": res.report["input"]["mesh"]["proxy_vertices"],
        "median_s": statistics.median(totals),
        "runs_s": totals,
        "split_s": split,
        "peak_rss_gb": rss_gb,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--skip-large", action="store_true")
    ap.add_argument("--weights", help="a bundle to time instead of the bundled small model")
    ap.add_argument("--refine", default="off", choices=["off", "fast", "full"])
    ap.add_argument("--case", help=argparse.SUPPRESS)  # child-process mode: "mesh,video"
    args = ap.parse_args()
    if args.case:
        mesh, video = args.case.split(",")
        print(json.dumps(run_case(Path(mesh), Path(video), args.runs, args.weights, args.refine)))
        return
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cases = [("5k-vertex mesh, 64 frames, 256² video", 5000, 10.0, None)]
        if not args.skip_large:
            cases.append(("100k-vertex mesh (proxy)", 100_000, 20.0, 3.0))
        for name, nv, budget_s, budget_gb in cases:
            mesh, video = make_inputs(tmp, nv)
            # each case in a fresh process, so peak RSS is that case's own
            proc = subprocess.run(
                [sys.executable, __file__, "--runs", str(args.runs), "--case", f"{mesh},{video}",
                 "--refine", args.refine]
                + (["--weights", args.weights] if args.weights else []),
                capture_output=True,
                text=True,
                check=True,
            )
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            print(f"{name}: {r['vertices']:,} welded vertices" + (f", proxy {r['proxy']:,}" if r["proxy"] else ""))
            print(f"  {r['weights']}, refine {args.refine}; median of {len(r['runs_s'])} runs: {r['median_s']:.2f} s"
                  f" (budget {budget_s} s)")
            print("  runs: " + ", ".join(f"{x:.2f}" for x in r["runs_s"]))
            print("  per stage (median s): " + ", ".join(f"{k} {v:.3f}" for k, v in r["split_s"].items()))
            gb = f" (budget {budget_gb} GB)" if budget_gb else ""
            print(f"  peak RSS {r['peak_rss_gb']:.2f} GB{gb}")


if __name__ == "__main__":
    main()
