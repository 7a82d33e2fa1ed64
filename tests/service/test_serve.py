"""``rdmesh serve``: a private Redis, a worker and the API from one command; a job runs; Ctrl-C stops all."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import psutil
import pytest

from tests.service.stack import REPO, free_port, wait_until


def test_serve_runs_a_job_and_ctrl_c_stops_everything(
    tmp_path: Path, model_weights: Path, tiny_inputs: tuple[Path, Path]
) -> None:
    if not Path("/usr/bin/redis-server").exists():
        pytest.skip("redis-server is not installed")
    port = free_port()
    storage = tmp_path / "storage"
    env = {k: v for k, v in os.environ.items() if not k.startswith("RDMESH_") and k != "REDIS_URL"}
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["RDMESH_WARMUP"] = "false"
    log = open(tmp_path / "serve.log", "wb")  # noqa: SIM115
    cmd = [
        sys.executable,
        "-c",
        "from worker.cli import main; main()",
        "serve",
        "--port",
        str(port),
        "--storage-root",
        str(storage),
        "--weights",
        str(model_weights),
    ]
    sup = subprocess.Popen(
        cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=REPO
    )
    children: list[psutil.Process] = []
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as client:
            wait_until(
                lambda: client.get("/readyz").status_code == 200 or sup.poll() is not None,
                240,
                "serve ready",
                interval_s=0.5,
            )
            assert sup.poll() is None, (tmp_path / "serve.log").read_text()
            children = psutil.Process(sup.pid).children(recursive=True)
            names = " ".join(" ".join(c.cmdline()) for c in children)
            assert "redis-server" in names and "uvicorn" in names
            assert sum(c.cmdline()[-1] == "worker" for c in children) == 1
            mesh, video = tiny_inputs
            r = client.post(
                "/animate",
                files={"mesh": mesh.read_bytes(), "video": video.read_bytes()},
                data={"steps": "2", "preview": "false"},
            )
            assert r.status_code == 202, r.text
            jid = r.json()["id"]
            job = wait_until(
                lambda: (j := client.get(f"/jobs/{jid}").json())["status"] in ("succeeded", "failed") and j,
                120,
                "the job",
            )
            assert job["status"] == "succeeded", job["error"]
            # a worker that dies is replaced by the supervisor
            (old,) = [c for c in children if c.cmdline()[-1] == "worker"]
            old.kill()
            old.wait(10)

            def replaced() -> list[psutil.Process]:
                procs = psutil.Process(sup.pid).children(recursive=True)
                return [c for c in procs if c.cmdline()[-1:] == ["worker"] and c.pid != old.pid]

            new_workers = wait_until(replaced, 30, "a new worker")
            children = [c for c in children if c.pid != old.pid] + new_workers
        t0 = time.monotonic()
        sup.send_signal(signal.SIGINT)  # Ctrl-C
        assert sup.wait(timeout=60) == 0, (tmp_path / "serve.log").read_text()[-3000:]
        print(f"rdmesh serve stopped {time.monotonic() - t0:.1f} s after Ctrl-C")
        gone, alive = psutil.wait_procs(children, timeout=10)
        assert not alive, [" ".join(p.cmdline()) for p in alive]
        assert (storage / ".redis").is_dir() and any((storage / ".redis").rglob("*.aof*"))
    finally:
        if sup.poll() is None:
            os.killpg(sup.pid, signal.SIGKILL)
        for c in children:
            if c.is_running():
                c.kill()
        log.close()
