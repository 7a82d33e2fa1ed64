"""VAE training: separate jump and trajectory reconstruction terms plus KL (1e-6), AdamW with warm-up
and cosine decay, optional bf16 autocast, validation EucD every K steps, resumable checkpoints.

The run directory holds ``vae_last.pt`` (resume point), ``vae_best.pt`` (lowest validation EucD)
and ``vae_log.jsonl``. Re-running with the same directory continues where it stopped.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from model.config import ModelConfig
from model.train.checkpoint import JSONLLogger, last_val_step, load_checkpoint, save_checkpoint
from model.train.data import Batch, PreparedClip, collate
from model.train.device import autocast, batch_to, device_name, resolve_device
from model.train.metrics import eucd
from model.train.schedule import StepFitter, warmup_cosine
from model.vae import RDMeshVAE, vae_loss


@dataclass(frozen=True)
class VAETrainConfig:
    """Hyper-parameters of :func:`train_vae`."""

    steps: int = 3000
    batch_size: int = 4
    lr: float = 5e-4
    min_lr_ratio: float = 0.05
    warmup: int = 100
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    alpha_recon_x1: float = 1.0  # weight of the jump term (the release trains with 0.1)
    alpha_kl: float = 1e-6
    # Decode posterior samples (the release) or the means (a deterministic auto-encoder with the KL as a
    # weak pull on the means). With KL weight 1e-6 and a short schedule, sampling let the posterior
    # std grow to ~20 while the decoder learned to ignore x1/xt (measured, model/weights/README.md).
    sample_posterior: bool = True
    val_every: int = 250
    ckpt_every: int = 50
    bf16: bool = False
    seed: int = 0
    max_minutes: float | None = None  # stop (and checkpoint) after this much wall time in this call
    stop_at_step: int | None = None  # stop (and checkpoint) at this step of the schedule (resumable)
    init_from: str | None = None  # a bundle whose VAE starts a new run (warm start; fresh optimiser)
    device: str = "cpu"  # "cpu", "cuda[:i]" or "auto" (model.train.device.resolve_device)
    # > 0 (with max_minutes): fit ``steps`` to the time budget from this many timed steps
    # (model.train.schedule.StepFitter); the fitted count is logged and kept on resume
    fit_probe: int = 0


def vae_step_loss(vae: RDMeshVAE, cfg: ModelConfig, batch: Batch, tc: VAETrainConfig) -> dict[str, torch.Tensor]:
    """Forward one batch (posterior sampled) and return :func:`model.vae.vae_loss`'s dict.

    The batch must be on the VAE's device (:func:`model.train.device.batch_to`)."""
    k = cfg.num_tokens(int(batch.valid_mask.sum(-1).max()))
    with autocast(tc.bf16, batch.pc.device):
        out = vae(batch.pc, batch.valid_mask, batch.graph, k, sample_posterior=tc.sample_posterior)
    out = {key: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for key, v in out.items()}
    return vae_loss(
        batch.pc, batch.valid_mask, out, alpha_recon_x1=tc.alpha_recon_x1, alpha_kl=tc.alpha_kl
    )


@torch.no_grad()
def reconstruct(vae: RDMeshVAE, cfg: ModelConfig, batch: Batch, bf16: bool = False) -> torch.Tensor:
    """Deterministic reconstruction (posterior means): (B, T, N, 3) in the normalised space, computed on
    the VAE's device and returned on the batch's."""
    k = cfg.num_tokens(int(batch.valid_mask.sum(-1).max()))
    home = batch.pc.device
    batch = batch_to(batch, next(vae.parameters()).device)
    with autocast(bf16, batch.pc.device):
        enc = vae.encode(batch.pc, batch.valid_mask, batch.graph, k, sample_posterior=False)
        dec = vae.decode(enc.latent, batch.cond, enc.e0)
    return dec.recon.float().to(home)


@torch.no_grad()
def validate_vae(
    vae: RDMeshVAE, cfg: ModelConfig, clips: Sequence[PreparedClip], batch_size: int = 4, bf16: bool = False
) -> dict[str, float]:
    """Mean reconstruction EucD (and its worst clip) over ``clips``."""
    was_training = vae.training
    vae.eval()
    scores = []
    for i in range(0, len(clips), batch_size):
        b = collate(clips[i : i + batch_size])
        scores.append(eucd(reconstruct(vae, cfg, b, bf16), b.seq, b.cond, b.valid_mask))
    vae.train(was_training)
    s = torch.cat(scores)
    return {"eucd": float(s.mean()), "eucd_max": float(s.max()), "clips": int(s.numel())}


def train_vae(
    cfg: ModelConfig,
    train: Sequence[PreparedClip],
    val: Sequence[PreparedClip],
    run_dir: str | Path,
    tc: VAETrainConfig = VAETrainConfig(),
    progress: bool = True,
) -> RDMeshVAE:
    """Train (or resume training of) the VAE of ``cfg`` in ``run_dir``; returns the best VAE."""
    torch.manual_seed(tc.seed)
    run = Path(run_dir)
    last, best = run / "vae_last.pt", run / "vae_best.pt"
    log = JSONLLogger(run / "vae_log.jsonl")
    device = resolve_device(tc.device)
    vae = RDMeshVAE(cfg.vae).to(device)
    opt = torch.optim.AdamW(vae.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    gen = torch.Generator().manual_seed(tc.seed)
    step, best_score, elapsed = 0, float("inf"), 0.0
    fitted_total = None
    if last.is_file():
        st = load_checkpoint(last)
        vae.load_state_dict(st["model"])
        opt.load_state_dict(st["optim"])
        gen.set_state(st["generator"])
        torch.set_rng_state(st["torch_rng"])
        step, best_score, elapsed = st["step"], st["best_score"], st["elapsed_s"]
        fitted_total = st.get("total_steps")
        log.log("resume", step=step)
    else:
        if tc.init_from:
            from model.train.bundle import load_bundle

            vae.load_state_dict(load_bundle(tc.init_from).vae.state_dict())
        log.log("start", config=cfg.to_dict(), train=dataclasses.asdict(tc), n_train=len(train), n_val=len(val),
                device=device_name(device))
        if tc.init_from and val:
            # the warm start is a candidate too: a run that never beats it keeps it as its best
            v = validate_vae(vae, cfg, val, bf16=tc.bf16)
            log.log("val", step=0, elapsed_s=0.0, **v)
            best_score = v["eucd"]
            save_checkpoint(best, {"model": vae.state_dict(), "step": 0, "val": v, "config": cfg.to_json()})

    def state() -> dict:
        return {
            "model": vae.state_dict(),
            "optim": opt.state_dict(),
            "generator": gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "step": step,
            "best_score": best_score,
            "elapsed_s": elapsed,
            "config": cfg.to_json(),
            "total_steps": fitter.total if fitter.fitted else None,
        }

    fitter = StepFitter(tc.steps, tc.max_minutes, tc.fit_probe)
    if fitted_total is not None:
        fitter.total, fitter.fitted = int(fitted_total), True
    t_call = time.perf_counter()
    t_mark = t_call
    bar = tqdm(total=fitter.total, initial=step, desc="vae", disable=not progress, dynamic_ncols=True)
    vae.train()
    try:
        while step < fitter.total:
            if tc.max_minutes is not None and time.perf_counter() - t_call > 60 * tc.max_minutes:
                log.log("time_limit", step=step)
                break
            if tc.stop_at_step is not None and step >= tc.stop_at_step:
                break
            lr = warmup_cosine(step, fitter.total, tc.warmup, tc.lr, tc.min_lr_ratio)
            for g in opt.param_groups:
                g["lr"] = lr
            idx = torch.randint(len(train), (tc.batch_size,), generator=gen).tolist()
            batch = batch_to(collate([train[i] for i in idx]), device)
            losses = vae_step_loss(vae, cfg, batch, tc)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            gnorm = torch.nn.utils.clip_grad_norm_(vae.parameters(), tc.grad_clip)
            opt.step()
            step += 1
            now = time.perf_counter()
            elapsed += now - t_mark
            t_mark = now
            if (fit := fitter.update(step, elapsed)) is not None:
                log.log("fit_steps", step=step, total_steps=fit, budget_minutes=tc.max_minutes)
                bar.total = fit
            rec = {k: round(float(v.detach()), 6) for k, v in losses.items()}
            log.log("train", step=step, lr=lr, grad_norm=float(gnorm), elapsed_s=round(elapsed, 1), **rec)
            bar.update(1)
            bar.set_postfix(loss=f"{rec['loss']:.4f}", rec=f"{rec['loss_rec_global']:.4f}")
            if step % tc.val_every == 0 or step == fitter.total:
                v = validate_vae(vae, cfg, val, bf16=tc.bf16)
                log.log("val", step=step, elapsed_s=round(elapsed, 1), **v)
                if v["eucd"] < best_score:
                    best_score = v["eucd"]
                    save_checkpoint(best, {"model": vae.state_dict(), "step": step, "val": v,
                                           "config": cfg.to_json()})
                t_mark = time.perf_counter()  # validation time is not training time
            if step % tc.ckpt_every == 0:
                save_checkpoint(last, state())
        if step > 0 and step % tc.val_every != 0 and step != fitter.total and last_val_step(log) != step:
            v = validate_vae(vae, cfg, val, bf16=tc.bf16)  # the state this call stops at is validated too
            log.log("val", step=step, elapsed_s=round(elapsed, 1), **v)
            if v["eucd"] < best_score:
                best_score = v["eucd"]
                save_checkpoint(best, {"model": vae.state_dict(), "step": step, "val": v, "config": cfg.to_json()})
    finally:
        save_checkpoint(last, state())
        bar.close()
    if best.is_file():
        vae.load_state_dict(load_checkpoint(best)["model"])
    return vae.eval()
