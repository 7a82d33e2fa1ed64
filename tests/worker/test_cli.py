"""The command line: bad files give their documented error code and status, never a traceback."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from tests.conftest import ROOT
from worker.cli import EXIT_USER_ERROR, app

BAD = ROOT / "tests" / "data" / "bad"
MESH_CASES = json.loads((BAD / "mesh_cases.json").read_text())
VIDEO_CASES = json.loads((BAD / "video_cases.json").read_text())
GOOD_VIDEO = ROOT / "tests" / "data" / "video"
runner = CliRunner()


@pytest.mark.parametrize("name", sorted(MESH_CASES))
def test_inspect_bad_mesh(name: str) -> None:
    expected = MESH_CASES[name]
    args = ["inspect", str(BAD / name)]
    if "max_vertices" in expected.get("options", {}):
        args += ["--max-vertices", str(expected["options"]["max_vertices"])]
    result = runner.invoke(app, args)
    assert result.exit_code == EXIT_USER_ERROR, result.output
    assert f"error[{expected['code']}/{expected['reason']}]" in result.output
    assert "Traceback" not in result.output


def test_inspect_good_mesh_json() -> None:
    result = runner.invoke(app, ["inspect", str(ROOT / "examples" / "robot_dance" / "mesh.glb"), "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.output)
    assert info["vertices"] == 7214 and info["welded_vertices"] < info["vertices"]
    assert info["limits"]["within"] is True


def test_real_process_exit_status_and_no_traceback() -> None:
    """The installed entry point, as a user runs it."""
    proc = subprocess.run(
        [sys.executable, "-m", "worker.cli", "inspect", str(BAD / "mesh_truncated.glb")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == EXIT_USER_ERROR
    assert proc.stderr.startswith("error[invalid_mesh/truncated]") and "Traceback" not in proc.stderr


def test_missing_file() -> None:
    result = runner.invoke(app, ["inspect", "does-not-exist.glb"])
    assert result.exit_code == EXIT_USER_ERROR and "no_such_file" in result.output


@pytest.mark.parametrize("name", sorted(VIDEO_CASES))
def test_silhouettes_bad_video(name: str, tmp_path) -> None:
    expected = VIDEO_CASES[name]
    result = runner.invoke(app, ["silhouettes", str(BAD / name), "-o", str(tmp_path / "s.mp4")])
    assert result.exit_code == EXIT_USER_ERROR, result.output
    assert f"error[{expected['code']}/{expected['reason']}]" in result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "s.mp4").exists()


@pytest.mark.parametrize("clip", ["square_alpha_vp9.webm", "square.gif", "square_24fps.mp4"])
def test_silhouettes_good_video(clip: str, tmp_path) -> None:
    import av
    import numpy as np

    out = tmp_path / "s.mp4"
    result = runner.invoke(app, ["silhouettes", str(GOOD_VIDEO / clip), "-o", str(out), "--size", "64"])
    assert result.exit_code == 0, result.output
    with av.open(str(out)) as c:
        frames = [f.to_ndarray(format="gray") for f in c.decode(video=0)]
    assert frames and frames[0].shape == (64, 64)
    # Framing centres the union of the subject over all frames: its bounding box is symmetric.
    ys, xs = (np.max(frames, axis=0) > 127).nonzero()
    assert abs((xs.min() + xs.max()) / 2 - 31.5) < 3 and abs((ys.min() + ys.max()) / 2 - 31.5) < 3


def test_silhouettes_parameter_errors(tmp_path) -> None:
    video = str(GOOD_VIDEO / "square_24fps.mp4")
    for args, reason in [
        (["--mode", "magic"], "bad_mode"),
        (["--mode", "chroma"], "missing_chroma"),
        (["--mode", "chroma", "--chroma", "red"], "bad_chroma"),
        (["--frames", "0"], "out_of_range"),
    ]:
        result = runner.invoke(app, ["silhouettes", video, "-o", str(tmp_path / "s.mp4"), *args])
        assert result.exit_code == EXIT_USER_ERROR and f"/{reason}]" in result.output, result.output


def test_import_official_command(tmp_path) -> None:
    """`rdmesh import-official` converts a synthetic official layout; a broken one is a clean user error."""
    from model.weights import load_model
    from tests.model.test_weights import _official_dir

    src = _official_dir(
        tmp_path / "off", vae_wrapped=True, vae_prefix=True, dit_wrapped=True, dit_prefix=False, vae_epoch="3"
    )
    out = tmp_path / "official.safetensors"
    result = runner.invoke(app, ["import-official", str(src), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert load_model(out).dit is not None
    (src / "ckpts" / "rf_model" / "rdmeshdit" / "rf_epoch_f.pth").unlink()
    result = runner.invoke(app, ["import-official", str(src), "-o", str(tmp_path / "x.safetensors")])
    assert result.exit_code == EXIT_USER_ERROR and "error[invalid_parameters/" in result.output, result.output
    result = runner.invoke(app, ["import-official", str(tmp_path / "nope"), "-o", str(out)])
    assert result.exit_code == EXIT_USER_ERROR and "no_such_directory" in result.output
