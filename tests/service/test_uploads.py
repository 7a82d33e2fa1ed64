"""The API in front of the queue, with no worker: upload limits, sniffing, validation, admission, idempotency,
cancellation of queued jobs, Redis outages, API keys, CORS and problem documents.

One real API process (uvicorn, its validation child) and a private redis-server serve the module;
each test starts from an empty queue and empty storage.
"""

from __future__ import annotations

import json
import select
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from tests.service.stack import Api, Stack, rss_bytes, wait_until

BAD = Path(__file__).resolve().parents[1] / "data" / "bad"
MESH_CAP = 2 << 20
VIDEO_CAP = 8 << 20
FIELD_CAP = 64 << 10
UPLOAD_CAP = MESH_CAP + VIDEO_CAP + 4 * FIELD_CAP + (64 << 10)  # Settings.max_upload_bytes
QUEUE_LIMIT = 6
MAX_VERTICES = 5000
PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, model_weights: Path) -> Iterator[Stack]:
    if not Path("/usr/bin/redis-server").exists():
        pytest.skip("redis-server is not installed")
    s = Stack(tmp_path_factory.mktemp("uploads"), model_weights, appendonly=True)
    yield s
    s.close()


@pytest.fixture(scope="module")
def api(stack: Stack) -> Api:
    api = stack.start_api(
        max_mesh_bytes=MESH_CAP,
        max_video_bytes=VIDEO_CAP,
        max_queue_depth=QUEUE_LIMIT,
        max_vertices=MAX_VERTICES,
        cors_origins="https://app.example",
        retry_after_s=7,
    )
    api.client.event_hooks["response"].append(_check_problem)
    api.wait_ready(need_worker=False)
    return api


def _check_problem(response: httpx.Response) -> None:
    """Every error answer of the API is a problem document (checked on every response of the module)."""
    if response.status_code >= 400:
        assert response.headers.get("content-type", "").startswith(PROBLEM), (
            response.status_code,
            response.headers,
        )


@pytest.fixture(autouse=True)
def clean(stack: Stack) -> Iterator[None]:
    yield
    if stack.redis.proc is not None and stack.redis.proc.alive():
        stack.redis.client().flushdb()
    shutil.rmtree(stack.storage / "jobs", ignore_errors=True)
    (stack.storage / "jobs").mkdir(parents=True, exist_ok=True)


def _queue_len(stack: Stack) -> int:
    r = stack.redis.client()
    return sum(r.llen(f"rq:queue:animate-{p}") for p in ("small", "official"))


def _raw_request(
    port: int,
    head: bytes,
    body_chunks: Iterator[bytes] | None = None,
    *,
    max_send: int = 0,
    timeout_s: float = 20.0,
) -> tuple[bytes, int, float]:
    """Send a request over a plain socket, stop sending as soon as an answer arrives.

    Returns (response bytes, body bytes sent, seconds to the first response byte).
    """
    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 16)
    t0 = time.monotonic()
    sent = 0
    data = b""
    try:
        sock.sendall(head)
        for chunk in body_chunks or ():
            readable, _, _ = select.select([sock], [], [], 0)
            if readable:
                break
            try:
                sock.sendall(chunk)
            except (BrokenPipeError, ConnectionResetError):
                break
            sent += len(chunk)
            if max_send and sent >= max_send:
                break
        select.select([sock], [], [], timeout_s)
        t_first = time.monotonic() - t0
        while True:
            try:
                part = sock.recv(65536)
            except (ConnectionResetError, TimeoutError):
                break
            if not part:
                break
            data += part
            if b"\r\n\r\n" in data:
                head_end = data.index(b"\r\n\r\n")
                length = [
                    int(line.split(b":")[1])
                    for line in data[:head_end].split(b"\r\n")
                    if line.lower().startswith(b"content-length:")
                ]
                if length and len(data) >= head_end + 4 + length[0]:
                    break
    finally:
        sock.close()
    return data, sent, t_first


def _port(api: Api) -> int:
    return int(api.base_url.rsplit(":", 1)[1])


# ---------------------------------------------------------------------- byte caps
def test_content_length_one_byte_over_the_cap_is_refused_before_the_body(api: Api) -> None:
    head = (
        f"POST /animate HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
        f"Content-Length: {UPLOAD_CAP + 1}\r\n\r\n"
    ).encode()
    data, sent, t_first = _raw_request(_port(api), head)
    assert data.startswith(b"HTTP/1.1 413"), data[:200]
    assert PROBLEM.encode() in data and b'"code":"payload_too_large"' in data
    assert sent == 0 and t_first < 2.0
    # a declared gigabyte is refused just as fast: the answer does not depend on the body size
    head_1g = head.replace(str(UPLOAD_CAP + 1).encode(), str(1 << 30).encode())
    data, _, t_first_1g = _raw_request(_port(api), head_1g)
    assert data.startswith(b"HTTP/1.1 413") and t_first_1g < 2.0


def test_file_part_one_byte_over_its_cap_is_413(api: Api, tiny_inputs: tuple[Path, Path]) -> None:
    _, video = tiny_inputs
    over = b"glTF" + b"\0" * (MESH_CAP - 3)  # MESH_CAP + 1 bytes
    r = api.client.post("/animate", files={"mesh": ("m.glb", over), "video": ("v.mp4", video.read_bytes())})
    assert (
        r.status_code == 413
        and r.json()["code"] == "payload_too_large"
        and r.json()["reason"] == "mesh_too_large"
    )
    at_cap = b"glTF" + b"\0" * (MESH_CAP - 4)  # exactly the cap: size accepted, content refused
    r = api.client.post("/animate", files={"mesh": ("m.glb", at_cap), "video": ("v.mp4", video.read_bytes())})
    assert r.status_code == 422 and r.json()["code"] == "invalid_mesh", r.text


def test_chunked_gigabyte_upload_is_cut_off_and_memory_stays_flat(api: Api, stack: Stack) -> None:
    """1 GiB sent chunked (no Content-Length): 413 after the video cap, API RSS grows < 10 MB."""
    boundary = "rdmeshtest"
    head = (
        f"POST /animate HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary={boundary}\r\n"
        f"Transfer-Encoding: chunked\r\n\r\n"
    ).encode()
    part_head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="video"; filename="v.mp4"\r\n'
        f"Content-Type: video/mp4\r\n\r\n"
    ).encode()
    block = b"\x00\x00\x00\x18ftypisom" + b"\x5a" * ((1 << 20) - 12)

    def chunks() -> Iterator[bytes]:
        yield b"%x\r\n%s\r\n" % (len(part_head), part_head)
        for _ in range(1024):  # 1 GiB
            yield b"%x\r\n%s\r\n" % (len(block), block)

    pid = api.proc.pid
    rss0 = rss_bytes(pid)
    peak = [rss0]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], rss_bytes(pid))
            time.sleep(0.02)

    t = threading.Thread(target=sample, daemon=True)
    t.start()
    try:
        data, sent, _ = _raw_request(_port(api), head, chunks(), timeout_s=60)
    finally:
        stop.set()
        t.join()
    assert data.startswith(b"HTTP/1.1 413"), data[:300]
    assert b'"code":"payload_too_large"' in data
    assert sent < 64 << 20, f"{sent} bytes went out before the 413"
    growth = peak[0] - rss0
    print(f"chunked 1 GiB upload: 413 after {sent / 2**20:.1f} MiB sent; API RSS +{growth / 2**20:.2f} MiB")
    assert growth < 10 << 20
    assert not any((stack.storage / "uploads").iterdir()), "the partial upload was not removed"


# ---------------------------------------------------------------------- sniffing and validation
def test_wrong_magic_is_415(api: Api, tiny_inputs: tuple[Path, Path]) -> None:
    mesh, video = tiny_inputs
    png = (BAD / "mesh_png_named.glb").read_bytes()
    r = api.client.post("/animate", files={"mesh": ("m.glb", png), "video": ("v.mp4", video.read_bytes())})
    assert (r.status_code, r.json()["code"], r.json()["reason"]) == (
        415,
        "unsupported_media_type",
        "not_gltf",
    )
    r = api.client.post(
        "/animate", files={"mesh": ("m.glb", mesh.read_bytes()), "video": ("v.mp4", b"hello")}
    )
    assert (r.status_code, r.json()["code"], r.json()["reason"]) == (
        415,
        "unsupported_media_type",
        "unrecognized_format",
    )
    r = api.client.post("/animate", content=b"{}", headers={"Content-Type": "application/json"})
    assert (r.status_code, r.json()["reason"]) == (415, "not_multipart")


def test_bad_input_corpus_is_refused_and_never_reaches_the_queue(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    mesh, video = tiny_inputs
    mesh_cases = json.loads((BAD / "mesh_cases.json").read_text())
    video_cases = json.loads((BAD / "video_cases.json").read_text())
    seen = 0
    for name, exp in mesh_cases.items():
        if exp.get("options"):  # a limit of its own (max_vertices): checked below against the API's limit
            continue
        r = api.client.post(
            "/animate",
            files={"mesh": (name, (BAD / name).read_bytes()), "video": ("v.mp4", video.read_bytes())},
        )
        body = r.json()
        assert r.status_code >= 400, (name, body)
        want = (exp["code"], exp["reason"])
        if exp["reason"] == "not_gltf":  # sniffed in the API: not a glTF at all is an unsupported type
            want = (
                "unsupported_media_type",
                "empty_file" if (BAD / name).stat().st_size == 0 else "not_gltf",
            )
        assert (body["code"], body["reason"]) == want, (name, body)
        assert 400 <= r.status_code < 500 and r.status_code == body["status"]
        seen += 1
    for name, exp in video_cases.items():
        r = api.client.post(
            "/animate",
            files={"mesh": ("m.glb", mesh.read_bytes()), "video": (name, (BAD / name).read_bytes())},
        )
        body = r.json()
        exp = exp.get("as_input", exp)  # a PNG is a still image to the service
        assert (body["code"], body["reason"]) == (exp["code"], exp["reason"]), (name, body)
        assert 400 <= r.status_code < 500
        seen += 1
    from worker.rqworker import write_sample_inputs

    big, _ = write_sample_inputs(stack.root / "big", side=75, frames=2)  # 5625 vertices > MAX_VERTICES
    r = api.client.post(
        "/animate", files={"mesh": ("m.glb", big.read_bytes()), "video": ("v.mp4", video.read_bytes())}
    )
    assert (r.status_code, r.json()["code"], r.json()["reason"]) == (
        413,
        "mesh_too_large",
        "too_many_vertices",
    )
    seen += 1
    assert seen == len(mesh_cases) + len(video_cases) >= 30
    assert _queue_len(stack) == 0
    assert not any((stack.storage / "jobs").iterdir()), "a refused upload left a job directory"
    assert not any((stack.storage / "uploads").iterdir()), "a refused upload left its files"


def test_parameters_are_validated(api: Api, tiny_inputs: tuple[Path, Path]) -> None:
    mesh, video = tiny_inputs
    cases = [
        ({"steps": "1"}, "invalid_value"),
        ({"bogus": "1"}, "unknown_field"),
        ({"params": "{not json"}, "bad_params_json"),
        ({"params": "[1, 2]"}, "bad_params_json"),
        ({"params": json.dumps({"seed": 1}), "seed": "2"}, "duplicate_field"),
        ({"segmentation": "chroma"}, "invalid_value"),
        ({"params": json.dumps({"device": "tpu"})}, "invalid_value"),
    ]
    for fields, reason in cases:
        r = api.client.post(
            "/animate",
            files={"mesh": ("m.glb", mesh.read_bytes()), "video": ("v.mp4", video.read_bytes())},
            data=fields,
        )
        assert (r.status_code, r.json()["code"], r.json()["reason"]) == (422, "invalid_parameters", reason), (
            fields
        )
    r = api.client.post("/animate", files={"mesh": ("m.glb", mesh.read_bytes())})
    assert (r.status_code, r.json()["reason"]) == (422, "missing_file")
    r = api.submit(mesh, video, segmentation="chroma", chroma="0,0,0", steps="3", preview="false")
    assert r.status_code == 202, r.text
    params = r.json()["params"]
    assert params["chroma"] == [0, 0, 0] and params["steps"] == 3 and params["preview"] is False


# ---------------------------------------------------------------------- jobs without a worker
def test_submit_then_cancel_a_queued_job(api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]) -> None:
    r = api.submit(*tiny_inputs, params={"steps": 2})
    assert r.status_code == 202 and r.headers["location"] == f"/jobs/{r.json()['id']}"
    job = r.json()
    assert job["status"] == "queued" and job["queue_position"] == 0 and job["progress"]["fraction"] == 0.0
    assert job["inputs"]["mesh"]["vertices"] == 100 and job["inputs"]["video"]["frames_used"] == 16
    jid = job["id"]
    assert api.client.get(f"/jobs/{jid}/animation.glb").json()["code"] == "job_not_finished"
    t0 = time.monotonic()
    r = api.client.delete(f"/jobs/{jid}")
    assert r.status_code == 200 and r.json()["status"] == "canceled"
    assert time.monotonic() - t0 < 1.0
    j = api.job(jid)
    assert j["status"] == "canceled" and j["error"]["code"] == "canceled" and j["expires_at"]
    assert _queue_len(stack) == 0, "a canceled job is still queued"
    assert api.client.delete(f"/jobs/{jid}").json()["status"] == "canceled"  # no-op
    assert api.client.get(f"/jobs/{jid}/report.json").status_code == 409
    assert api.client.get("/jobs/j_nope").status_code == 404
    assert api.client.delete("/jobs/j_nope").json()["code"] == "job_not_found"
    assert api.client.get("/jobs/..%2Fetc").status_code in (404, 422)


def test_expired_jobs_answer_410_and_are_swept(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    jid = api.submit(*tiny_inputs).json()["id"]
    api.client.delete(f"/jobs/{jid}")
    status_file = stack.job_dir(jid) / "status.json"
    doc = json.loads(status_file.read_text())
    doc["expires_at_unix"] = time.time() - 1  # as if the retention had passed
    status_file.write_text(json.dumps(doc))
    for path in (f"/jobs/{jid}", f"/jobs/{jid}/animation.glb", f"/jobs/{jid}/report.json"):
        r = api.client.get(path)
        assert (r.status_code, r.json()["code"]) == (410, "job_expired"), path
    from worker.storage import LocalStorage

    assert LocalStorage(stack.storage).sweep().expired_jobs == 1
    assert not (stack.job_dir(jid) / "input").exists()
    assert api.client.get(f"/jobs/{jid}").status_code == 410  # the tombstone still answers


def test_one_idempotency_key_makes_one_job(api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]) -> None:
    mesh, video = tiny_inputs
    files = {"mesh": ("m.glb", mesh.read_bytes()), "video": ("v.mp4", video.read_bytes())}

    def post(_: int) -> httpx.Response:
        with httpx.Client(base_url=api.base_url, timeout=60) as c:
            return c.post("/animate", files=files, data={"steps": "2"}, headers={"Idempotency-Key": "k-123"})

    with ThreadPoolExecutor(20) as pool:
        responses = list(pool.map(post, range(20)))
    assert [r.status_code for r in responses] == [202] * 20, [
        r.text for r in responses if r.status_code != 202
    ]
    ids = {r.json()["id"] for r in responses}
    assert len(ids) == 1
    assert sum(r.headers.get("idempotency-replayed") == "true" for r in responses) == 19
    assert _queue_len(stack) == 1 and len(list((stack.storage / "jobs").iterdir())) == 1
    r = api.client.post("/animate", files=files, data={"steps": "3"}, headers={"Idempotency-Key": "k-123"})
    assert (r.status_code, r.json()["reason"]) == (422, "idempotency_key_reused")
    assert not any((stack.storage / "uploads").iterdir())


def test_full_queue_answers_503_with_retry_after(api: Api, tiny_inputs: tuple[Path, Path]) -> None:
    for i in range(QUEUE_LIMIT):
        assert api.submit(*tiny_inputs, seed=str(i)).status_code == 202
    r = api.submit(*tiny_inputs)
    assert r.status_code == 503 and r.headers["retry-after"] == "7"
    assert (r.json()["code"], r.json()["reason"]) == ("queue_unavailable", "queue_full")
    metrics = api.client.get("/metrics").text
    assert 'rdmesh_queue_depth{queue="animate-small"} 6' in metrics
    assert 'rdmesh_http_requests_total{method="POST",route="/animate",status="503"} 1' in metrics


def test_redis_outage_gives_503_never_500_and_aof_keeps_the_jobs(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    ids = [api.submit(*tiny_inputs, seed=str(i)).json()["id"] for i in range(3)]
    stack.redis.stop()
    try:
        for method, path in [("GET", f"/jobs/{ids[0]}"), ("DELETE", f"/jobs/{ids[1]}"), ("GET", "/readyz")]:
            r = api.client.request(method, path)
            assert r.status_code == 503 and r.json()["code"] == "queue_unavailable", (path, r.text)
            assert "retry-after" in r.headers
        r = api.submit(*tiny_inputs)
        assert r.status_code == 503 and r.json()["code"] == "queue_unavailable"
        assert api.client.get("/healthz").status_code == 200
        assert "rdmesh_redis_up 0" in api.client.get("/metrics").text
    finally:
        stack.redis.start()
    wait_until(
        lambda: api.client.get(f"/jobs/{ids[0]}").status_code == 200, 15, "API back after Redis restart"
    )
    assert [api.job(i)["status"] for i in ids] == ["queued"] * 3
    assert _queue_len(stack) == 3


def test_redis_kill9_right_after_202_loses_at_most_the_last_second(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    """appendfsync always: no acknowledged job is lost; everysec: only those of the last second may be,
    and the API reports such a job as failed/job_lost instead of pretending it is queued. (A kill -9
    of the process keeps what Redis already wrote to the OS; the one-second window is a host crash's.)"""
    r = stack.redis.client()
    r.config_set("appendfsync", "always")
    safe = [api.submit(*tiny_inputs, seed=str(i)).json()["id"] for i in range(3)]
    stack.redis.stop(kill=True)
    stack.redis.start()
    wait_until(lambda: api.client.get(f"/jobs/{safe[0]}").status_code == 200, 15, "API back")
    assert [api.job(i)["status"] for i in safe] == ["queued"] * 3
    for i in safe:  # make room under the queue limit
        assert api.client.delete(f"/jobs/{i}").json()["status"] == "canceled"
    # everysec (the default): jobs older than a second survive a kill -9
    old = [api.submit(*tiny_inputs, seed=str(10 + i)).json()["id"] for i in range(3)]
    time.sleep(1.5)
    recent = [api.submit(*tiny_inputs, seed=str(20 + i)).json()["id"] for i in range(3)]
    stack.redis.stop(kill=True)
    stack.redis.start()
    wait_until(lambda: api.client.get(f"/jobs/{old[0]}").status_code == 200, 15, "API back")
    assert [api.job(i)["status"] for i in old] == ["queued"] * 3
    recent_status = [api.job(i) for i in recent]
    lost = [j for j in recent_status if j["status"] != "queued"]
    print(f"kill -9 of Redis (everysec): {len(lost)}/3 jobs acknowledged in the last second lost")
    assert all(j["status"] == "failed" and j["error"]["code"] == "job_lost" for j in lost)


def test_a_job_redis_lost_is_reported_failed_job_lost(
    api: Api, stack: Stack, tiny_inputs: tuple[Path, Path]
) -> None:
    jid = api.submit(*tiny_inputs).json()["id"]
    r = stack.redis.client()
    r.delete(f"rq:job:{jid}")
    r.lrem("rq:queue:animate-small", 0, jid)
    j = api.job(jid)
    assert j["status"] == "failed" and (j["error"]["code"], j["error"]["reason"]) == (
        "job_lost",
        "queue_state_lost",
    )


def test_cors_preflight_for_configured_origins(api: Api) -> None:
    r = api.client.options(
        "/animate",
        headers={
            "Origin": "https://app.example",
            "Access-Control-Request-Method": "POST",
            "Access-Control-Request-Headers": "Idempotency-Key",
        },
    )
    assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://app.example"
    r = api.client.get("/healthz", headers={"Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in r.headers


def test_unknown_routes_and_methods_are_problems(api: Api) -> None:
    assert api.client.get("/nope").json()["code"] == "not_found"
    r = api.client.put("/animate")
    assert r.status_code == 405 and r.json()["code"] == "method_not_allowed"
    r = api.client.post("/healthz", content=b"x" * ((1 << 20) + 1))
    assert r.status_code == 413


def test_api_keys(stack: Stack, tiny_inputs: tuple[Path, Path]) -> None:
    keyed = stack.start_api(api_keys="alpha,beta")
    keyed.client.event_hooks["response"].append(_check_problem)
    r = keyed.submit(*tiny_inputs)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "APIKey"
    assert keyed.client.get("/jobs/j_x", headers={"X-API-Key": "gamma"}).status_code == 401
    keyed.wait_ready(need_worker=False)
    r = keyed.submit(*tiny_inputs, headers={"X-API-Key": "alpha"})
    assert r.status_code == 202, r.text
    jid = r.json()["id"]
    assert keyed.client.get(f"/jobs/{jid}", headers={"X-API-Key": "alpha"}).status_code == 200
    assert keyed.client.get(f"/jobs/{jid}", headers={"X-API-Key": "beta"}).status_code == 404  # not its job
    assert keyed.client.get("/healthz").status_code == 200 and keyed.client.get("/metrics").status_code == 200


def test_api_process_never_loads_torch(api: Api, tiny_inputs: tuple[Path, Path]) -> None:
    """After validating uploads: the decoders are mapped only in the validation child, torch nowhere in the API.

    The child really did the checking (it has FFmpeg's libavcodec mapped); since mesh I/O is torch-free
    (model/weld.py) neither process maps libtorch.
    """
    assert api.submit(*tiny_inputs).status_code == 202
    maps = Path(f"/proc/{api.proc.pid}/maps").read_text()
    assert "libtorch" not in maps and "libavcodec" not in maps
    import psutil

    children = [Path(f"/proc/{c.pid}/maps").read_text() for c in psutil.Process(api.proc.pid).children()]
    assert any("libavcodec" in m for m in children)
    assert not any("libtorch" in m for m in children)
