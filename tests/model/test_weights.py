"""Weights: our safetensors round trip and import_official on synthetic official-layout directories."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import torch

from model import weights
from model.config import fixture, small
from model.dit import RDMeshDiT
from model.flow import LatentStats
from model.layers import NeighbourGraph
from model.vae import RDMeshVAE

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "official"


def _load(name: str) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    path = FIXTURES / name
    if not path.exists():
        pytest.skip(f"official fixtures missing: {path}")
    return load_file(str(path))


class NotAllowed:
    """A class the safe loader must refuse to construct."""


#################################################################################
#                             Our own layout                                    #
#################################################################################


def test_save_load_round_trip_fp32_and_fp16(tmp_path):
    cfg = small()
    torch.manual_seed(0)
    vae, dit = RDMeshVAE(cfg.vae), RDMeshDiT(cfg.dit)
    stats = LatentStats.identity(cfg.vae.latent_dim, cfg.vae.latent_dim_x1)
    p32 = weights.save_model(tmp_path / "m32.safetensors", cfg, vae, dit, stats, source={"seed": 0})
    p16 = weights.save_model(tmp_path / "m16.safetensors", cfg, vae, dit, stats, dtype=torch.float16)
    assert weights.read_config(p32) == cfg
    m32, m16 = weights.load_model(p32), weights.load_model(p16)
    assert m32.config == cfg and json.loads(m32.metadata["source"]) == {"seed": 0}
    for ref, a, b in ((vae, m32.vae, m16.vae), (dit, m32.dit, m16.dit)):
        buffers = {k for k, _ in ref.named_buffers()}
        for k, v in ref.state_dict().items():
            assert torch.equal(a.state_dict()[k], v), k
            assert b.state_dict()[k].dtype == torch.float32
            assert torch.equal(b.state_dict()[k], v if k in buffers else v.half().float()), k
    assert torch.equal(m16.vae.point_embed.basis, vae.point_embed.basis)  # buffers stay float32
    assert p16.stat().st_size < 0.6 * p32.stat().st_size
    assert torch.equal(m32.stats.f0_std, stats.f0_std)


def test_foreign_safetensors_refused(tmp_path):
    from safetensors.torch import save_file

    p = tmp_path / "x.safetensors"
    save_file({"a": torch.zeros(2)}, str(p))
    with pytest.raises(ValueError, match="not an rdmesh weights file"):
        weights.load_model(p)


#################################################################################
#                         Official layout import                                #
#################################################################################


def _official_dir(
    root: Path, *, vae_wrapped: bool, vae_prefix: bool, dit_wrapped: bool, dit_prefix: bool, vae_epoch: str
) -> Path:
    cfgs = json.loads((FIXTURES / "configs.json").read_text())
    vae_sd, dit_sd, rio = (
        _load("vae_state.safetensors"),
        _load("dit_state.safetensors"),
        _load("rf_io.safetensors"),
    )
    ck = root / "ckpts"
    (ck / "rf_model" / "rdmeshdit").mkdir(parents=True)
    (ck / "dvae" / "tiny_vae").mkdir(parents=True)
    (ck / "dvae_factors").mkdir(parents=True)
    training_config = {
        "vae_config": cfgs["vae_config"],
        "rf_config": cfgs["rf_config"],
        "training_args": {
            "exp_name": "rdmeshdit",
            "vae_exp_dependency": "tiny_vae",
            "vae_epoch_dependency": vae_epoch,
            "learning_rate": 1e-4,
            "rescale_stats": True,
        },
    }
    (ck / "rf_model" / "rdmeshdit" / "training_config.json").write_text(json.dumps(training_config))

    def prefixed(sd, on):
        return {("module." + k if on else k): v for k, v in sd.items()}

    vae_obj = prefixed(vae_sd, vae_prefix)
    if vae_wrapped:  # a per-epoch file: optimizer state and the pickled argparse options
        opt = argparse.Namespace(lr=2e-4, num_t=8, exp_name="tiny_vae", hops=4)
        vae_obj = {
            "epoch": 3,
            "global_iter": 99,
            "model_state_dict": vae_obj,
            "optimizer_state_dict": {"state": {}, "param_groups": [{"lr": 2e-4}]},
            "opt": opt,
        }
    torch.save(vae_obj, ck / "dvae" / "tiny_vae" / f"dvae_{vae_epoch}.pth")
    dit_obj = prefixed(dit_sd, dit_prefix)
    if dit_wrapped:
        dit_obj = {"epoch": 7, "global_iter": 1234, "model_state_dict": dit_obj, "optimizer_state_dict": {}}
    torch.save(dit_obj, ck / "rf_model" / "rdmeshdit" / "rf_epoch_f.pth")
    stats = {
        k: rio[f"in.{k}"].tolist() for k in ("f0_mean", "f0_std", "f1_mean", "f1_std", "ft_mean", "ft_std")
    }
    (ck / "dvae_factors" / f"tiny_vae_{vae_epoch}.json").write_text(json.dumps(stats))
    return root


@pytest.mark.parametrize(
    "vae_wrapped,vae_prefix,dit_wrapped,dit_prefix,vae_epoch",
    [(True, False, True, True, "3"), (False, True, False, False, "f"), (True, True, False, True, "12")],
)
def test_import_official_round_trip(tmp_path, vae_wrapped, vae_prefix, dit_wrapped, dit_prefix, vae_epoch):
    src = _official_dir(
        tmp_path / "official",
        vae_wrapped=vae_wrapped,
        vae_prefix=vae_prefix,
        dit_wrapped=dit_wrapped,
        dit_prefix=dit_prefix,
        vae_epoch=vae_epoch,
    )
    out = tmp_path / "out" / "official_tiny.safetensors"
    weights.import_official(src, out)
    m = weights.load_model(out)
    assert m.config.name == "official" and m.config.vae.dim == 32 and m.config.vae.heads == 2
    assert m.config.dit.width == 32 and m.config.dit.input_channels == 20
    assert not m.config.vae.mask_padding and m.config.vae.neighbour_mode == "dense"
    for ref, ours in ((_load("vae_state.safetensors"), m.vae), (_load("dit_state.safetensors"), m.dit)):
        sd = ours.state_dict()
        assert set(sd) == set(ref)
        assert all(torch.equal(sd[k], v) for k, v in ref.items())
    source = json.loads(m.metadata["source"])
    assert source["vae"] == f"ckpts/dvae/tiny_vae/dvae_{vae_epoch}.pth"
    # the imported networks compute the official numbers
    dio, vio, rio = _load("dit_io.safetensors"), _load("vae_io.safetensors"), _load("rf_io.safetensors")
    with torch.no_grad():
        out_dit = m.dit(dio["in.x"], dio["in.t"], dio["in.vid_embed"])
        enc = m.vae.encode(
            vio["in.vertices"],
            vio["in.valid_mask"],
            NeighbourGraph(dense=vio["in.adj_nhops"].float()),
            64,
            fps_u=vio["in.fps_rand_u"],
            sample_posterior=False,
        )
    torch.testing.assert_close(out_dit, dio["out.out"], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(enc.latent, vio["out.latent"], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(m.stats.scale(rio["in.latent_static"]), rio["out.x_start_scaled"])
    # the ckpts folder itself is accepted as the source too
    weights.import_official(src / "ckpts", tmp_path / "out2.safetensors")


def test_import_refuses_unsafe_pickles(tmp_path):
    src = _official_dir(
        tmp_path / "o", vae_wrapped=True, vae_prefix=False, dit_wrapped=True, dit_prefix=False, vae_epoch="3"
    )
    path = src / "ckpts" / "dvae" / "tiny_vae" / "dvae_3.pth"
    obj = torch.load(path, weights_only=False)
    obj["opt"] = NotAllowed()
    torch.save(obj, path)
    with pytest.raises(weights.OfficialCheckpointError, match="safely"):
        weights.import_official(src, tmp_path / "x.safetensors")


def test_import_reports_mismatches_and_missing_files(tmp_path):
    src = _official_dir(
        tmp_path / "o",
        vae_wrapped=False,
        vae_prefix=False,
        dit_wrapped=False,
        dit_prefix=False,
        vae_epoch="f",
    )
    cfg_path = src / "ckpts" / "rf_model" / "rdmeshdit" / "training_config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["rf_config"]["layers"] = 3
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(weights.OfficialCheckpointError, match=r"missing: \['backbone.resblocks.2"):
        weights.import_official(src, tmp_path / "x.safetensors")
    cfg["rf_config"]["layers"] = 2
    cfg_path.write_text(json.dumps(cfg))
    (src / "ckpts" / "dvae_factors" / "tiny_vae_f.json").unlink()
    with pytest.raises(weights.OfficialCheckpointError, match="latent statistics"):
        weights.import_official(src, tmp_path / "x.safetensors")
    with pytest.raises(weights.OfficialCheckpointError, match="rf_model"):
        weights.import_official(tmp_path, tmp_path / "x.safetensors")


def test_fixture_preset_matches_fixture_configs():
    cfgs = json.loads((FIXTURES / "configs.json").read_text())
    cfg = fixture()
    for k, v in cfgs["vae_config"].items():
        assert getattr(cfg.vae, k) == v, k
    for k in ("width", "layers", "heads", "input_channels", "output_channels", "dit_layers"):
        assert getattr(cfg.dit, k) == cfgs["rf_config"][k], k
