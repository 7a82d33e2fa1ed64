"""The job's plumbing, stage by stage, with an untrained model of the small architecture.

The animation quality of the bundled model is measured by ``rdmesh eval`` and the training tests;
here the networks' weights do not matter, only what the pipeline does with inputs and outputs.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.conftest import ROOT
from tests.gltf_cases import GOOD_CASES
from worker.errors import NoForeground, RDMeshError
from worker.meshio import load_mesh, sample_animation
from worker.params import AnimateParams
from worker.pipeline import STAGES, OutputPaths, _unique_frames, animate, yaw_matrix
from worker.runner import ModelRunner

EXAMPLE = ROOT / "examples" / "robot_dance"
SQUARE = ROOT / "tests" / "data" / "video" / "square_24fps.mp4"


@pytest.fixture(scope="module")
def runner() -> ModelRunner:
    return ModelRunner.untrained("small", seed=0)


@pytest.fixture(scope="module")
def example_result(runner, tmp_path_factory):
    out = tmp_path_factory.mktemp("job")
    seen: list[tuple[str, float]] = []
    res = animate(
        EXAMPLE / "mesh.glb",
        EXAMPLE / "video.mp4",
        AnimateParams(steps=3, seed=7),
        OutputPaths.in_dir(out),
        progress=lambda s, f: seen.append((s, f)),
        runner=runner,
    )
    return res, seen


def test_outputs_written_and_consistent(example_result, gltf_validator) -> None:
    res, _ = example_result
    assert res.paths.animation.is_file() and res.paths.preview.is_file() and res.paths.report.is_file()
    report = json.loads(res.paths.report.read_text())
    assert report["output"]["frames"] == 64 and len(report["silhouette_iou"]["per_frame"]) == 64
    assert set(STAGES) <= set(report["timings_s"])
    (rep,) = gltf_validator.validate(res.paths.animation)
    assert rep["errors"] == 0, rep["messages"]
    # The GLB plays the frames at the video's frame times, in the input's vertex order.
    mesh = load_mesh(EXAMPLE / "mesh.glb")
    for i in (0, 20, 63):
        got = sample_animation(res.paths.animation, float(res.times[i]))
        assert np.abs(got - res.frames[i]).max() <= 1e-5 * mesh.bbox_diagonal
    np.testing.assert_allclose(res.times, np.arange(64) / 30.0, atol=1e-6)
    # Seam duplicates of the input move together (welded for the model, scattered back).
    same = mesh.weld_inverse
    first = np.unique(same, return_index=True)[1]
    np.testing.assert_array_equal(res.frames[:, np.arange(len(same))], res.frames[:, first[same]])


def test_progress_increases_through_every_stage(example_result) -> None:
    _, seen = example_result
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[-1] == pytest.approx(1.0)
    assert [s for s in dict.fromkeys(s for s, _ in seen)] == list(STAGES)


def test_deterministic_for_a_seed(runner, tmp_path, example_result) -> None:
    res, _ = example_result
    again = animate(
        EXAMPLE / "mesh.glb", EXAMPLE / "video.mp4", AnimateParams(steps=3, seed=7), tmp_path / "a.glb", runner=runner
    )
    np.testing.assert_array_equal(again.frames, res.frames)
    other = animate(
        EXAMPLE / "mesh.glb", EXAMPLE / "video.mp4", AnimateParams(steps=3, seed=8), tmp_path / "b.glb", runner=runner
    )
    assert np.abs(other.frames - res.frames).max() > 0


def test_view_rotates_into_the_model_frame_and_back(runner, tmp_path) -> None:
    """The same job seen from 90°: the model's output is rotated back, so the rest pose stays put."""
    p = AnimateParams(steps=2, view=90.0, preview=False)
    res = animate(EXAMPLE / "mesh.glb", EXAMPLE / "video.mp4", p, tmp_path / "v.glb", runner=runner)
    assert np.all(np.isfinite(res.frames))
    r = yaw_matrix(90.0)
    np.testing.assert_allclose(r @ yaw_matrix(-90.0), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(r @ np.array([0.0, 0.0, 1.0]), [1.0, 0.0, 0.0], atol=1e-12)  # front → left side


def test_large_mesh_goes_through_a_proxy(runner, tmp_path) -> None:
    import trimesh

    from tests.gltf_cases import AssetWriter

    sphere = trimesh.creation.icosphere(subdivisions=6)  # 40,962 vertices > the 8,192 budget
    w = AssetWriter()
    w.node(mesh=w.mesh([w.primitive(np.asarray(sphere.vertices, np.float32), np.asarray(sphere.faces, np.uint32))]))
    src = tmp_path / "sphere.glb"
    src.write_bytes(w.glb())
    res = animate(src, SQUARE, AnimateParams(steps=2, preview=False), tmp_path / "s.glb", runner=runner)
    assert res.report["input"]["mesh"]["proxy_vertices"] <= 8192
    assert res.frames.shape[1] == 40962 and np.all(np.isfinite(res.frames))
    assert any("proxy" in w for w in res.report["warnings"])


def test_short_video_and_textured_multi_node_mesh(runner, tmp_path) -> None:
    """A 24-frame clip (fewer than T = 64): the animation has its 24 frames at the video's times."""
    src = tmp_path / "nodes.glb"
    src.write_bytes(GOOD_CASES["nodes_with_transforms.glb"]())
    res = animate(src, SQUARE, AnimateParams(steps=2, preview=False), tmp_path / "n.glb", runner=runner)
    n = len(res.times)
    assert n < 64 and res.frames.shape == (n, load_mesh(src).n_vertices, 3)
    assert np.all(np.diff(res.times) > 0)
    assert any("last frame repeated" in w for w in res.report["warnings"])


def test_unique_frames_keeps_first_occurrences() -> None:
    np.testing.assert_array_equal(_unique_frames(np.array([0, 0, 1, 2, 2, 3])), [0, 2, 3, 5])


def test_missing_subject_is_no_foreground(runner, tmp_path) -> None:
    import numpy as np

    from worker.video_out import write_mp4

    black = tmp_path / "black.mp4"
    write_mp4(black, np.zeros((20, 64, 64), np.float32), 24.0)
    with pytest.raises(NoForeground):
        animate(EXAMPLE / "mesh.glb", black, AnimateParams(steps=2), tmp_path / "x.glb", runner=runner)


@pytest.mark.parametrize("kind", ["mesh", "video"])
def test_bad_inputs_fail_before_the_model_loads(kind: str, tmp_path) -> None:
    """Every bad file of the corpus gives its code from the pipeline without ever loading weights."""
    bad = ROOT / "tests" / "data" / "bad"
    cases = json.loads((bad / f"{kind}_cases.json").read_text())
    for name, expected in cases.items():
        if expected.get("options"):
            continue  # needs a non-default limit
        mesh = bad / name if kind == "mesh" else EXAMPLE / "mesh.glb"
        video = bad / name if kind == "video" else EXAMPLE / "video.mp4"
        expected = expected.get("as_input", expected)  # a PNG is a still image to a job
        with pytest.raises(RDMeshError) as info:
            animate(mesh, video, AnimateParams(), tmp_path / "x.glb", runner=None)
        assert (info.value.code, info.value.reason) == (expected["code"], expected["reason"]), name


def test_proxy_of_a_many_part_mesh_meets_a_small_budget() -> None:
    """Many small parts keep more vertices per face than one closed surface: the proxy still fits."""
    import trimesh

    from worker.proxy import build_proxy

    parts = [trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation((i % 8 * 0.3, i // 8 * 0.3, 0))
             for i in range(40)]
    mesh = trimesh.util.concatenate(parts)  # 40 spheres: 6,480 vertices, 12,800 faces
    proxy = build_proxy(np.asarray(mesh.vertices), np.asarray(mesh.faces), 600)
    assert proxy.vertices.shape[0] <= 600
    moved = proxy.transfer(proxy.vertices[None] + 1.0, np.asarray(mesh.vertices))
    assert np.allclose(moved, np.asarray(mesh.vertices)[None] + 1.0)  # a translation is carried exactly
