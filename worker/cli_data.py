"""``rdmesh data generate|preview``: the synthetic 4D data engine from the command line."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Annotated

import typer

data_app = typer.Typer(help="The synthetic 4D data engine: generate training shards, preview them.",
                       no_args_is_help=True)


def _user_errors():  # imported lazily: worker.cli imports this module
    from worker.cli import user_errors

    return user_errors


def _survey(root: Path, out: Path, max_vertices: int) -> list[dict]:
    """The asset survey, cached in the dataset folder (it does not change between resumes)."""
    from worker.assets import survey_assets

    path = out / "assets.json"
    if path.exists():
        return json.loads(path.read_text())
    rows = survey_assets(root, max_vertices=max_vertices)
    path.write_text(json.dumps(rows, indent=1))
    return rows


@data_app.command("generate")
def generate_cmd(
    count: Annotated[int, typer.Option("--count", "-n", help="clips to make", min=1)],
    out: Annotated[Path, typer.Option("--out", "-o", help="dataset folder (resumed if it exists)")],
    seed: Annotated[int, typer.Option(help="random seed: same seed, same bytes")] = 0,
    jobs: Annotated[int, typer.Option("--jobs", "-j", help="worker processes", min=1)] = 1,
    preset: Annotated[str, typer.Option(help="model preset giving T and S")] = "small",
    real_share: Annotated[float, typer.Option(help="share of clips from the real assets", min=0, max=1)] = 0.25,
    assets: Annotated[Path | None, typer.Option(help="train-assets folder (../shared/data/train-assets)")] = None,
    shard_size: Annotated[int, typer.Option(help="samples per shard", min=1)] = 128,
    oversample: Annotated[int, typer.Option(help="render at oversample x S before framing", min=1)] = 2,
    yaw: Annotated[float, typer.Option(help="max |yaw| (degrees) of the subject in the video")] = 20.0,
) -> None:
    """Make COUNT clips into OUT: procedural families and real assets, filtered, rendered, sharded."""
    _user_errors()(_generate)(count, out, seed, jobs, preset, real_share, assets, shard_size, oversample, yaw)


def _generate(count, out, seed, jobs, preset, real_share, assets, shard_size, oversample, yaw) -> None:
    from functools import partial

    from tqdm import tqdm

    from model.data.generate import GenerateConfig, default_mix, generate, limit_threads
    from model.data.procedural import procedural_sources
    from worker.assets import default_assets_root, real_and_procedural_sources
    from worker.errors import InvalidParameters

    try:
        from model.config import preset as get_preset

        cfg_model = get_preset(preset)
        n_frames, size = cfg_model.T, cfg_model.image_size
    except (ImportError, ValueError) as exc:
        raise InvalidParameters("bad_preset", str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the worker processes
    limit_threads(1)  # one process per core; extra threads only fight over a shared machine
    t_setup = time.perf_counter()
    root = assets or default_assets_root()
    factory = procedural_sources
    use_real = real_share > 0
    if use_real:
        if not (root / "manifest.json").exists():
            typer.echo(f"note: no {root}/manifest.json; generating procedural clips only", err=True)
            use_real = False
        else:
            survey = _survey(root, out, 8191)
            ok = [r for r in survey if r["status"] == "ok"]
            skipped = [r for r in survey if r["status"] != "ok"]
            typer.echo(f"real assets: {len(ok)} yield clips ({sum(len(r['clips']) for r in ok)} clips), "
                       f"{len(skipped)} skipped: " + "; ".join(f"{r['id']} ({r['reason']})" for r in skipped))
            factory = partial(real_and_procedural_sources, str(root), survey)
    cfg = GenerateConfig(count=count, seed=seed, n_frames=n_frames, size=size, oversample=oversample,
                         shard_size=shard_size, yaw_deg=yaw, mix=default_mix(real_share, real=use_real))
    setup_s = time.perf_counter() - t_setup
    with tqdm(total=count, unit="clip", desc="generate") as bar:
        report = generate(out, cfg, factory=factory, jobs=jobs, progress=bar.update)
    rejected = ", ".join(f"{k} {v}" for k, v in sorted(report.rejected.items())) or "none"
    typer.echo(f"shards: {report.shards_made} made, {report.shards_kept} kept (resumed); rejected clips: {rejected}")
    load = os.getloadavg()
    typer.echo(f"throughput: {report.clips} clips in {report.seconds:.1f} s = {report.clips_per_second:.2f} clips/s "
               f"(T={n_frames}, {size}x{size} silhouettes, jobs={jobs}, load average {load[0]:.2f}; "
               f"setup {setup_s:.1f} s not counted)")
    total_s = report.seconds + setup_s
    if report.clips and total_s > 0:
        typer.echo(f"with setup (real-asset survey): {report.clips / total_s:.2f} clips/s over {total_s:.1f} s")
    if report.cpu_per_clip > 0:
        typer.echo(f"cpu: {report.cpu_per_clip:.3f} s per clip, i.e. {jobs / report.cpu_per_clip:.1f} clips/s "
                   f"on {jobs} dedicated core(s)")


@data_app.command("preview")
def preview_cmd(
    root: Annotated[Path, typer.Argument(help="dataset folder made by `rdmesh data generate`")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="where to write (default ROOT/preview)")] = None,
    per_group: Annotated[int, typer.Option(help="clips per contact sheet", min=1)] = 8,
) -> None:
    """Contact sheets (one per family and one for the real assets) and stats.json of a dataset."""
    _user_errors()(_preview)(root, out, per_group)


def _preview(root: Path, out: Path | None, per_group: int) -> None:
    from model.data.preview import preview
    from worker.errors import InvalidParameters

    if not root.is_dir():
        raise InvalidParameters("bad_dataset", f"{root} is not a folder")
    out = out or root / "preview"
    try:
        stats = preview(root, out, per_group=per_group)
    except FileNotFoundError as exc:
        raise InvalidParameters("bad_dataset", str(exc)) from None
    typer.echo(f"{stats['samples']} samples; sheets: {', '.join(stats['sheets'])} and stats.json in {out}")
    typer.echo(f"family mix: {stats['family_mix']}")
    typer.echo(f"jump magnitude (mean |seq[0]-cond|, normalised): {stats['jump_mean']}")
