"""The built-in silhouette video encoder: shapes, patch layout, frame descriptors, exact pooling, init,
determinism."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from model.config import small
from model.video import SilhouetteEncoder, SilhouetteEncoderConfig, silhouette_encoder_config
from model.video.silhouette_encoder import frame_descriptors

TINY = SilhouetteEncoderConfig(frames=8, image_size=32, pool=2, patch=4, tubelet=2, width=32, depth=1,
                               heads=2, out_dim=24)


def test_small_preset_shapes():
    cfg = silhouette_encoder_config(small())
    assert (cfg.frames, cfg.image_size, cfg.out_dim) == (64, 128, small().dit.video_dim)
    enc = SilhouetteEncoder(cfg).eval()
    with torch.no_grad():
        out = enc(torch.rand(1, 64, 128, 128))
    assert out.shape == (1, cfg.num_tokens, 256)
    assert cfg.frame_tokens and cfg.num_tokens == 16 * 16 + 64  # tubelets, then one token per frame
    assert sum(p.numel() for p in enc.parameters()) < 3_000_000  # a small part of the 30 MB budget


def test_patchify_puts_a_pixel_in_its_tubelet():
    enc = SilhouetteEncoder(TINY)
    x = torch.zeros(1, 8, 16, 16)  # pooled side 16, 4x4 patches of 4 px, 4 time slots
    x[0, 5, 9, 2] = 1.0  # frame 5 -> slot 2 (frame 1 within it); row 9 -> patch row 2; col 2 -> patch col 0
    tok = enc.patchify(x)
    assert tok.shape == (1, 4 * 16, 2 * 4 * 4)
    nz = torch.nonzero(tok[0])
    assert nz.tolist() == [[2 * 16 + 2 * 4 + 0, 1 * 16 + (9 % 4) * 4 + 2]]


def test_frame_descriptors_follow_a_moving_box():
    x = torch.zeros(1, 3, 16, 16)
    x[0, 0, 2:6, 4:8] = 1.0  # 4x4 box
    x[0, 1, 2:6, 8:12] = 1.0  # moved 4 px right
    # frame 2 empty
    d = frame_descriptors(x)
    assert d.shape == (1, 3, 2 * 16 + 14)
    col, row, sc = d[0, :, :16], d[0, :, 16:32], d[0, :, 32:]
    assert torch.equal(col[0].nonzero().flatten(), torch.arange(4, 8))
    assert torch.equal(row[1].nonzero().flatten(), torch.arange(2, 6))
    step = 2 / 15  # pixel pitch of linspace(-1, 1, 16)
    torch.testing.assert_close(sc[1, 1] - sc[0, 1], torch.tensor(4 * step))  # centroid x moved
    torch.testing.assert_close(sc[1, 10], torch.tensor(4 * step))  # relative to frame 0
    torch.testing.assert_close(sc[0, 0], torch.tensor(0.25))  # sqrt(16 / 256)
    torch.testing.assert_close(sc[0, 6:10], torch.tensor([-1 + 4 * step, -1 + 7 * step, -1 + 2 * step,
                                                          -1 + 5 * step]))  # box x0, x1, y0, y1
    assert float(sc[0, 13]) == 1.0 and float(sc[2, 13]) == 0.0  # presence flag
    assert torch.equal(sc[2, 1:10], torch.zeros(9))  # empty frame: no centroid, moments or box


def test_frame_tokens_see_each_frame():
    torch.manual_seed(2)
    cfg = SilhouetteEncoderConfig(**{**TINY.__dict__, "frame_tokens": True})
    enc = SilhouetteEncoder(cfg).eval()
    x = torch.zeros(1, 8, 32, 32)
    x[:, :, 8:16, 8:16] = 1.0
    y = x.clone()
    y[0, 3, 8:16, 8:16] = 0.0
    y[0, 3, 8:16, 12:20] = 1.0  # frame 3 only: the box shifted
    with torch.no_grad():
        a, b = enc(x), enc(y)
    assert a.shape == (1, cfg.num_patch_tokens + 8, 24)
    assert float((a - b).abs().max()) > 1e-3


def test_pool_is_exact_area_average():
    enc = SilhouetteEncoder(TINY)
    x = torch.rand(2, 8, 32, 32)
    ref = x.reshape(2, 8, 16, 2, 16, 2).mean((3, 5))
    torch.testing.assert_close(enc.pool(x), ref)
    torch.testing.assert_close(enc(x), enc.forward_pooled(ref))


def test_every_parameter_gets_gradient_at_init():
    torch.manual_seed(0)
    enc = SilhouetteEncoder(TINY)
    enc(torch.rand(2, 8, 32, 32)).pow(2).sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and float(p.grad.abs().max()) > 0, name


def test_output_depends_on_the_silhouettes_and_is_deterministic():
    torch.manual_seed(1)
    enc = SilhouetteEncoder(TINY).eval()
    a, b = torch.rand(1, 8, 32, 32), torch.rand(1, 8, 32, 32)
    with torch.no_grad():
        ya, ya2, yb = enc(a), enc(a), enc(b)
    assert torch.equal(ya, ya2)
    assert float((ya - yb).abs().max()) > 1e-3


def test_bad_shapes_and_configs_raise():
    enc = SilhouetteEncoder(TINY)
    with pytest.raises(ValueError, match="expected pooled"):
        enc(torch.rand(1, 7, 32, 32))
    with pytest.raises(ValueError):
        SilhouetteEncoderConfig(image_size=100)
    with pytest.raises(ValueError):
        SilhouetteEncoderConfig(frames=63)


def test_config_json_round_trip():
    cfg = silhouette_encoder_config(small(), depth=3)
    assert SilhouetteEncoderConfig.from_json(cfg.to_json()) == cfg


def test_condition_image_starts_as_no_input_and_then_is_one():
    """``cond_image``: the condition mesh's framed silhouette enters through zero-initialised embeddings,
    so an encoder without it loads into one with it and gives the same tokens (an exact warm start);
    once those embeddings are trained, the tokens depend on the condition image, and they get gradient."""
    torch.manual_seed(2)
    plain = SilhouetteEncoder(dataclasses.replace(TINY, frame_tokens=True)).eval()
    withc = SilhouetteEncoder(dataclasses.replace(TINY, frame_tokens=True, cond_image=True)).eval()
    missing, unexpected = withc.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and sorted(missing) == ["cond_frame_embed.bias", "cond_frame_embed.weight",
                                                  "cond_patch_embed.bias", "cond_patch_embed.weight"]
    video, ca, cb = torch.rand(2, 8, 32, 32), torch.rand(2, 32, 32), torch.rand(2, 32, 32)
    with torch.no_grad():
        assert torch.equal(withc(video, ca), plain(video))
    with pytest.raises(ValueError, match="condition"):
        withc(video)
    withc.train()
    withc(video, ca).pow(2).sum().backward()
    for name in ("cond_patch_embed.weight", "cond_frame_embed.weight"):
        assert float(withc.get_parameter(name).grad.abs().max()) > 0, name
    with torch.no_grad():
        for p in (withc.cond_patch_embed.weight, withc.cond_frame_embed.weight):
            p.normal_(std=0.1)
        withc.eval()
        assert float((withc(video, ca) - withc(video, cb)).abs().max()) > 1e-3


def test_condition_silhouette_is_the_video_framing_of_the_mesh():
    """The condition image is the training recipe's framed silhouette of the mesh as a one-frame video: the
    same for the raw and the normalised mesh (framing ignores scale and position)."""
    import numpy as np
    import trimesh

    from model.silhouette import render_framed_silhouettes
    from model.video import condition_silhouette

    m = trimesh.creation.box(extents=(1.0, 0.4, 0.3))
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    img = condition_silhouette(v, f, 64)
    assert img.shape == (64, 64) and img.dtype == np.float32 and 0.1 < img.mean() < 0.9
    np.testing.assert_array_equal(img, render_framed_silhouettes(v[None], f, 64).masks[0])
    np.testing.assert_allclose(condition_silhouette(3.0 * v + 5.0, f, 64), img, atol=1e-4)
