"""The ``official`` preset end to end on the CPU: `rdmesh animate --preset official` with tiny checkpoints.

The R-DMesh side is an official-layout checkpoint directory (``ckpts/rf_model``, ``ckpts/dvae``,
``ckpts/dvae_factors``: official-format.md §1.1) built from the parity fixtures (the release's tiny
VAE and DiT); the Wan side a tiny random Wan2.2-layout model saved with ``save_pretrained``. The
fixture DiT projects 3,072-wide Wan features; the tiny Wan is 32 wide, so the DiT's ``dit_proj``
keeps its first 32 input columns (every other tensor is the fixture's). Both are found through the
settings (``RDMESH_OFFICIAL_CHECKPOINTS``, ``RDMESH_WAN_DIR``), as a GPU worker finds the real ones.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("diffusers", reason="the official preset needs the optional extra: pip install '.[wan]'")

from tests.conftest import ROOT  # noqa: E402
from tests.model.wan_tiny import TINY_TRANSFORMER, TINY_VAE, build_tiny_wan  # noqa: E402

FIXTURES = ROOT / "tests" / "fixtures" / "official"
VIDEO = ROOT / "examples" / "robot_dance" / "video.mp4"


def _fixture(name: str) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    path = FIXTURES / name
    if not path.exists():
        pytest.skip(f"official fixtures missing: {path}")
    return load_file(str(path))


def build_official_ckpts(root: Path, video_dim: int) -> Path:
    """An official-layout checkpoint tree under ``root/ckpts`` from the parity fixtures."""
    cfgs = json.loads((FIXTURES / "configs.json").read_text())
    ck = root / "ckpts"
    for d in ("rf_model/rdmeshdit", "dvae/tiny_vae", "dvae_factors"):
        (ck / d).mkdir(parents=True)
    training_config = {
        "vae_config": cfgs["vae_config"],
        "rf_config": cfgs["rf_config"],
        "training_args": {"exp_name": "rdmeshdit", "vae_exp_dependency": "tiny_vae", "vae_epoch_dependency": "f"},
    }
    (ck / "rf_model" / "rdmeshdit" / "training_config.json").write_text(json.dumps(training_config))
    opt = argparse.Namespace(num_t=8, exp_name="tiny_vae")  # a per-epoch-style wrapped file
    torch.save({"epoch": 1, "model_state_dict": _fixture("vae_state.safetensors"), "opt": opt},
               ck / "dvae" / "tiny_vae" / "dvae_f.pth")
    dit = _fixture("dit_state.safetensors")
    assert dit["dit_proj.weight"].shape[1] == 3072  # the release's Wan width
    dit["dit_proj.weight"] = dit["dit_proj.weight"][:, :video_dim].contiguous()
    torch.save({"epoch": 7, "model_state_dict": dit}, ck / "rf_model" / "rdmeshdit" / "rf_epoch_f.pth")
    rio = _fixture("rf_io.safetensors")
    stats = {k: rio[f"in.{k}"].tolist() for k in ("f0_mean", "f0_std", "f1_mean", "f1_std", "ft_mean", "ft_std")}
    (ck / "dvae_factors" / "tiny_vae_f.json").write_text(json.dumps(stats))
    return root


@pytest.fixture(scope="module")
def official_env(tmp_path_factory):
    root = tmp_path_factory.mktemp("official")
    wan_dir = build_tiny_wan(root / "wan")
    width = TINY_TRANSFORMER["num_attention_heads"] * TINY_TRANSFORMER["attention_head_dim"]
    ckpts = build_official_ckpts(root / "rdmesh", width)
    arch = root / "wan_arch.json"
    arch.write_text(json.dumps({"transformer": TINY_TRANSFORMER, "vae": TINY_VAE}))
    import trimesh

    mesh = root / "ball.glb"
    trimesh.creation.icosphere(subdivisions=2, radius=0.5).export(mesh)
    return {
        "RDMESH_OFFICIAL_CHECKPOINTS": str(ckpts),
        "RDMESH_WAN_DIR": str(wan_dir),
        "RDMESH_WAN_ARCH": str(arch),
        "RDMESH_WAN_BLOCK": "1",
        "mesh": mesh,
        "root": root,
    }


@pytest.fixture
def settings(official_env, monkeypatch):
    from worker import pipeline

    for k, v in official_env.items():
        if k.startswith("RDMESH_"):
            monkeypatch.setenv(k, v)
    monkeypatch.delenv("RDMESH_WEIGHTS", raising=False)
    saved = dict(pipeline._RUNNERS)
    pipeline._RUNNERS.clear()
    yield official_env
    pipeline._RUNNERS.clear()
    pipeline._RUNNERS.update(saved)


def test_official_runner_loads_both_sides_from_the_settings(settings):
    from model.video.wan import WanVideoEncoder
    from worker.pipeline import get_runner

    runner = get_runner("official", "cpu")
    assert runner is get_runner("official", "cpu")  # loaded once per process
    assert isinstance(runner.video_encoder, WanVideoEncoder) and runner.video_encoder.block == 1
    assert runner.cfg.T == 8 and runner.cfg.image_size == 256 and runner.cfg.dit.video_dim == 32
    # the fixture networks were loaded strictly: the VAE and the DiT's other tensors are the fixture's
    vae_sd = _fixture("vae_state.safetensors")
    for k, v in runner.vae.state_dict().items():
        assert torch.equal(v, vae_sd[k].float()), k
    dit_sd = _fixture("dit_state.safetensors")
    assert torch.equal(runner.dit.state_dict()["dit_proj.weight"], dit_sd["dit_proj.weight"][:, :32])
    assert torch.equal(runner.dit.state_dict()["output_proj.weight"], dit_sd["output_proj.weight"])


def test_video_tokens_follow_the_release_layout(settings):
    from worker.pipeline import get_runner
    from worker.video import read_frames

    runner = get_runner("official", "cpu")
    clip = read_frames(VIDEO, num_frames=runner.cfg.T)
    tokens = runner.video_encoder(clip.rgb)
    # T + 1 = 9 frames → 3 latent frames of 16 × 16 → 3 · 8 · 8 tokens of the Wan width
    assert tokens.shape == (1, 3 * 8 * 8, 32) and torch.isfinite(tokens).all()
    shifted = runner.video_encoder(clip.rgb[::-1].copy())
    assert (shifted - tokens).abs().max() > 1e-3  # the features depend on the video


def test_cli_animate_preset_official_writes_a_valid_glb(settings, gltf_validator, tmp_path):
    from typer.testing import CliRunner

    from worker.cli import app

    out = tmp_path / "ball.glb"
    result = CliRunner().invoke(
        app, ["animate", str(settings["mesh"]), str(VIDEO), "-o", str(out), "--preset", "official", "--steps", "4",
              "--no-progress", "--windows", "single"]
    )
    assert result.exit_code == 0, result.output
    report = json.loads(out.with_name("ball_report.json").read_text())
    assert report["model"]["preset"] == "official" and report["model"]["T"] == 8
    assert report["params"]["preset"] == "official"
    assert report["output"]["frames"] == 8
    assert report["timings_s"]["model.encode_video"] > 0
    (rep,) = gltf_validator.validate(out)
    assert rep["errors"] == 0, rep["messages"]
    from worker.meshio import load_mesh

    mesh = load_mesh(out)
    assert mesh.n_vertices == 162
    # The video is longer than the checkpoint's 8 frames: by default, chained windows (overlap T/4 = 2).
    chained = tmp_path / "chained.glb"
    result = CliRunner().invoke(
        app, ["animate", str(settings["mesh"]), str(VIDEO), "-o", str(chained), "--preset", "official", "--steps", "4",
              "--no-progress", "--no-preview", "--max-frames", "20"]
    )
    assert result.exit_code == 0, result.output
    report = json.loads(chained.with_name("chained_report.json").read_text())
    assert report["output"]["frames"] == 20
    assert [(w["start_frame"], w["frames"]) for w in report["windows"]] == [(0, 8), (6, 8), (12, 8)]


def test_official_frames_are_composited_over_black(settings):
    """The Wan encoder gets the RGB frames with the segmented subject over black (the release's input)."""
    from worker.pipeline import _over_black

    rgb = np.full((2, 4, 4, 3), 200, dtype=np.uint8)
    masks = np.zeros((2, 4, 4), dtype=np.float32)
    masks[:, 1:3, 1:3] = 1.0
    out = _over_black(rgb, masks, 3)
    assert out.shape == (3, 4, 4, 3) and out.dtype == np.uint8
    assert (out[:, 1:3, 1:3] == 200).all() and out[:, 0].max() == 0 and np.array_equal(out[2], out[1])


def test_official_preset_without_settings_is_a_typed_error(monkeypatch):
    from worker import pipeline
    from worker.errors import InvalidParameters

    for k in ("RDMESH_OFFICIAL_CHECKPOINTS", "RDMESH_WAN_DIR", "RDMESH_WEIGHTS"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setattr(pipeline, "_RUNNERS", {})
    with pytest.raises(InvalidParameters) as exc:
        pipeline.get_runner("official", "cpu")
    assert exc.value.reason == "preset_unavailable"


def test_wrong_wan_width_is_refused(settings, monkeypatch, tmp_path):
    from worker import pipeline
    from worker.errors import InvalidParameters

    narrow = build_official_ckpts(tmp_path / "narrow", 16)  # a DiT for 16-wide features, a Wan of 32
    monkeypatch.setenv("RDMESH_OFFICIAL_CHECKPOINTS", str(narrow))
    with pytest.raises(InvalidParameters, match="32|16") as exc:
        pipeline.get_runner("official", "cpu")
    assert exc.value.reason == "weights_missing"


def test_an_imported_weights_file_serves_as_the_checkpoint(settings, monkeypatch, tmp_path):
    """`rdmesh import-official`'s format: the same networks from a file, or a folder holding just it."""
    from model.weights import save_model
    from worker import pipeline
    from worker.official import load_official_checkpoints

    loaded = load_official_checkpoints(settings["RDMESH_OFFICIAL_CHECKPOINTS"])
    folder = tmp_path / "imported"
    path = save_model(folder / "official.safetensors", loaded.config, loaded.vae, loaded.dit, loaded.stats)
    for where in (path, folder):
        monkeypatch.setenv("RDMESH_OFFICIAL_CHECKPOINTS", str(where))
        pipeline._RUNNERS.clear()
        runner = pipeline.get_runner("official", "cpu")
        assert runner.cfg == loaded.config
        for k, v in runner.dit.state_dict().items():
            assert torch.equal(v, loaded.dit.state_dict()[k]), k
