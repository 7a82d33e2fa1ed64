"""Refinement settings against ground truth, without the model: how docs/refine.md's variants were chosen.

Every clip is refined from its static condition mesh onto silhouettes rendered from its ground truth
(the training-data recipe, DESIGN.md §3), so the figures measure the refinement alone. Clips are either
folders in the dev-clip format (``gt.npz``) or a ``rdmesh data generate`` dataset (shards); tune on the
latter (engine clips of real train-assets), report on the former.

    .venv/bin/python bench/refine_sweep.py data/engine16 --mode fast --set lr_global_rot=0.05
    .venv/bin/python bench/refine_sweep.py ../shared/data/dev --image   # first frame only (pose retargeting)
    .venv/bin/python bench/refine_sweep.py ../shared/data/dev --start truth   # from the answer: the losses' precision
    .venv/bin/python bench/refine_sweep.py data/engine24 --image --video-camera --mode full --seeds 3
    .venv/bin/python bench/refine_sweep.py data/engine24 --image --video-camera --mode full --restarts 3 --articulate

Prints one line per clip and the mean: EucD, EucD of frame 1, silhouette IoU, edge distortion, jitter (the
result's mean per-vertex acceleration over the ground truth's: 1 moves as smoothly as the clip, video only),
parts (:func:`worker.refine.part_separation`: how far touching parts come apart, 0 for one part), seconds.
``--seeds N`` refines each clip with the surface samples of seeds 0 … N−1 and prints the means over
seeds, the IoU's range, and the mean of each clip's best IoU (what ``restarts`` would keep): from a far
pose the seed moves a clip's IoU by more than most setting changes (docs/windows.md, session 11), so
compare settings over seeds. ``--video-camera`` (with ``--image``): the frame is rendered by the camera of
the whole clip and framed by its own box, as a video's first frame used as an image (the dev clips'
case), instead of by a camera fitted to that frame. ``--restarts N`` / ``--articulate``: the job's step
(:func:`worker.refine.refine_for_job` from the static mesh) with N restarts and, for a frame, the part search
of pose retargeting (what an image job runs).
``--start track``: the job's step with ``refine_start=track`` (the static mesh, refined outwards in time from the
frame it fits best, worker/track.py): the job's plan of ``--mode`` (``full``: the tracked ``fast``, ``POLISH`` and the
final polish), or one tracked refinement with the ``--set`` settings.
``--start model``: the bundled model's sample on the clip's masks (that seed, the preset's steps and guidance)
is the start, and ``--job`` runs the job's step as a pipeline job does by default (start ``auto``: model or
static mesh, whichever fits better; ``full`` refines from both). ``--log FILE`` writes each job's
``report.refine`` runs as JSON lines (clip, seed, runs, start), for choices about the job's plan.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.camera import fit_camera  # noqa: E402
from model.silhouette import OVERSAMPLE, frame, render_framed_silhouettes, render_silhouettes, silhouette_iou  # noqa: E402
from model.train.metrics import eucd_per_frame  # noqa: E402
from model.weld import weld  # noqa: E402
from worker.refine import (  # noqa: E402
    edge_distortion,
    jitter,
    part_separation,
    refine_for_job,
    refine_sequence,
    settings,
)

S = 128


def clips(root: Path) -> Iterator[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(name, rest (N, 3), seq (T, N, 3), faces (F, 3)) of every clip under ``root``."""
    if any(root.glob("shard-*.safetensors")):
        from model.data.dataset import ShardDataset

        ds = ShardDataset(root)
        for i in range(len(ds)):
            it = ds[i]
            yield (f"{i}:{it['meta'].get('asset', it['meta'].get('family', ''))}", it["cond"].numpy(),
                   it["seq"].numpy(), it["faces"].numpy())
        return
    for d in sorted(p for p in root.iterdir() if (p / "gt.npz").is_file()):
        g = np.load(d / "gt.npz")
        yield d.name, g["rest"], g["seq"], g["faces"]


def eucd(pred: np.ndarray, gt: np.ndarray, rest: np.ndarray) -> tuple[float, float]:
    """The paper's EucD over all frames and of frame 1 (:func:`model.train.metrics.eucd_per_frame`)."""
    per = eucd_per_frame(*(torch.as_tensor(np.asarray(x, np.float64))[None] for x in (pred, gt, rest)))[0]
    return float(per.mean()), float(per[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("clips", type=Path)
    ap.add_argument("--mode", default="fast", choices=["fast", "full"])
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a RefineSettings field (Python literal), repeatable")
    ap.add_argument("--image", action="store_true", help="the first frame only")
    ap.add_argument("--video-camera", action="store_true",
                    help="with --image: render the frame by the whole clip's camera, framed by its own box")
    ap.add_argument("--seeds", type=int, default=1, help="refine with seeds 0 … N-1 (means over seeds)")
    ap.add_argument("--restarts", type=int, default=1,
                    help="the job's step (refine_for_job from the static mesh): best of N sample seeds")
    ap.add_argument("--job", action="store_true",
                    help="the job's step (refine_for_job from the static mesh), as a pipeline job runs the mode: "
                         "`full` keeps the best of several refinements (worker.refine.full_runs)")
    ap.add_argument("--articulate", action="store_true",
                    help="with --image: the job's step with the part search first (worker/pose_search.py)")
    ap.add_argument("--start", default="static", choices=["static", "truth", "model", "track"],
                    help="refine from the condition mesh (the default), from the bundled model's sample on the "
                         "clip's masks, from the ground truth itself, --shift frames later: the precision "
                         "the losses allow from a near start, or from the condition mesh tracked out from its "
                         "key frame (the job's step with refine_start=track, worker/track.py)")
    ap.add_argument("--log", type=Path, default=None, help="with --job: each job's refinement runs, JSON lines")
    ap.add_argument("--shift", type=int, default=0, help="with --start truth: frame t starts from truth t + shift")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    over = {k: ast.literal_eval(v) for k, v in (s.split("=", 1) for s in a.set)}
    cfg = settings(a.mode, **over)
    runner = None
    if a.start == "model":
        from worker.pipeline import get_runner

        runner = get_runner("small", "cpu")
        if a.image:
            raise SystemExit("--start model is for video clips")
    log = None if a.log is None else a.log.open("w")
    rows, best = [], []
    for n, (name, rest, seq_all, faces) in enumerate(clips(a.clips)):
        if a.limit is not None and n >= a.limit:
            break
        rest, seq_all = np.asarray(rest, np.float64), np.asarray(seq_all, np.float64)
        seq = seq_all[:1 if a.image else None]
        if a.image and a.video_camera:
            r = S * OVERSAMPLE
            masks = frame(render_silhouettes(seq, faces, fit_camera(seq_all, size=(r, r))), S).masks
        else:
            masks = render_framed_silhouettes(seq, faces, S).masks
        wv, wf, inv = weld(rest, faces)  # what the pipeline refines: the welded mesh
        e_static, _ = eucd(np.repeat(rest[None], len(seq), axis=0), seq, rest)

        def iou_fn(x: np.ndarray, wf: np.ndarray = wf, masks: np.ndarray = masks) -> np.ndarray:
            return silhouette_iou(render_framed_silhouettes(x, wf, S).masks, masks)

        if a.start == "truth":  # the welded truth: each welded vertex at its first original vertex
            first = np.zeros(len(wv), np.int64)
            first[inv[::-1]] = np.arange(len(inv))[::-1]
            start = seq[np.clip(np.arange(len(seq)) + a.shift, 0, len(seq) - 1)][:, first]
        elif a.start in ("static", "track"):
            start = np.repeat(wv[None], len(seq), axis=0)
        per_seed = []
        for seed in range(a.seeds):
            if runner is not None:  # the model's sample is not timed: the seconds are the refinement's
                start = runner.animate(wv, wf, masks, seed=seed).frames
            t0 = time.perf_counter()
            if a.restarts > 1 or a.articulate or a.job or a.start == "track":
                # a mode by its name runs the job's plan for it (``full``: several refinements and a polish)
                named = (a.job or a.start == "track") and not over
                job = refine_for_job(wv, wf, start, masks, iou_fn, a.mode if named else cfg,
                                     {"static": "static", "truth": "model", "model": "auto", "track": "track"}[a.start],
                                     seed=seed, restarts=a.restarts,
                                     articulate=a.articulate)
                frames = start if job.frames is None else job.frames
                if log is not None:
                    rep = job.report
                    log.write(json.dumps({"clip": name, "seed": seed, "start": rep["start"], "used": rep["used"],
                                          "start_iou": rep["start_iou"], "runs": rep["runs"]}) + "\n")
                    log.flush()
            else:
                frames = refine_sequence(wv, wf, start, masks, cfg, seed=seed).frames
            secs = time.perf_counter() - t0
            iou = float(silhouette_iou(render_framed_silhouettes(frames, wf, S).masks, masks).mean())
            e, e1 = eucd(frames[:, inv], seq, rest)
            per_seed.append((e_static, e, e1, iou, edge_distortion(frames, wv, wf), secs, jitter(frames[:, inv], seq),
                             part_separation(frames, wv, wf)))
        ps = np.array(per_seed)
        rows.append(ps.mean(axis=0))
        best.append(ps[:, 3].max())
        spread = f" ({ps[:, 3].min():.3f}-{ps[:, 3].max():.3f})" if a.seeds > 1 else ""
        m = rows[-1]
        print(f"{name[:28]:28s} static {m[0]:.3f}  EucD {m[1]:.3f}  frame1 {m[2]:.3f}  IoU {m[3]:.3f}{spread}  "
              f"edge {m[4]:.3f}  jitter {m[6]:.2f}  parts {m[7]:.3f}  {m[5]:.1f} s", flush=True)
    m = np.mean(rows, axis=0)
    extra = f"  best-of-{a.seeds} IoU {np.mean(best):.3f}" if a.seeds > 1 else ""
    print(f"{'MEAN ' + a.mode + ' ' + str(over):28s} static {m[0]:.3f}  EucD {m[1]:.3f}  frame1 {m[2]:.3f}  "
          f"IoU {m[3]:.3f}  edge {m[4]:.3f}  jitter {m[6]:.2f}  parts {m[7]:.3f}  {m[5]:.1f} s{extra}")


if __name__ == "__main__":
    main()
