"""Does bf16 autocast make CPU training faster without hurting the loss? (issue 5)

Trains the ``small`` VAE and DiT (+ silhouette encoder) for a few steps twice from the same
initialisation on the same batches, once in fp32 and once under bf16 autocast, and prints the
median seconds per step and the mean loss of the last half of the steps for each.

    .venv/bin/python tools/bench_train_bf16.py --run runs/small [--steps 12] [--threads 2]

Uses the run's cached prepared clips (``rdmesh train prepare``).
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.dit import RDMeshDiT  # noqa: E402
from model.flow import LatentStats  # noqa: E402
from model.train.data import collate  # noqa: E402
from model.train.dit_trainer import DiTTrainConfig, dit_step_loss  # noqa: E402
from model.train.pipeline import run_config  # noqa: E402
from model.train.sources import prepared_split  # noqa: E402
from model.train.vae_trainer import VAETrainConfig, vae_step_loss  # noqa: E402
from model.vae import RDMeshVAE  # noqa: E402
from model.video import SilhouetteEncoder  # noqa: E402


def run_vae(vae0, cfg, batches, bf16):
    vae = copy.deepcopy(vae0).train()
    opt = torch.optim.AdamW(vae.parameters(), lr=5e-4)
    tc = VAETrainConfig(bf16=bf16)
    times, losses = [], []
    torch.manual_seed(0)
    for b in batches:
        t = time.perf_counter()
        out = vae_step_loss(vae, cfg, b, tc)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        times.append(time.perf_counter() - t)
        losses.append(float(out["loss_rec_global"].detach()))
    return times, losses


def run_dit(dit0, enc0, cfg, data, bf16):
    dit, enc = copy.deepcopy(dit0).train(), copy.deepcopy(enc0).train()
    opt = torch.optim.AdamW(list(dit.parameters()) + list(enc.parameters()), lr=3e-4)
    tc = DiTTrainConfig(bf16=bf16)
    times, losses = [], []
    g = torch.Generator().manual_seed(0)
    for x, pooled in data:
        t = time.perf_counter()
        out = dit_step_loss(dit, enc, cfg, x, pooled, tc, generator=g)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        times.append(time.perf_counter() - t)
        losses.append(float(out["loss"].detach()))
    return times, losses


def summary(times, losses):
    half = len(losses) // 2
    tail = losses[half:]
    return {"s_per_step": round(statistics.median(times[1:]), 3), "loss_last_half": round(sum(tail) / len(tail), 5)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", type=Path, default=Path("runs/small"))
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--vae-batch", type=int, default=4)
    ap.add_argument("--dit-batch", type=int, default=16)
    ap.add_argument("--modes", default="fp32,bf16,bf16,fp32", help="run order (repeats expose load drift)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    cfg, enc_cfg = run_config(a.run)
    clips = prepared_split("unused", "train", cfg, enc_cfg.pool, a.run)
    g = torch.Generator().manual_seed(0)
    batches = [collate([clips[i] for i in torch.randint(len(clips), (a.vae_batch,), generator=g).tolist()])
               for _ in range(a.steps)]
    torch.manual_seed(0)
    vae0 = RDMeshVAE(cfg.vae)
    modes = a.modes.split(",")
    res = {}
    for i, m in enumerate(modes):
        res[f"vae_{m}_{i}"] = summary(*run_vae(vae0, cfg, batches, m == "bf16"))
    dit0, enc0 = RDMeshDiT(cfg.dit), SilhouetteEncoder(enc_cfg)
    stats = LatentStats.identity(cfg.vae.latent_dim, cfg.vae.latent_dim_x1)
    data = []
    for _ in range(a.steps):
        idx = torch.randint(len(clips), (a.dit_batch,), generator=g).tolist()
        x = stats.scale(torch.randn(a.dit_batch, cfg.num_tokens(1), cfg.vae.latent_channels, generator=g))
        data.append((x, torch.stack([clips[i].pooled for i in idx]).float() / 255.0))
    for i, m in enumerate(modes):
        res[f"dit_{m}_{i}"] = summary(*run_dit(dit0, enc0, cfg, data, m == "bf16"))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
