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
