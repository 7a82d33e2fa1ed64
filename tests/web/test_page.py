"""The try-it page at ``/`` in a real browser: headless Chromium (Debian's) driven by playwright-core
(npm, ``web/``) through ``browser.mjs``, against real processes: redis-server, an ``rdmesh worker``
and the API (uvicorn) with API keys on and CORS open to a second origin that serves the same page.

The browser checks live in ``browser.mjs`` (one language for the test logic); this file starts the
processes, works out what the API itself answers, runs a scenario and reports its figures.
Screenshots go to ``tests/artifacts/web/``. Workers sleep ``STAGE_DELAY_S`` at every stage boundary
(the workers' test-only setting) so that a job is seen mid-way and can be canceled while running.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.service.stack import REDIS_SERVER, Api, Proc, Stack, free_port, wait_until

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "robot_dance"
BAD_MESH = REPO / "tests" / "data" / "bad" / "mesh_truncated.glb"
BROWSER_JS = Path(__file__).with_name("browser.mjs")
WEB = REPO / "web"
STATIC = REPO / "service" / "static"
ARTIFACTS = REPO / "tests" / "artifacts" / "web"
KEY = "browser-test-key"
STEPS = 2
STAGE_DELAY_S = 0.4


def chromium_path() -> str | None:
    for name in (os.environ.get("RDMESH_CHROMIUM"), "chromium", "chromium-browser"):
        if name and (found := shutil.which(name)):
            return found
    return None


@pytest.fixture(scope="module")
def chromium() -> str:
    """Chromium and node, and playwright-core installed from web/'s lock file on first use."""
    if shutil.which("node") is None:
        pytest.skip("node is not installed: the browser tests need it (apt-get install nodejs npm)")
    found = chromium_path()
    if found is None:
        pytest.skip("chromium is not installed: the browser tests need it (apt-get install chromium)")
    if not (WEB / "node_modules" / "playwright-core").is_dir() or not (STATIC / "vendor").is_dir():
        subprocess.run(["make", "web"], cwd=REPO, check=True, timeout=600)
    return found


@pytest.fixture(scope="module")
def web_stack(tmp_path_factory: pytest.TempPathFactory, model_weights: Path, chromium: str) -> Iterator[dict]:
    """Redis, one worker, the API (keys on, CORS for the second origin) and a static server there."""
    if not Path(REDIS_SERVER).exists():
        pytest.skip(f"{REDIS_SERVER} is not installed")
    root = tmp_path_factory.mktemp("web")
    stack = Stack(root, model_weights, appendonly=False)
    try:
        site = root / "site"
        site.mkdir()
        (site / "static").symlink_to(STATIC, target_is_directory=True)
        port = free_port()
        static = Proc(
            "static",
            [sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1", "--directory", str(site)],
            dict(os.environ),
            stack.logs,
        )
        stack.procs.append(static)
        other_origin = f"http://127.0.0.1:{port}"
        worker = stack.start_worker(warmup=False, stage_delay_s=STAGE_DELAY_S)
        api = stack.start_api(api_keys=KEY, cors_origins=other_origin)
        wait_until(lambda: httpx.get(f"{other_origin}/static/index.html").status_code == 200, 30, "static server")
        stack.wait_worker_ready(worker)
        api.wait_ready()
        yield {"stack": stack, "api": api, "other_origin": other_origin, "chromium": chromium}
    finally:
        stack.close()


def run_browser(scenario: str, cfg: dict[str, Any], stack: Stack, timeout_s: float = 240) -> dict[str, Any]:
    proc = subprocess.run(
        ["node", str(BROWSER_JS), scenario, json.dumps({**cfg, "artifacts": str(ARTIFACTS)})],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    if proc.returncode != 0:
        logs = "\n".join(f"--- {p.name}\n{p.tail(15)}" for p in stack.procs)
        pytest.fail(f"browser scenario {scenario!r} failed:\n{proc.stderr[-6000:]}\n{logs}")
    figures = json.loads(proc.stdout.strip().splitlines()[-1])
    print(json.dumps({k: v for k, v in figures.items() if k != "logs"}))
    print("\n".join(figures["logs"]))
    return figures


def _base_cfg(env: dict) -> dict[str, Any]:
    return {
        "chromium": env["chromium"],
        "api": env["api"].base_url,
        "key": KEY,
        "mesh": str(EXAMPLE / "mesh.glb"),
        "video": str(EXAMPLE / "video.mp4"),
        "steps": STEPS,
    }


def test_page_runs_a_job_and_plays_the_result(web_stack: dict) -> None:
    """Same origin, with the key: upload the bundled example, watch it run, play and scrub the result."""
    api: Api = web_stack["api"]
    cfg = {**_base_cfg(web_stack), "page": f"{api.base_url}/"}
    figures = run_browser("happy", cfg, web_stack["stack"])
    for name in ("idle", "running", "result"):
        assert (ARTIFACTS / f"{name}.png").stat().st_size > 10_000, name
    # What the page downloaded is what the API holds for that job.
    job_id = figures["downloads"]["job"]
    glb = api.client.get(f"/jobs/{job_id}/animation.glb", headers={"X-API-Key": KEY})
    assert glb.status_code == 200 and len(glb.content) == figures["downloads"]["glb"]
    assert 0.1 < figures["progress_mid"] < 0.9
    assert figures["scrub_max_vertex_move"] > 0


def test_page_poses_the_mesh_from_an_image(web_stack: dict, tmp_path: Path) -> None:
    """A still image in the video slot: shown as an image, the job runs, posed.glb is offered."""
    from tests.worker.media_cases import first_frame, save_image

    api: Api = web_stack["api"]
    png = save_image(tmp_path / "pose.png", first_frame())
    cfg = {**_base_cfg(web_stack), "page": f"{api.base_url}/", "image": str(png)}
    figures = run_browser("image", cfg, web_stack["stack"])
    job_id = figures["downloads"]["job"]
    posed = api.client.get(f"/jobs/{job_id}/posed.glb", headers={"X-API-Key": KEY})
    assert posed.status_code == 200 and len(posed.content) == figures["downloads"]["posed"]


def test_page_from_another_origin_shows_errors_and_cancels(web_stack: dict) -> None:
    """Cross-origin (CORS), keys on: the page shows the API's problem documents and cancels a job."""
    api: Api = web_stack["api"]
    files = {
        "mesh": ("mesh.glb", BAD_MESH.read_bytes()),
        "video": ("video.mp4", (EXAMPLE / "video.mp4").read_bytes()),
    }
    unauthorized = api.client.post("/animate", files=files, data={"steps": str(STEPS)})
    bad_mesh = api.client.post("/animate", files=files, data={"steps": str(STEPS)}, headers={"X-API-Key": KEY})
    assert unauthorized.status_code == 401 and bad_mesh.status_code == 422, (unauthorized.text, bad_mesh.text)
    page = f"{web_stack['other_origin']}/static/index.html?api={api.base_url}"
    cfg = {
        **_base_cfg(web_stack),
        "page": page,
        "bad_mesh": str(BAD_MESH),
        "expect": {"unauthorized": unauthorized.json(), "bad_mesh": bad_mesh.json()},
    }
    figures = run_browser("errors", cfg, web_stack["stack"])
    assert (ARTIFACTS / "error.png").is_file()
    job = api.client.get(f"/jobs/{figures['canceled']['job']}", headers={"X-API-Key": KEY}).json()
    assert job["status"] == "canceled" and job["error"]["code"] == "canceled"


def test_page_and_its_modules_are_served() -> None:
    """``/`` is the page; every script, style sheet and import-map target it names is served."""
    import re

    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    if not (STATIC / "vendor").is_dir():
        if shutil.which("node") is None:
            pytest.skip("node is not installed: three.js cannot be vendored (make web)")
        subprocess.run(["make", "web"], cwd=REPO, check=True, timeout=600)
    client = TestClient(create_app(Settings()))  # no lifespan: static files need no Redis
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', page.text, re.S).group(1))["imports"]
    urls = re.findall(r'(?:src|href)="(/static/[^"]+)"', page.text) + [imports["three"]]
    addons = imports["three/addons/"]
    urls += [addons + "controls/OrbitControls.js", addons + "loaders/GLTFLoader.js"]
    for url in urls:
        r = client.get(url)
        assert r.status_code == 200 and len(r.content) > 100, url
    viewer = client.get("/static/viewer.js").text
    assert "three/addons/controls/OrbitControls.js" in viewer and "from 'three'" in viewer
    assert client.get("/static/nope.js").json()["code"] == "not_found"
    assert "/" not in client.get("/openapi.json").json()["paths"]
