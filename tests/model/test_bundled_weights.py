"""The bundled CPU model (model/weights/small.safetensors): loads in one call, samples deterministically."""

from __future__ import annotations

import pytest
import torch

from model.train.bundle import load_bundle
from model.train.data import collate, prepare_clip, toy_clip
from model.train.generate import generate
from model.weights import BUNDLED_SMALL, read_config

pytestmark = pytest.mark.skipif(not BUNDLED_SMALL.is_file(), reason=f"{BUNDLED_SMALL} is not bundled yet")


@pytest.fixture(scope="module")
def bundle():
    return load_bundle()


def test_bundle_is_the_small_preset_within_budget(bundle):
    assert BUNDLED_SMALL.stat().st_size <= 30 * 1024 * 1024
    assert read_config(BUNDLED_SMALL).name == "small" == bundle.config.name
    assert bundle.video_config.out_dim == bundle.config.dit.video_dim
    assert bundle.video_config.frames == bundle.config.T
    assert bundle.metadata.get("source")


def test_bundled_model_samples_one_clip_deterministically(bundle):
    torch.set_num_threads(2)
    cfg = bundle.config
    clip = prepare_clip(toy_clip(3, frames=cfg.T, image_size=cfg.image_size), cfg, bundle.video_config.pool)
    b = collate([clip])
    full = torch.as_tensor(toy_clip(3, frames=cfg.T, image_size=cfg.image_size).silhouettes)[None]

    def run(seed):
        tokens = bundle.video_encoder(full)  # (1, L, V) from the full-size framed silhouettes
        return generate(cfg, bundle.vae, bundle.dit, bundle.video_encoder, bundle.stats, b.cond, b.valid_mask,
                        b.graph, tokens, seed=seed)

    a, a2, other = run(0), run(0), run(1)
    assert a.shape == (1, cfg.T, clip.n_vertices, 3)
    assert torch.isfinite(a).all()
    assert torch.equal(a, a2)  # fixed seed -> same output
    assert float((a - other).abs().max()) > 0
    # the generated motion stays in the normalised frame of the condition mesh (no blow-up)
    assert float(a.abs().max()) < 10.0
