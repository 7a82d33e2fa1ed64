"""``rdmesh train …``: train a model (the ``small`` preset unless ``--preset``) on the synthetic data engine,
bundle and evaluate it, on the CPU or a CUDA GPU (``--device``, default ``auto``).

    rdmesh train vae     --data DATA --run runs/small [--steps N --minutes M --stop-at-step S --bf16 --preset P]
    rdmesh train latents --data DATA --run runs/small
    rdmesh train dit     --data DATA --run runs/small [--steps N --batch B --minutes M --stop-at-step S --bf16]
    rdmesh train bundle  --run runs/small -o model/weights/small.safetensors
    rdmesh train eval    --data DATA [--weights model/weights/small.safetensors --clips 200]

DATA is a directory written by ``rdmesh data generate`` or ``toy`` (toy tubes, smoke runs). Every
training command resumes from the run directory's last checkpoint; JSONL logs are written beside.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

train_app = typer.Typer(help="Train, bundle and evaluate a model (CPU or CUDA).", no_args_is_help=True)

DataOpt = Annotated[str, typer.Option("--data", help="data directory (rdmesh data generate) or 'toy'")]
RunOpt = Annotated[Path, typer.Option("--run", help="run directory (checkpoints, logs, caches)")]
NTrain = Annotated[int | None, typer.Option("--train-clips", help="use at most this many training clips")]
NVal = Annotated[int | None, typer.Option("--val-clips", help="use at most this many validation clips")]
FitProbe = Annotated[int, typer.Option(
    "--fit-probe", help="with --minutes: time this many steps, then fit --steps to the budget (a GPU)")]
DeviceOpt = Annotated[str, typer.Option(
    "--device", help="auto (a CUDA GPU when torch sees one, else the CPU), cpu or cuda[:i]")]
PresetOpt = Annotated[str | None, typer.Option(
    "--preset", help="model preset of a new run (small, base, ...; default small); a run keeps its own")]


def _threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)


def _device(name: str) -> str:
    """``--device`` checked before any work: a CUDA device where torch sees none is a usage error."""
    from model.train.device import resolve_device

    try:
        return str(resolve_device(name))
    except (ValueError, RuntimeError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--device") from None


def _run_config(run: Path, preset: str | None):
    """The run's configs (``--preset`` for a new run), a wrong or unknown preset being a usage error."""
    from model.train.pipeline import run_config

    try:
        return run_config(run, preset)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--preset") from None


@train_app.command("prepare")
def prepare_cmd(
    data: DataOpt,
    run: RunOpt = Path("runs/small"),
    split: str = "train",
    clips: int = 256,
    threads: int = 2,
    preset: PresetOpt = None,
    jobs: Annotated[int, typer.Option(help="preparing processes (each clip single-threaded)")] = 1,
) -> None:
    """Generate / read and prepare a split once, into the run's cache (later stages reuse it)."""
    _threads(threads)
    from model.train.sources import prepared_split

    cfg, enc = _run_config(run, preset)
    items = prepared_split(data, split, cfg, enc.pool, run, clips, jobs=jobs)
    n = [it.n_vertices for it in items]
    typer.echo(f"{split}: {len(items)} clips, vertices {min(n)}..{max(n)} (mean {sum(n) / len(n):.0f})")


@train_app.command("vae")
def vae_cmd(
    data: DataOpt,
    run: RunOpt = Path("runs/small"),
    steps: int = 3000,
    batch: int = 4,
    lr: float = 5e-4,
    warmup: int = 100,
    val_every: int = 250,
    minutes: Annotated[float | None, typer.Option(help="stop after this many minutes (resumable)")] = None,
    stop_at_step: Annotated[
        int | None, typer.Option(help="stop (and checkpoint) at this step of the --steps schedule (resumable)")
    ] = None,
    bf16: bool = False,
    sample_posterior: Annotated[bool, typer.Option(help="decode posterior samples (else the means)")] = True,
    init_from: Annotated[str | None, typer.Option(help="warm-start a new run from a bundle's VAE")] = None,
    seed: int = 0,
    threads: int = 2,
    train_clips: NTrain = None,
    val_clips: NVal = 32,
    device: DeviceOpt = "auto",
    preset: PresetOpt = None,
    fit_probe: FitProbe = 0,
) -> None:
    """Train (or resume) the VAE."""
    _threads(threads)
    device = _device(device)
    _run_config(run, preset)
    from model.train.pipeline import stage_vae
    from model.train.vae_trainer import VAETrainConfig

    tc = VAETrainConfig(
        steps=steps,
        batch_size=batch,
        lr=lr,
        warmup=warmup,
        val_every=val_every,
        max_minutes=minutes,
        stop_at_step=stop_at_step,
        bf16=bf16,
        seed=seed,
        sample_posterior=sample_posterior,
        init_from=init_from,
        device=device,
        fit_probe=fit_probe,
    )
    stage_vae(run, data, tc, train_clips, val_clips, preset_name=preset)


@train_app.command("latents")
def latents_cmd(
    data: DataOpt, run: RunOpt = Path("runs/small"), threads: int = 2, train_clips: NTrain = None, val_clips: NVal = 32,
    stats_from: Annotated[Path | None, typer.Option(
        help="take the latent statistics from this bundle (a warm start on a new data mix) instead of computing them",
        exists=True, dir_okay=False)] = None,
    device: DeviceOpt = "auto",
) -> None:
    """Extract the latents of both splits with the best VAE and compute their statistics."""
    _threads(threads)
    device = _device(device)
    from model.train.pipeline import stage_latents

    typer.echo(f"wrote {stage_latents(run, data, train_clips, val_clips, stats_from=stats_from, device=device)}")


@train_app.command("dit")
def dit_cmd(
    data: DataOpt,
    run: RunOpt = Path("runs/small"),
    steps: int = 4000,
    batch: int = 16,
    lr: float = 3e-4,
    warmup: int = 200,
    val_every: int = 250,
    val_gen_clips: int = 16,
    init_from: Annotated[str | None, typer.Option(help="warm-start a new run from a bundle's DiT + encoder")] = None,
    minutes: Annotated[float | None, typer.Option(help="stop after this many minutes (resumable)")] = None,
    stop_at_step: Annotated[
        int | None, typer.Option(help="stop (and checkpoint) at this step of the --steps schedule (resumable)")
    ] = None,
    bf16: bool = False,
    time_power: Annotated[
        float, typer.Option(help="flow times u = U(0,1)^p: p > 1 trains more often near the noise end")
    ] = 1.0,
    jump_weight: Annotated[
        float, typer.Option(help="weight of the jump channels' flow loss (1: jump + trajectory, as released)")
    ] = 1.0,
    new_lr_scale: Annotated[
        float, typer.Option(help="learning-rate factor of the inputs a warm start adds at zero (cond_image)")
    ] = 1.0,
    seed: int = 0,
    threads: int = 2,
    train_clips: NTrain = None,
    val_clips: NVal = 32,
    device: DeviceOpt = "auto",
    fit_probe: FitProbe = 0,
) -> None:
    """Train (or resume) the DiT together with the silhouette video encoder."""
    _threads(threads)
    device = _device(device)
    from model.train.dit_trainer import DiTTrainConfig
    from model.train.pipeline import stage_dit

    tc = DiTTrainConfig(
        steps=steps,
        batch_size=batch,
        lr=lr,
        warmup=warmup,
        val_every=val_every,
        val_gen_clips=val_gen_clips,
        max_minutes=minutes,
        stop_at_step=stop_at_step,
        bf16=bf16,
        time_power=time_power,
        jump_weight=jump_weight,
        new_lr_scale=new_lr_scale,
        seed=seed,
        init_from=init_from,
        device=device,
        fit_probe=fit_probe,
    )
    stage_dit(run, data, tc, train_clips, val_clips)


@train_app.command("bundle")
def bundle_cmd(
    run: RunOpt = Path("runs/small"),
    out: Annotated[Path, typer.Option("-o", "--out")] = Path("model/weights/small.safetensors"),
    fp16: bool = True,
    dit: Annotated[str, typer.Option(help="which DiT checkpoint: best (lowest validation EucD) or last")] = "best",
) -> None:
    """Write the run's best VAE, the chosen DiT + encoder and the statistics into one weights file."""
    import torch

    from model.train.pipeline import stage_bundle

    if dit not in ("best", "last"):
        raise typer.BadParameter("--dit must be best or last")
    p = stage_bundle(run, out, torch.float16 if fp16 else torch.float32, dit=dit)
    typer.echo(f"wrote {p} ({p.stat().st_size / 1e6:.1f} MB)")


@train_app.command("eval")
def eval_cmd(
    data: DataOpt,
    weights: Annotated[Path | None, typer.Option(help="bundle (default: the bundled small model)")] = None,
    clips: int = 200,
    split: str = "val",
    steps: int | None = None,
    guidance: float | None = None,
    noise_scale: Annotated[float | None, typer.Option(help="sampler start-noise scale (default: the preset's)")] = None,
    seed: int = 0,
    batch: int = 8,
    threads: int = 2,
    cache: Annotated[Path | None, typer.Option(help="cache directory for prepared clips")] = None,
    out: Annotated[Path | None, typer.Option("-o", "--out", help="also write the figures as JSON")] = None,
    device: DeviceOpt = "auto",
    video: Annotated[str, typer.Option(help="video condition: own (the acceptance figures), other (the next "
                                            "clip's silhouettes) or blank: an ablation")] = "own",
) -> None:
    """The acceptance figures (EucD) of a bundle on held-out clips."""
    _threads(threads)
    device = _device(device)
    from model.train.bundle import load_bundle
    from model.train.evaluate import VIDEO_CONDITIONS, evaluate_bundle, with_video_condition
    from model.train.sources import prepared_split
    from model.weights import BUNDLED_SMALL

    if video not in VIDEO_CONDITIONS:
        raise typer.BadParameter(f"one of {', '.join(VIDEO_CONDITIONS)}", param_hint="--video")
    bundle = load_bundle(weights or BUNDLED_SMALL)
    items = prepared_split(data, split, bundle.config, bundle.video_config.pool, cache, clips)
    items = with_video_condition(items, video)
    res = evaluate_bundle(bundle, items, batch_size=batch, steps=steps, guidance_scale=guidance, seed=seed,
                          noise_scale=noise_scale, device=device)
    res.update(
        {
            "weights": str(weights or BUNDLED_SMALL),
            "data": data,
            "split": split,
            "steps": steps or bundle.config.sampler.steps,
            "guidance": bundle.config.sampler.guidance_scale if guidance is None else guidance,
            "noise_scale": bundle.config.sampler.noise_scale if noise_scale is None else noise_scale,
            "device": device,
            "video_condition": video,
        }
    )
    text = json.dumps(res, indent=1)
    typer.echo(text)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
