"""The API skeleton: it starts, its schema file is in sync, and importing it pulls in no torch."""

from __future__ import annotations

import subprocess
import sys

from fastapi.testclient import TestClient

from service.app import create_app
from service.openapi import openapi_yaml
from tests.conftest import ROOT


def test_healthz() -> None:
    client = TestClient(create_app())
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json()["status"] == "ok"


def test_openapi_yaml_in_sync() -> None:
    assert (ROOT / "openapi.yaml").read_text() == openapi_yaml(), (
        "run: python -m service.openapi > openapi.yaml"
    )


def test_importing_the_app_does_not_import_torch() -> None:
    code = "import sys, service.app; assert 'torch' not in sys.modules, 'torch imported'; print('ok')"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr
