"""The service with the inputs of issue 11, on real processes (redis-server, the API, an ``rdmesh worker``):
a still image (pose retargeting, a second output file) and a video longer than one window (its windows
planned at upload and reported while it runs)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.service.stack import Api, Stack
from tests.worker.media_cases import save_image

PARAMS = {"steps": 2, "preview": False}


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, model_weights: Path) -> Iterator[Stack]:
    if not Path("/usr/bin/redis-server").exists():
        pytest.skip("redis-server is not installed")
    s = Stack(tmp_path_factory.mktemp("media"), model_weights, job_timeout_s=300)
    yield s
    s.close()


@pytest.fixture(scope="module")
def api(stack: Stack) -> Api:
    api = stack.start_api()
    worker = stack.start_worker(stage_delay_s=0.1)  # a short pause per stage: progress can be watched
    stack.wait_worker_ready(worker)
    api.wait_ready()
    return api


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The 100-vertex grid, a 100-frame video of a moving disc (2 windows) and its first frame as a PNG."""
    from worker.rqworker import write_sample_inputs
    from worker.video import read_frames

    d = tmp_path_factory.mktemp("inputs")
    mesh, video = write_sample_inputs(d, side=10, frames=100, size=64)
    png = save_image(d / "disc.png", read_frames(video, num_frames=1).rgb[0])
    return {"mesh": mesh, "video": video, "image": png}


def test_an_image_gives_a_transition_and_a_posed_glb(api: Api, stack: Stack, inputs, gltf_validator) -> None:
    r = api.submit(inputs["mesh"], inputs["image"], params=PARAMS)
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["inputs"]["video"]["format"] == "png" and job["inputs"]["video"]["kind"] == "image"
    assert job["inputs"]["video"]["windows"] == 1
    assert sorted(p.name for p in (stack.job_dir(job["id"]) / "input").iterdir()) == ["mesh.glb", "video.png"]
    job = api.wait_status(job["id"], ("succeeded", "failed"), 240)
    assert job["status"] == "succeeded", job["error"]
    out = job["outputs"]
    assert out["posed"] == f"/jobs/{job['id']}/posed.glb" and out["preview"] is None
    for url in (out["animation"], out["posed"]):
        resp = api.client.get(url)
        assert resp.status_code == 200 and resp.headers["content-type"] == "model/gltf-binary"
        path = stack.root / Path(url).name
        path.write_bytes(resp.content)
        (rep,) = gltf_validator.validate(path)
        assert rep["errors"] == 0, (url, rep["messages"])
    part = api.client.get(out["posed"], headers={"Range": "bytes=0-3"})
    assert part.status_code == 206 and part.content == b"glTF"
    report = api.client.get(out["report"]).json()
    assert report["input"]["video"]["kind"] == "image" and report["output"]["frames"] == 31
    assert report["output"]["posed"]["file"] == "posed.glb"
    assert sorted(p.name for p in (stack.job_dir(job["id"]) / "output").iterdir()) == [
        "animation.glb", "posed.glb", "report.json"]


def test_bad_images_are_refused_before_queueing(api: Api, stack: Stack, inputs, tmp_path) -> None:
    rng = np.random.default_rng(0)
    grey = save_image(tmp_path / "grey.png", np.full((64, 64, 3), 128, np.uint8))
    noisy = save_image(tmp_path / "noise.jpg", rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))
    cut = tmp_path / "cut.png"
    cut.write_bytes(inputs["image"].read_bytes()[:60])
    cases = {grey: ("no_foreground", "empty"), noisy: ("no_foreground", "cluttered_background"),
             cut: ("invalid_video", "corrupt_image")}
    before = set((stack.storage / "jobs").iterdir())
    for path, want in cases.items():
        r = api.submit(inputs["mesh"], path, params=PARAMS)
        body = r.json()
        assert r.status_code == 422 and (body["code"], body["reason"]) == want, (path.name, body)
    assert set((stack.storage / "jobs").iterdir()) == before


def test_a_long_video_reports_its_windows(api: Api, stack: Stack, inputs) -> None:
    r = api.submit(inputs["mesh"], inputs["video"], params=PARAMS)
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["inputs"]["video"]["frames_used"] == 100 and job["inputs"]["video"]["windows"] == 2
    assert job["progress"]["windows"] == 2
    seen: list[tuple[int | None, int | None]] = []
    job = api.wait_status(job["id"], ("succeeded", "failed"), 240,
                          on_poll=lambda j: seen.append((j["progress"].get("window"), j["progress"].get("windows"))))
    assert job["status"] == "succeeded", job["error"]
    running = {w for w, _ in seen if w is not None}
    print(f"progress.window seen while polling: {sorted(running)}")
    assert {1, 2} <= running and all(n == 2 for _, n in seen if n is not None)
    assert job["metrics"]["windows"] == 2 and job["progress"]["windows"] == 2
    report = api.client.get(job["outputs"]["report"]).json()
    assert report["output"]["frames"] == 100 and len(report["windows"]) == 2 and len(report["seams"]) == 1
    assert job["outputs"]["posed"] is None
    r = api.client.get(f"/jobs/{job['id']}/posed.glb")
    assert r.status_code == 404 and r.json()["code"] == "output_not_found"
    single = api.submit(inputs["mesh"], inputs["video"], params={**PARAMS, "windows": "single"}).json()
    assert single["inputs"]["video"]["windows"] == 1 and single["inputs"]["video"]["frames_used"] == 64
    done = api.wait_status(single["id"], ("succeeded", "failed"), 240)
    assert done["status"] == "succeeded" and json.loads(
        api.client.get(done["outputs"]["report"]).content)["output"]["frames"] == 64


def test_overlap_beyond_half_a_window_is_refused(api: Api, inputs) -> None:
    r = api.submit(inputs["mesh"], inputs["video"], params={**PARAMS, "overlap": 40})
    assert r.status_code == 422 and (r.json()["code"], r.json()["reason"]) == ("invalid_parameters", "overlap")
