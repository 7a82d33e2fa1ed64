"""DiT training, together with the built-in silhouette encoder, on latents of a frozen VAE.

Rectified-flow loss on the rescaled jump and trajectory channels (x0 clean and given), the video
condition dropped (zero tokens, the sampler's null) with p = 0.1 for classifier-free guidance, the
network fed the warped time it is sampled at (consistent with the sampler's grid). AdamW with
warm-up and cosine decay; validation every K steps: the flow loss at fixed noise and times, and the
generation EucD of a few held-out clips through the whole sampler. Resumable like the VAE stage:
``dit_last.pt``, ``dit_best.pt`` (lowest validation generation EucD), ``dit_log.jsonl``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from model import flow
from model.config import ModelConfig
from model.dit import RDMeshDiT
from model.flow import LatentStats
from model.train.checkpoint import JSONLLogger, last_val_step, load_checkpoint, save_checkpoint
from model.train.data import PreparedClip, collate, pooled_condition
from model.train.device import autocast, device_name, resolve_device
from model.train.generate import generate
from model.train.metrics import eucd, first_frame_eucd, jump_alignment
from model.train.schedule import StepFitter, warmup_cosine
from model.vae import RDMeshVAE
from model.video import SilhouetteEncoder, SilhouetteEncoderConfig
from model.video.silhouette_encoder import ADDED_PREFIX


@dataclass(frozen=True)
class DiTTrainConfig:
    """Hyper-parameters of :func:`train_dit`."""

    steps: int = 4000
    batch_size: int = 16
    lr: float = 3e-4
    min_lr_ratio: float = 0.05
    warmup: int = 200
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    p_drop_video: float = 0.1
    # flow times u = U(0, 1) ** time_power: > 1 puts more steps near the noise end, where only the
    # video tells the motion apart (the flow loss of the rest is mostly predictable from x0)
    time_power: float = 1.0
    # weight of the jump channels' flow loss against the trajectory channels' (1: the paper's sum)
    jump_weight: float = 1.0
    val_every: int = 250
    val_gen_clips: int = 16
    ckpt_every: int = 50
    bf16: bool = False
    seed: int = 0
    max_minutes: float | None = None  # stop (and checkpoint) after this much wall time in this call
    stop_at_step: int | None = None  # stop (and checkpoint) at this step of the schedule (resumable)
    init_from: str | None = None  # a bundle whose DiT and encoder start a new run (warm start)
    # learning-rate factor of the inputs a warm start adds at zero (the encoder's ``cond_*`` embeddings):
    # Adam moves a weight by about lr per step, so at the warm start's small lr they would barely grow
    new_lr_scale: float = 1.0
    device: str = "cpu"  # "cpu", "cuda[:i]" or "auto" (model.train.device.resolve_device)
    # > 0 (with max_minutes): fit ``steps`` to the time budget from this many timed steps
    # (model.train.schedule.StepFitter); the fitted count is logged and kept on resume
    fit_probe: int = 0


def flow_times(b: int, tc: DiTTrainConfig, generator: torch.Generator | None = None) -> torch.Tensor:
    """(B,) flow times u = U(0, 1) ** ``tc.time_power`` (1: uniform, as released)."""
    return torch.rand(b, generator=generator) ** tc.time_power


def dit_step_loss(
    dit: RDMeshDiT,
    encoder: SilhouetteEncoder,
    cfg: ModelConfig,
    x_start: torch.Tensor,
    pooled: torch.Tensor,
    tc: DiTTrainConfig,
    generator: torch.Generator | None = None,
    noise: torch.Tensor | None = None,
    u: torch.Tensor | None = None,
    drop: torch.Tensor | None = None,
    cond_pooled: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """x_start: (B, K, C) rescaled latents, pooled: (B, T, s, s), cond_pooled: (B, s, s) the condition
    meshes' silhouettes (an encoder with ``cond_image``) -> batch-mean flow losses.

    Runs on ``x_start``'s device; the random draws come from the (CPU) ``generator`` whatever the device."""
    b, dev = x_start.shape[0], x_start.device
    if drop is None:
        drop = torch.rand(b, generator=generator) < tc.p_drop_video
    if noise is None:
        noise = torch.randn(x_start.shape, generator=generator)
    if u is None:
        u = flow_times(b, tc, generator)
    drop, noise, u, pooled = drop.to(dev), noise.to(dev), u.to(dev), pooled.to(dev)
    cond_pooled = None if cond_pooled is None else cond_pooled.to(dev)
    with autocast(tc.bf16, dev):
        tokens = encoder.forward_pooled(pooled, cond_pooled)
        out = flow.rf_training_loss(
            lambda x, t, v: dit(x, t, v).float(),
            x_start,
            tokens,
            cfg.vae.latent_dim,
            cfg.vae.latent_dim_x1,
            noise=noise,
            u=u,
            drop_video=drop,
            warped_time_input=True,
            jump_weight=tc.jump_weight,
        )
    return {k: v.float().mean() for k, v in out.items()}


@torch.no_grad()
def validate_dit(
    cfg: ModelConfig,
    vae: RDMeshVAE,
    dit: RDMeshDiT,
    encoder: SilhouetteEncoder,
    stats: LatentStats,
    val_latents: torch.Tensor,
    val_clips: Sequence[PreparedClip],
    gen_clips: int,
    tc: DiTTrainConfig,
    val_cond: torch.Tensor | None = None,
) -> dict[str, float]:
    """Flow loss at fixed noise / times over the validation latents and generation EucD of a few clips
    (``val_cond``: the clips' pooled condition silhouettes, for an encoder with ``cond_image``)."""
    dit.eval()
    encoder.eval()
    dev = next(dit.parameters()).device
    g = torch.Generator().manual_seed(1234)
    losses, jump = [], []
    for i in range(0, len(val_clips), tc.batch_size):
        items = val_clips[i : i + tc.batch_size]
        x = stats.scale(val_latents[i : i + len(items)]).to(dev)
        pooled = torch.stack([it.pooled for it in items]).float() / 255.0
        n = len(items)
        out = dit_step_loss(
            dit, encoder, cfg, x, pooled, tc,
            noise=torch.randn(x.shape, generator=g), u=torch.rand(n, generator=g),
            drop=torch.zeros(n, dtype=torch.bool),
            cond_pooled=None if val_cond is None else val_cond[i : i + n],
        )
        losses.append(float(out["mse_x1"] + out["mse_xt"]) * n)  # unweighted, comparable across runs
        jump.append(float(out["mse_x1"]) * n)
    res = {"flow_loss": sum(losses) / max(1, len(val_clips)), "flow_loss_jump": sum(jump) / max(1, len(val_clips))}
    if gen_clips > 0:
        e, f, a = [], [], []
        for i in range(0, min(gen_clips, len(val_clips)), 8):
            j = min(i + 8, gen_clips)
            b = collate(val_clips[i:j])
            tokens = encoder.forward_pooled(b.pooled.to(dev), None if val_cond is None else val_cond[i:j].to(dev))
            pred = generate(cfg, vae, dit, encoder, stats, b.cond, b.valid_mask, b.graph, tokens, seed=0)
            e.append(eucd(pred, b.seq, b.cond, b.valid_mask))
            f.append(first_frame_eucd(pred, b.seq, b.cond, b.valid_mask))
            a.append(jump_alignment(pred, b.seq, b.cond, b.valid_mask))
        res["gen_eucd"] = float(torch.cat(e).mean())
        res["gen_first_frame_eucd"] = float(torch.cat(f).mean())
        res["gen_jump_alignment"] = float(torch.cat(a).mean())
    dit.train()
    encoder.train()
    return res


def train_dit(
    cfg: ModelConfig,
    enc_cfg: SilhouetteEncoderConfig,
    vae: RDMeshVAE,
    stats: LatentStats,
    train_latents: torch.Tensor,
    train: Sequence[PreparedClip],
    val_latents: torch.Tensor,
    val: Sequence[PreparedClip],
    run_dir: str | Path,
    tc: DiTTrainConfig = DiTTrainConfig(),
    progress: bool = True,
) -> tuple[RDMeshDiT, SilhouetteEncoder]:
    """Train (or resume) the DiT and the silhouette encoder in ``run_dir``; returns the best pair."""
    torch.manual_seed(tc.seed)
    run = Path(run_dir)
    last, best = run / "dit_last.pt", run / "dit_best.pt"
    log = JSONLLogger(run / "dit_log.jsonl")
    device = resolve_device(tc.device)
    vae.eval().requires_grad_(False).to(device)
    dit, encoder = RDMeshDiT(cfg.dit).to(device), SilhouetteEncoder(enc_cfg).to(device)
    params = list(dit.parameters()) + list(encoder.parameters())
    new = [p for m in encoder.added_inputs() for p in m.parameters()] if tc.init_from else []
    old = [p for p in params if all(p is not q for q in new)]
    groups = [{"params": old, "lr_scale": 1.0}] + ([{"params": new, "lr_scale": tc.new_lr_scale}] if new else [])
    opt = torch.optim.AdamW(groups, lr=tc.lr, weight_decay=tc.weight_decay)
    gen = torch.Generator().manual_seed(tc.seed)
    step, best_score, elapsed = 0, float("inf"), 0.0
    fitted_total = None
    train_cond = val_cond = None
    if enc_cfg.cond_image:  # rendered once: (n, s, s) uint8 / float
        train_cond = (pooled_condition(train, enc_cfg.image_size, enc_cfg.pool) * 255).round().to(torch.uint8)
        val_cond = pooled_condition(val, enc_cfg.image_size, enc_cfg.pool)
    if last.is_file():
        st = load_checkpoint(last)
        dit.load_state_dict(st["dit"])
        encoder.load_state_dict(st["encoder"])
        opt.load_state_dict(st["optim"])
        gen.set_state(st["generator"])
        step, best_score, elapsed = st["step"], st["best_score"], st["elapsed_s"]
        fitted_total = st.get("total_steps")
        log.log("resume", step=step)
    else:
        if tc.init_from:
            from model.train.bundle import load_bundle

            b = load_bundle(tc.init_from)
            dit.load_state_dict(b.dit.state_dict())
            # an encoder that adds inputs (``cond_image``) starts them at zero: only those may be missing
            missing, unexpected = encoder.load_state_dict(b.video_encoder.state_dict(), strict=False)
            if unexpected or any(not k.startswith(ADDED_PREFIX) for k in missing):
                raise ValueError(f"encoder of {tc.init_from} does not fit: missing {missing}, unexpected {unexpected}")
        log.log("start", config=cfg.to_dict(), encoder=dataclasses.asdict(enc_cfg),
                train=dataclasses.asdict(tc), n_train=len(train), n_val=len(val), device=device_name(device))
        if tc.init_from and val:
            # the warm start is a candidate too: a run that never beats it keeps it as its best
            v = validate_dit(cfg, vae, dit, encoder, stats, val_latents, val, tc.val_gen_clips, tc, val_cond)
            log.log("val", step=0, elapsed_s=0.0, **v)
            best_score = v.get("gen_eucd", v["flow_loss"])
            save_checkpoint(best, {"dit": dit.state_dict(), "encoder": encoder.state_dict(), "step": 0, "val": v})
    x_train = stats.scale(train_latents).to(device)

    def state() -> dict:
        return {"dit": dit.state_dict(), "encoder": encoder.state_dict(), "optim": opt.state_dict(),
                "generator": gen.get_state(), "step": step, "best_score": best_score,
                "elapsed_s": elapsed, "config": cfg.to_json(), "encoder_config": enc_cfg.to_json(),
                "total_steps": fitter.total if fitter.fitted else None}

    fitter = StepFitter(tc.steps, tc.max_minutes, tc.fit_probe)
    if fitted_total is not None:
        fitter.total, fitter.fitted = int(fitted_total), True
    t_call = time.perf_counter()
    t_mark = t_call
    bar = tqdm(total=fitter.total, initial=step, desc="dit", disable=not progress, dynamic_ncols=True)
    dit.train()
    encoder.train()
    try:
        while step < fitter.total:
            if tc.max_minutes is not None and time.perf_counter() - t_call > 60 * tc.max_minutes:
                log.log("time_limit", step=step)
                break
            if tc.stop_at_step is not None and step >= tc.stop_at_step:
                break
            lr = warmup_cosine(step, fitter.total, tc.warmup, tc.lr, tc.min_lr_ratio)
            for g in opt.param_groups:
                g["lr"] = lr * g.get("lr_scale", 1.0)
            idx = torch.randint(len(train), (tc.batch_size,), generator=gen)
            pooled = torch.stack([train[i].pooled for i in idx.tolist()]).to(device).float() / 255.0
            cond_pooled = None if train_cond is None else train_cond[idx].float() / 255.0
            x_start = x_train[idx.to(device)]
            losses = dit_step_loss(dit, encoder, cfg, x_start, pooled, tc, generator=gen, cond_pooled=cond_pooled)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            gnorm = torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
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
            bar.set_postfix(loss=f"{rec['loss']:.4f}")
            if step % tc.val_every == 0 or step == fitter.total:
                v = validate_dit(cfg, vae, dit, encoder, stats, val_latents, val, tc.val_gen_clips, tc, val_cond)
                log.log("val", step=step, elapsed_s=round(elapsed, 1), **v)
                score = v.get("gen_eucd", v["flow_loss"])
                if score < best_score:
                    best_score = score
                    save_checkpoint(best, {"dit": dit.state_dict(), "encoder": encoder.state_dict(),
                                           "step": step, "val": v})
                t_mark = time.perf_counter()
            if step % tc.ckpt_every == 0:
                save_checkpoint(last, state())
        if step > 0 and step % tc.val_every != 0 and step != fitter.total and last_val_step(log) != step:
            v = validate_dit(cfg, vae, dit, encoder, stats, val_latents, val, tc.val_gen_clips, tc, val_cond)
            log.log("val", step=step, elapsed_s=round(elapsed, 1), **v)
            score = v.get("gen_eucd", v["flow_loss"])
            if score < best_score:
                best_score = score
                save_checkpoint(best, {"dit": dit.state_dict(), "encoder": encoder.state_dict(), "step": step,
                                       "val": v})
    finally:
        save_checkpoint(last, state())
        bar.close()
    if best.is_file():
        st = load_checkpoint(best)
        dit.load_state_dict(st["dit"])
        encoder.load_state_dict(st["encoder"])
    return dit.eval(), encoder.eval()
