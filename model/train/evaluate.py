"""Held-out evaluation of a bundle (issue 5's acceptance figures), all EucD as :mod:`model.train.metrics`.

* ``vae_recon_eucd``: VAE reconstruction (posterior means) of the ground-truth motion, and
  ``vae_recon_first_frame_eucd`` its frame 0 (what the jump latent can carry at best);
* ``gen_eucd``: generation from the silhouette video (CFG, the preset's sampler and step count);
* ``gen_first_frame_eucd``: frame 0 of the generation (the pose rectification), and
  ``gen_jump_alignment`` the mean cosine between the generated and the true jump offset
  (:func:`~model.train.metrics.jump_alignment`: 0 when the predicted jump is unrelated to the true one);
* ``static_eucd``: the condition mesh repeated, and ``gen_over_static`` the ratio of the two;
* ``by_source``: ``gen_eucd`` and ``static_eucd``, and their first frames, over the real-asset clips and over the
  procedural ones (from the clip names of the data engine, :func:`clip_source`), when the split has both. The
  two differ in kind: the procedural motions are larger, and a model can beat the static mesh on them while not
  on real motions (model/weights/README.md, session 14).

``video_condition`` (an ablation, :func:`with_video_condition`): ``own`` (the clip's silhouettes, the
acceptance figures), ``other`` (the next clip's silhouettes: a video of a different motion) or ``blank``
(empty silhouettes). What the generation loses without its own video is what it reads from the video.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import torch
from tqdm import tqdm

from model.train.bundle import Bundle
from model.train.data import PreparedClip, collate, pooled_condition
from model.train.device import resolve_device
from model.train.generate import generate
from model.train.metrics import eucd, first_frame_eucd, jump_alignment, static_baseline
from model.train.vae_trainer import reconstruct

#: The figures of ``by_source``: its key -> the per-clip series it averages.
_BY_SOURCE = {"gen_eucd": "gen", "static_eucd": "static", "gen_first_frame_eucd": "first",
              "static_first_frame_eucd": "first_static"}


def clip_source(name: str) -> str | None:
    """``"real"`` or ``"procedural"`` for a data-engine clip name (``shard/i:family/kind/motion``, family ``real``
    for the real assets), else None (toy and interim clips)."""
    if ":" not in name:
        return None
    family = name.split(":", 1)[1].split("/", 1)[0]
    return None if not family else "real" if family == "real" else "procedural"


VIDEO_CONDITIONS = ("own", "other", "blank")


def with_video_condition(clips: Sequence[PreparedClip], mode: str) -> list[PreparedClip]:
    """The clips with their own silhouettes (``own``), clip i with clip i+1's (``other``, cyclic) or with
    empty ones (``blank``); meshes and ground truth unchanged."""
    if mode not in VIDEO_CONDITIONS:
        raise ValueError(f"video condition must be one of {VIDEO_CONDITIONS}, not {mode!r}")
    if mode == "own":
        return list(clips)
    if mode == "blank":
        return [dataclasses.replace(c, pooled=torch.zeros_like(c.pooled)) for c in clips]
    if len(clips) < 2:
        raise ValueError("video condition 'other' needs at least 2 clips")
    return [dataclasses.replace(c, pooled=clips[(i + 1) % len(clips)].pooled) for i, c in enumerate(clips)]


@torch.no_grad()
def evaluate_bundle(
    bundle: Bundle,
    clips: Sequence[PreparedClip],
    *,
    batch_size: int = 8,
    steps: int | None = None,
    guidance_scale: float | None = None,
    seed: int = 0,
    progress: bool = True,
    noise_scale: float | None = None,
    device: str = "cpu",
) -> dict[str, float]:
    """Mean figures over ``clips`` (and the wall time); the networks run on ``device`` (the bundle's
    networks are moved there), the figures are computed on the CPU."""
    cfg = bundle.config
    dev = resolve_device(device)
    for net in (bundle.vae, bundle.dit, bundle.video_encoder):
        net.to(dev)
    rec, rec1, gen, first, align, static, first_static = [], [], [], [], [], [], []
    enc_cfg = bundle.video_encoder.cfg
    t0 = time.perf_counter()
    for i in tqdm(range(0, len(clips), batch_size), desc="eval", disable=not progress):
        b = collate(clips[i : i + batch_size])
        m = b.valid_mask
        r = reconstruct(bundle.vae, cfg, b)
        rec.append(eucd(r, b.seq, b.cond, m))
        rec1.append(first_frame_eucd(r, b.seq, b.cond, m))
        cond_pooled = (pooled_condition(clips[i : i + batch_size], enc_cfg.image_size, enc_cfg.pool).to(dev)
                       if enc_cfg.cond_image else None)
        tokens = bundle.video_encoder.forward_pooled(b.pooled.to(dev), cond_pooled)
        pred = generate(cfg, bundle.vae, bundle.dit, bundle.video_encoder, bundle.stats, b.cond, m, b.graph,
                        tokens, steps=steps, guidance_scale=guidance_scale, seed=seed + i,
                        noise_scale=noise_scale)
        gen.append(eucd(pred, b.seq, b.cond, m))
        first.append(first_frame_eucd(pred, b.seq, b.cond, m))
        align.append(jump_alignment(pred, b.seq, b.cond, m))
        stat = static_baseline(b.cond, cfg.T)
        static.append(eucd(stat, b.seq, b.cond, m))
        first_static.append(first_frame_eucd(stat, b.seq, b.cond, m))
    cat = {k: torch.cat(v) for k, v in
           dict(rec=rec, rec1=rec1, gen=gen, first=first, align=align, static=static,
                first_static=first_static).items()}
    res = {
        "clips": len(clips),
        "vae_recon_eucd": float(cat["rec"].mean()),
        "vae_recon_first_frame_eucd": float(cat["rec1"].mean()),
        "gen_eucd": float(cat["gen"].mean()),
        "gen_first_frame_eucd": float(cat["first"].mean()),
        "gen_jump_alignment": float(cat["align"].mean()),
        "static_eucd": float(cat["static"].mean()),
        "static_first_frame_eucd": float(cat["first_static"].mean()),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    res["gen_over_static"] = res["gen_eucd"] / max(res["static_eucd"], 1e-12)
    sources = [clip_source(c.name) for c in clips]
    if {"real", "procedural"} <= set(sources):
        res["by_source"] = {}
        for src in ("real", "procedural"):
            sel = torch.tensor([s == src for s in sources])
            res["by_source"][src] = {"clips": int(sel.sum()), **{
                out: float(cat[key][sel].mean()) for out, key in _BY_SOURCE.items()}}
    return res
