"""Storage layout, atomic publication of results, and the retention sweeper (no processes)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from worker.storage import LocalStorage, read_json, valid_job_id, write_json_atomic


def test_job_ids_are_safe_path_components() -> None:
    assert valid_job_id("j_0123abcd") and valid_job_id("A-b_9")
    for bad in ("", "..", "../x", "a/b", "a:b", "a" * 65, "j x", "j\0"):
        assert not valid_job_id(bad), bad
    with pytest.raises(ValueError):
        LocalStorage.__new__(LocalStorage).job("../etc")


def _job(storage: LocalStorage, job_id: str = "j_1") -> Path:
    up = storage.new_upload_dir()
    (up / "mesh.glb").write_bytes(b"glTF")
    (up / "video.mp4").write_bytes(b"....ftyp")
    storage.accept_upload(up, job_id, {"id": job_id, "params": {}})
    assert not up.exists()
    return storage.job(job_id).root


def test_accept_then_publish_is_atomic_and_idempotent(tmp_path: Path) -> None:
    s = LocalStorage(tmp_path)
    root = _job(s)
    files = s.job("j_1")
    assert files.input_file("mesh").name == "mesh.glb" and files.input_file("video").name == "video.mp4"
    assert s.read_manifest("j_1") == {"id": "j_1", "params": {}}
    for attempt in ("a1", "a2"):  # a retry writes the same paths; debris of the first attempt is removed
        work = s.fresh_work_dir("j_1", attempt)
        assert [p.name for p in files.work.iterdir()] == [attempt]
        (work / "animation.glb").write_bytes(attempt.encode())
        (work / "report.json").write_text("{}")
    assert s.publish_outputs("j_1", work) == ["animation.glb", "report.json"]
    assert (root / "output" / "animation.glb").read_bytes() == b"a2"
    assert not files.work.exists()
    assert not [p for p in root.rglob("*") if p.name.endswith(".tmp")]


def test_write_json_atomic_replaces_whole_files(tmp_path: Path) -> None:
    p = tmp_path / "d" / "x.json"
    write_json_atomic(p, {"a": 1})
    write_json_atomic(p, {"a": 2})
    assert read_json(p) == {"a": 2} and os.listdir(p.parent) == ["x.json"]
    p.write_text("{broken")
    assert read_json(p) is None and read_json(tmp_path / "missing.json") is None


def test_sweep_expires_files_then_tombstones_and_stale_uploads(tmp_path: Path) -> None:
    s = LocalStorage(tmp_path, tombstone_s=100.0)
    now = time.time()
    for jid, expires in (("j_old", now - 10), ("j_new", now + 1000), ("j_ancient", now - 500)):
        _job(s, jid)
        s.write_status(jid, {"status": "succeeded", "expires_at_unix": expires})
    _job(s, "j_running")  # no status yet: never swept
    stale = s.new_upload_dir()
    os.utime(stale, (now - 7200, now - 7200))
    fresh = s.new_upload_dir()
    rep = s.sweep(now)
    assert (rep.expired_jobs, rep.removed_tombstones, rep.removed_uploads) == (1, 1, 1)
    old = s.job("j_old")
    assert not old.input.exists() and s.read_manifest("j_old") and s.read_status("j_old")  # tombstone kept
    assert s.job("j_new").input.exists() and s.job("j_running").input.exists()
    assert not s.job("j_ancient").root.exists()
    assert not stale.exists() and fresh.exists()
    assert s.sweep(now).expired_jobs == 0  # idempotent
