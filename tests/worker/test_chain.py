"""Videos longer than one window (issue 11): one continuous animation from chained, cross-faded windows.

The acceptance run is the bundled example's 64 frames looped forth and back to 10 s at 30 fps, with
the bundled model (4 sampler steps). The model is weak and being retrained, so what is asserted is
what the chaining guarantees whatever the model: every frame animated once at its own time, window 1
exactly the one-window job, continuation windows conditioned on the animation, seams that do not jump
more than the windows move. The silhouette IoU against one-window runs on the same frames is printed
and bounded on average (its per-frame spread is the model's own: see docs/windows.md).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.worker.media_cases import EXAMPLE, looped_video
from worker.cli import app
from worker.errors import InvalidParameters
from worker.meshio import load_mesh, sample_animation
from worker.params import AnimateParams
from worker.pipeline import BUNDLED_WEIGHTS, STAGES, OutputPaths, animate
from worker.runner import ModelRunner
from worker.windows import plan_windows

STEPS = 4


@pytest.fixture(scope="module")
def bundled() -> ModelRunner:
    return ModelRunner.from_bundle(BUNDLED_WEIGHTS)


@pytest.fixture(scope="module")
def ten_seconds(tmp_path_factory) -> object:
    return looped_video(tmp_path_factory.mktemp("video") / "ten.mp4", seconds=10.0, fps=30.0)


@pytest.fixture(scope="module")
def chained(bundled, ten_seconds, tmp_path_factory):
    out = tmp_path_factory.mktemp("chained")
    seen: list[tuple[str, float]] = []
    windows: list[tuple[int, int]] = []
    res = animate(EXAMPLE / "mesh.glb", ten_seconds, AnimateParams(steps=STEPS, preview=True),
                  OutputPaths.in_dir(out), runner=bundled, progress=lambda s, f: seen.append((s, f)),
                  on_window=lambda k, n: windows.append((k, n)))
    return res, seen, windows


def test_ten_seconds_give_one_300_frame_animation(chained, gltf_validator) -> None:
    res, seen, windows = chained
    rep = json.loads(res.paths.report.read_text())
    assert rep["output"]["frames"] == 300 and res.frames.shape == (300, 7214, 3)
    np.testing.assert_allclose(res.times, np.arange(300) / 30.0, atol=1e-6)  # the video's frame times
    assert len(rep["silhouette_iou"]["per_frame"]) == 300
    plan = plan_windows(300, 64, 16)
    assert [(w["start_frame"], w["frames"], w["overlap"]) for w in rep["windows"]] == [
        (w.start, w.frames, w.overlap) for w in plan]
    assert [w["condition"] for w in rep["windows"]] == ["mesh"] + ["previous_window"] * 5
    assert windows == [(k, 6) for k in range(1, 7)]
    for w in rep["windows"]:
        assert set(w["timings_s"]) >= {"decode_video", "segment", "frame", "model", "model.sample"}
        assert len(w["silhouette_iou"]["per_frame"]) == w["frames"]
    assert set(STAGES) <= set(rep["timings_s"])
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[-1] == pytest.approx(1.0)
    # The GLB plays frame i at times[i], in the input's vertex order.
    (val,) = gltf_validator.validate(res.paths.animation)
    assert val["errors"] == 0, val["messages"]
    diag = load_mesh(EXAMPLE / "mesh.glb").bbox_diagonal
    for i in (0, 47, 60, 150, 299):
        got = sample_animation(res.paths.animation, float(res.times[i]))
        assert np.abs(got - res.frames[i]).max() <= 1e-5 * diag
    assert res.paths.preview.stat().st_size > 0
    import av

    with av.open(str(res.paths.preview)) as c:
        assert sum(1 for _ in c.decode(video=0)) == 300


def test_seams_do_not_jump_more_than_the_windows_move(chained) -> None:
    """At every seam the per-vertex velocity jump stays within 2× the mean frame-to-frame velocity
    inside the two windows that meet there (recomputed here from the exported frames)."""
    res, _, _ = chained
    rep = res.report
    # The report measures the model's vertex set (the welded mesh): UV-seam duplicates, which move
    # identically, would weight some vertices twice in a mean over the exported vertices.
    weld_inverse = load_mesh(EXAMPLE / "mesh.glb").weld_inverse
    first = np.unique(weld_inverse, return_index=True)[1]
    x = res.frames[:, first].astype(np.float64)  # (300, welded, 3)
    speed = np.linalg.norm(np.diff(x, axis=0), axis=-1)  # (299, welded)
    plan = plan_windows(300, 64, 16)
    inside = np.ones(299, bool)
    for w in plan[1:]:
        inside[w.start - 1 : w.start + w.overlap] = False
    lines = []
    for k, w in enumerate(plan[1:], start=1):
        a, b = w.start, w.start + w.overlap
        # |v_t - v_(t-1)| for t = a-1 .. b (every velocity change the blend can cause), the windows'
        # mean |v| over their steps that touch no shared frame
        jump = np.linalg.norm(x[a:b + 2] - 2 * x[a - 1:b + 1] + x[a - 2:b], axis=-1).mean(axis=1).max()
        lo, hi = plan[k - 1].start, min(299, w.stop)
        local = speed[lo:hi][inside[lo:hi]].mean()
        ratio = jump / local
        lines.append(f"seam {k} (frames {a}-{b - 1}): jump {jump:.4f}, mean velocity {local:.4f}, ratio {ratio:.2f}"
                     f" (report {rep['seams'][k - 1]['ratio']:.2f}, p95 {rep['seams'][k - 1]['ratio_p95']:.2f};"
                     f" largest jump inside these windows, away from the seam: "
                     f"{rep['seams'][k - 1]['ratio_inside']:.2f})")
        assert ratio == pytest.approx(rep["seams"][k - 1]["ratio"], rel=1e-3)  # exported = stitched motion
    print("\n" + "\n".join(lines))
    print("jump offsets of the windows (relative to the mesh size):",
          [w["jump_offset"] for w in rep["windows"]])
    for k, s in enumerate(rep["seams"], start=1):
        assert s["ratio"] <= 2.0, f"seam {k}: {s}"


def test_window_one_is_the_one_window_job_and_iou_matches_single_runs(chained, bundled, ten_seconds,
                                                                       tmp_path) -> None:
    """A one-window run on each window's frames (from the user's mesh, as a user would run it) against the
    chained run: window 1 is the same animation up to the first shared frame; the per-frame silhouette IoU
    is printed for every window, and its mean difference is within 0.05."""
    res, _, _ = chained
    rep = res.report
    deltas = []
    lines = []
    reported = np.array(rep["silhouette_iou"]["per_frame"])  # each output frame: its owner window's IoU
    own = [0] + [w["start_frame"] + (w["overlap"] + 1) // 2 for w in rep["windows"][1:]] + [len(reported)]
    per_output = np.zeros(len(reported))
    for w in rep["windows"]:
        p = AnimateParams(steps=STEPS, preview=False, windows="single", start=w["start_s"], max_frames=w["frames"])
        single = animate(EXAMPLE / "mesh.glb", ten_seconds, p, OutputPaths.in_dir(tmp_path / f"w{w['index']}"),
                         runner=bundled)
        assert single.report["windows"] is None and single.report["output"]["frames"] == w["frames"]
        np.testing.assert_allclose(single.times, res.times[w["start_frame"] : w["start_frame"] + w["frames"]])
        if w["index"] == 1:  # same mesh, same frames, same seed: identical until the blend with window 2
            np.testing.assert_allclose(single.frames[:48], res.frames[:48], atol=1e-5)
        a = np.array(w["silhouette_iou"]["per_frame"])
        b = np.array(single.report["silhouette_iou"]["per_frame"])
        d = a - b
        deltas.append(d)
        k, s0 = w["index"] - 1, w["start_frame"]
        np.testing.assert_allclose(reported[own[k] : own[k + 1]], a[own[k] - s0 : own[k + 1] - s0], atol=1e-4)
        per_output[own[k] : own[k + 1]] = d[own[k] - s0 : own[k + 1] - s0]
        lines.append(f"window {w['index']}: IoU chained {a.mean():.3f}, one window {b.mean():.3f}; "
                     f"per-frame |difference| mean {np.abs(d).mean():.3f}, max {np.abs(d).max():.3f}, "
                     f"frames within 0.05: {np.mean(np.abs(d) <= 0.05):.0%}")
    signed = np.concatenate(deltas)
    alld = np.abs(signed)
    lines.append(f"all windows: mean |difference| {alld.mean():.3f}, max {alld.max():.3f}, "
                 f"frames within 0.05: {np.mean(alld <= 0.05):.0%} ({int(np.sum(signed < -0.05))} of {signed.size} "
                 f"window-frames chained worse by more, {int(np.sum(signed > 0.05))} better by more)")
    lines.append(f"per output frame (its owner window, {len(per_output)} frames): max |difference| "
                 f"{np.abs(per_output).max():.3f}, frames within 0.05: {np.mean(np.abs(per_output) <= 0.05):.0%} "
                 f"({int(np.sum(per_output < -0.05))} chained worse by more, {int(np.sum(per_output > 0.05))} better)")
    print("\n" + "\n".join(lines))
    assert alld.mean() <= 0.05


def test_single_window_mode_keeps_the_first_window(bundled, ten_seconds, tmp_path) -> None:
    res = animate(EXAMPLE / "mesh.glb", ten_seconds, AnimateParams(steps=2, preview=False, windows="single"),
                  tmp_path / "s.glb", runner=bundled)
    assert res.report["output"]["frames"] == 64 and res.report["windows"] is None and res.report["seams"] == []
    np.testing.assert_allclose(res.times, np.arange(64) / 30.0, atol=1e-6)
    span = animate(EXAMPLE / "mesh.glb", ten_seconds, AnimateParams(steps=2, preview=False, span=10.0),
                   tmp_path / "p.glb", runner=bundled)  # a span still resamples into one window
    assert span.report["output"]["frames"] == 64 and span.report["windows"] is None
    assert span.times[-1] > 9.5


def test_max_frames_and_overlap(bundled, ten_seconds, tmp_path) -> None:
    res = animate(EXAMPLE / "mesh.glb", ten_seconds,
                  AnimateParams(steps=2, preview=False, max_frames=100, overlap=32, start=1.0),
                  tmp_path / "m.glb", runner=bundled)
    assert res.report["output"]["frames"] == 100
    assert [(w["start_frame"], w["frames"]) for w in res.report["windows"]] == [(0, 64), (32, 64), (64, 36)]
    np.testing.assert_allclose(res.times, 1.0 + np.arange(100) / 30.0, atol=1e-6)
    short = animate(EXAMPLE / "mesh.glb", ten_seconds, AnimateParams(steps=2, preview=False, max_frames=40),
                    tmp_path / "short.glb", runner=bundled)
    assert short.report["output"]["frames"] == 40 and short.report["windows"] is None
    with pytest.raises(InvalidParameters) as e:
        animate(EXAMPLE / "mesh.glb", ten_seconds, AnimateParams(overlap=33), tmp_path / "x.glb", runner=bundled)
    assert e.value.reason == "overlap"
    with pytest.raises(ValueError):
        AnimateParams(span=2.0, max_frames=10)


def test_cli_long_video(ten_seconds, tmp_path) -> None:
    out = tmp_path / "cli" / "long.glb"
    result = CliRunner().invoke(app, ["animate", str(EXAMPLE / "mesh.glb"), str(ten_seconds), "-o", str(out),
                                      "--steps", "2", "--no-preview", "--no-progress", "--max-frames", "120"])
    assert result.exit_code == 0, result.output
    assert "over 120 frames" in result.output and "3 windows of 64 frames, overlap 16" in result.output
    report = json.loads((tmp_path / "cli" / "long_report.json").read_text())
    assert len(report["windows"]) == 3 and len(report["seams"]) == 2


def test_refined_windows_meet_where_the_previous_one_left_off(bundled, ten_seconds, tmp_path) -> None:
    """With refinement on, a continuation window is refined from frames cross-faded into the previous window's
    shared frames and held near them (``RefineSettings.w_anchor``): the windows keep one placement of the
    subject (the stitcher's alignment shift stays small; refined on their own they were placed up to 0.9 of
    the mesh's size apart). The seam figures are printed: with refinement on they are the refined motion's
    own (docs/windows.md, session 24)."""
    res = animate(EXAMPLE / "mesh.glb", ten_seconds,
                  AnimateParams(steps=2, preview=False, max_frames=112, refine="fast"), tmp_path / "r.glb",
                  runner=bundled)
    rep = res.report
    assert [w["start_frame"] for w in rep["windows"]] == [0, 48] and len(rep["refine"]["per_window"]) == 2
    assert all(r["used"] for r in rep["refine"]["per_window"])
    second = rep["windows"][1]
    print(f"\nrefined windows: shift {second['shift']}, seam {rep['seams'][0]['ratio']:.2f} "
          f"(largest jump inside the windows {rep['seams'][0]['ratio_inside']:.2f}), "
          f"IoU {[round(w['silhouette_iou']['mean'], 3) for w in rep['windows']]}")
    assert second["shift"] <= 0.15, second
    assert np.isfinite(res.frames).all() and rep["output"]["frames"] == 112
