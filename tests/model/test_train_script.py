"""`make train`'s script, run for real at a toy size: the default stages, and the optional third stage from the
bundled weights.

`tools/train_small.sh` chains the `rdmesh` commands; this runs its stage-3 path (the real-heavy data mix,
session 18; off unless ``DIT3_STEPS`` is set) end to end with a handful of generated clips and two DiT steps,
and checks what the stage promises: its own mix with the val/test splits of the main data linked in, the
stage-2 bundle's VAE and latent statistics kept, the DiT trained from the stage-2 DiT, the held-out
evaluation written.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

from model.train.bundle import load_bundle
from worker.assets import default_assets_root
from worker.pipeline import BUNDLED_WEIGHTS

ROOT = Path(__file__).resolve().parents[2]


def _script(env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(ROOT / "tools/train_small.sh")], cwd=ROOT, env=dict(os.environ, **env),
                          capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)


def test_stage_three_alone_needs_its_step_count(tmp_path: Path) -> None:
    res = _script({"STAGE3_FROM": str(BUNDLED_WEIGHTS), "RUN": str(tmp_path / "run"), "DATA": str(tmp_path / "d")})
    assert res.returncode == 2 and "DIT3_STEPS" in res.stderr
    assert not (tmp_path / "d").exists() and not (tmp_path / "run").exists()  # refused before any work


def test_stage_three_trains_from_a_stage_two_bundle(tmp_path: Path) -> None:
    res = _script(dict(BIN=str(Path(sys.executable).parent), RUN=str(tmp_path / "run"), DATA=str(tmp_path / "data"),
                       DATA3=str(tmp_path / "mix"), OUT=str(tmp_path / "out.safetensors"), JOBS="1", THREADS="2",
                       N_TRAIN="6", N_VAL="2", N_TEST="2", DIT3_STEPS="2", DIT3_LR="0.05",
                       STAGE3_FROM=str(BUNDLED_WEIGHTS)))
    assert res.returncode == 0, res.stderr[-4000:]

    mix = tmp_path / "mix"
    # the real-heavy share where the real assets are beside the checkout (else the engine makes procedural clips only)
    real = 0.75 if (default_assets_root() / "manifest.json").exists() else None
    assert json.loads((mix / "train/dataset.json").read_text())["config"]["mix"].get("real") == real
    for split in ("val", "test"):
        assert (mix / split).is_symlink() and (mix / split).resolve() == (tmp_path / "data" / split).resolve()
    assert not (tmp_path / "data/train").exists()  # stages 1-2 (and their training data) were skipped

    before, after = load_bundle(BUNDLED_WEIGHTS), load_bundle(tmp_path / "out.safetensors")
    for name, t in before.vae.state_dict().items():
        assert torch.equal(t, after.vae.state_dict()[name]), name
    for key, t in before.stats.to_dict().items():
        assert torch.equal(torch.as_tensor(t), torch.as_tensor(after.stats.to_dict()[key])), key
    moved = [n for n, t in before.dit.state_dict().items() if not torch.equal(t, after.dit.state_dict()[n])]
    assert moved, "stage 3 did not train the DiT"

    log = [json.loads(line) for line in (tmp_path / "run/stage3/dit_log.jsonl").read_text().splitlines()]
    assert max(r["step"] for r in log if r["kind"] == "train") == 2
    report = json.loads((tmp_path / "run/stage3/eval.json").read_text())
    assert report["clips"] == 2
    # by_source splits a split that holds both kinds of clip (model/train/evaluate.py); without the real assets
    # beside the checkout every clip is procedural
    if real is None:
        assert "by_source" not in report
    else:
        assert set(report.get("by_source", {})) <= {"real", "procedural"}


def test_default_recipe_runs_to_its_step_counts_and_stops_at_a_cap(tmp_path: Path) -> None:
    """Stages 1-2 at a toy size. The VAE stops at VAE_STOP of VAE_STEPS' schedule; a stage that its wall-time
    cap cuts short stops the script (exit 3) before the next stage trains on it, and running it again resumes."""
    env = dict(BIN=str(Path(sys.executable).parent), RUN=str(tmp_path / "run"), DATA="interim",  # no generation
               OUT=str(tmp_path / "out.safetensors"), THREADS="2", N_TRAIN="6", N_VAL="2", N_TEST="2",
               VAE_STEPS="4", VAE_STOP="3", DIT_STEPS="2", DIT2_STEPS="2")
    run = tmp_path / "run"
    cut = _script(dict(env, VAE_MIN="1e-9"))  # the cap is checked before each step: it stops before the first
    assert cut.returncode == 3, cut.stderr[-4000:]
    assert "the VAE stage stopped at step 0 of 3" in cut.stderr
    assert not (run / "latents.pt").exists() and not (run / "dit_log.jsonl").exists()

    res = _script(env)
    assert res.returncode == 0, res.stderr[-4000:]
    vae_log = [json.loads(line) for line in (run / "vae_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in vae_log if r["kind"] == "train"] == [1, 2, 3]
    for d in (run, run / "stage2"):
        log = [json.loads(line) for line in (d / "dit_log.jsonl").read_text().splitlines()]
        assert max(r["step"] for r in log if r["kind"] == "train") == 2
    assert load_bundle(tmp_path / "out.safetensors").config.name == "small"
    marks = [line.split(" ", 2)[2] for line in (run / "make_train_times.log").read_text().splitlines()]
    assert marks[0] == "start" and "the VAE stage stopped at step 0 of 3" in marks
    assert marks[-8:] == ["start", "prepare", "vae", "latents", "dit", "dit stage 2", "bundle and eval", "done"]
