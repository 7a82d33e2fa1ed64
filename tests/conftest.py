"""Shared test fixtures: paths to bundled and shared data, and the Khronos glTF validator."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
DEV_DIR = SHARED / "data" / "dev"
VALIDATOR_DIR = ROOT / "tools" / "gltf-validator"
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def dev_clips() -> list[Path]:
    """The real dev clips: ../shared/data/dev when present, else the bundled ones in examples/."""
    if DEV_DIR.is_dir():
        return sorted(p for p in DEV_DIR.iterdir() if (p / "mesh.glb").exists())
    return sorted(p for p in (ROOT / "examples").iterdir() if (p / "mesh.glb").exists())


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except ImportError:
        has_cuda = False
    if not has_cuda:
        skip = pytest.mark.skip(reason="needs a CUDA GPU")
        for item in items:
            if "gpu" in item.keywords:
                item.add_marker(skip)


class GltfValidator:
    """Runs the Khronos glTF Validator (npm gltf-validator under node) on files."""

    def __init__(self, script: Path) -> None:
        self.script = script

    def validate(self, *paths: Path) -> list[dict]:
        proc = subprocess.run(["node", str(self.script), *map(str, paths)], capture_output=True, text=True, timeout=300)
        reports = [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]
        assert len(reports) == len(paths), proc.stderr
        return reports


@pytest.fixture(scope="session")
def gltf_validator() -> GltfValidator:
    """The validator, installed from the lock file on first use (npm ci)."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        if IN_CI:
            pytest.fail("node and npm are required for the glTF validator tests")
        pytest.skip("node/npm not installed: the Khronos glTF validator cannot run")
    if not (VALIDATOR_DIR / "node_modules" / "gltf-validator").is_dir():
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund", "--silent"], cwd=VALIDATOR_DIR, check=True, timeout=600)
    return GltfValidator(VALIDATOR_DIR / "validate.js")
