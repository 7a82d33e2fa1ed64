"""Where jobs keep their files: ``<root>/jobs/<id>/{input,work,output}`` plus two small JSON records.

Layout (DESIGN.md §6)::

    <root>/jobs/<id>/job.json          the job's manifest, written once by the API before it is queued
    <root>/jobs/<id>/input/            mesh.glb|mesh.gltf and video.mp4|.mkv|.gif|.png|.jpg|.webp|.avif (sniffed names)
    <root>/jobs/<id>/{work}/<attempt>/ what one attempt writes while it runs (never served)
    <root>/jobs/<id>/output/           animation.glb, posed.glb (images), preview.mp4, report.json, moved in by rename
    <root>/jobs/<id>/status.json       the terminal state, written by the worker (a durable copy of Redis)
    <root>/uploads/<token>/            uploads being received, renamed to ``jobs/<id>/input`` when accepted

Every file a reader may see is written to a temporary name and renamed over the final one
(``os.replace`` is atomic on one filesystem), so a half-written result is never served and a retry
of the same job writes the same paths. The root can be a shared volume for several machines.

:class:`LocalStorage` is the only backend; :class:`Storage` is the small interface the API and the
worker use, so an object store could stand behind it later. Nothing here imports torch.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

#: Job ids: RQ's own charset, bounded, and never a path component like ``..``.
JOB_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
#: Output files a job publishes, by the name used in URLs (``posed.glb``: image inputs only).
OUTPUT_FILES = ("animation.glb", "posed.glb", "preview.mp4", "report.json")
#: What a job with a video input publishes (with its preview).
VIDEO_OUTPUTS = ("animation.glb", "preview.mp4", "report.json")
MEDIA_TYPES = {
    "animation.glb": "model/gltf-binary",
    "posed.glb": "model/gltf-binary",
    "preview.mp4": "video/mp4",
    "report.json": "application/json",
}
#: Uploads older than this are debris of a crashed request and are removed by the sweeper.
STALE_UPLOAD_S = 3600.0


def valid_job_id(job_id: str) -> bool:
    """True when ``job_id`` is safe as a Redis key part and a directory name."""
    return bool(JOB_ID_RE.match(job_id))


def write_json_atomic(path: Path, doc: dict[str, Any]) -> None:
    """Write ``doc`` as JSON to ``path`` through a temporary file and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=2, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_json(path: Path) -> dict[str, Any] | None:
    """The JSON object at ``path``, or None when it is missing or unreadable."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (FileNotFoundError, NotADirectoryError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return doc if isinstance(doc, dict) else None


@dataclass(frozen=True)
class JobFiles:
    """Paths of one job."""

    root: Path

    @property
    def manifest(self) -> Path:
        return self.root / "job.json"

    @property
    def status(self) -> Path:
        return self.root / "status.json"

    @property
    def input(self) -> Path:
        return self.root / "input"

    @property
    def output(self) -> Path:
        return self.root / "output"

    @property
    def work(self) -> Path:
        return self.root / "work"

    def input_file(self, kind: str) -> Path | None:
        """The stored upload of ``kind`` ("mesh" or "video"), whatever extension it was given."""
        for p in sorted(self.input.glob(f"{kind}.*")):
            return p
        return None

    def output_file(self, name: str) -> Path:
        if name not in OUTPUT_FILES:
            raise ValueError(f"unknown output {name!r}")
        return self.output / name


class Storage(Protocol):
    """What the API and the worker need from storage."""

    def job(self, job_id: str) -> JobFiles: ...
    def new_upload_dir(self) -> Path: ...
    def accept_upload(self, upload_dir: Path, job_id: str, manifest: dict[str, Any]) -> JobFiles: ...
    def discard_upload(self, upload_dir: Path) -> None: ...
    def read_manifest(self, job_id: str) -> dict[str, Any] | None: ...
    def read_status(self, job_id: str) -> dict[str, Any] | None: ...
    def write_status(self, job_id: str, status: dict[str, Any]) -> None: ...
    def fresh_work_dir(self, job_id: str, attempt: str) -> Path: ...
    def publish_outputs(self, job_id: str, work_dir: Path) -> list[str]: ...
    def sweep(self, now: float | None = None) -> SweepReport: ...


@dataclass
class SweepReport:
    """What one sweep removed."""

    expired_jobs: int = 0
    removed_tombstones: int = 0
    removed_uploads: int = 0
    bytes_freed: int = 0


class LocalStorage:
    """Job files in a local (or shared, mounted) directory."""

    def __init__(self, root: str | Path, *, tombstone_s: float = 7 * 86400.0) -> None:
        self.root = Path(root)
        self.tombstone_s = tombstone_s
        (self.root / "jobs").mkdir(parents=True, exist_ok=True)
        (self.root / "uploads").mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ paths
    def job(self, job_id: str) -> JobFiles:
        if not valid_job_id(job_id):
            raise ValueError(f"invalid job id {job_id!r}")
        return JobFiles(self.root / "jobs" / job_id)

    def writable(self) -> bool:
        """True when a file can be created under the root (readiness)."""
        probe = self.root / "uploads" / f".probe-{uuid.uuid4().hex}"
        try:
            probe.write_bytes(b"")
            probe.unlink()
        except OSError:
            return False
        return True

    # ------------------------------------------------------------------ uploads (API side)
    def new_upload_dir(self) -> Path:
        d = self.root / "uploads" / uuid.uuid4().hex
        d.mkdir(parents=True)
        return d

    def accept_upload(self, upload_dir: Path, job_id: str, manifest: dict[str, Any]) -> JobFiles:
        """Move a received upload to the job's ``input/`` and write its manifest (before it is queued)."""
        files = self.job(job_id)
        files.root.mkdir(parents=True, exist_ok=False)
        os.replace(upload_dir, files.input)
        write_json_atomic(files.manifest, manifest)
        return files

    def discard_upload(self, upload_dir: Path) -> None:
        shutil.rmtree(upload_dir, ignore_errors=True)

    def discard_job(self, job_id: str) -> None:
        """Remove a job directory that was never queued (enqueue failed)."""
        shutil.rmtree(self.job(job_id).root, ignore_errors=True)

    # ------------------------------------------------------------------ records
    def read_manifest(self, job_id: str) -> dict[str, Any] | None:
        return read_json(self.job(job_id).manifest)

    def read_status(self, job_id: str) -> dict[str, Any] | None:
        return read_json(self.job(job_id).status)

    def write_status(self, job_id: str, status: dict[str, Any]) -> None:
        write_json_atomic(self.job(job_id).status, status)

    # ------------------------------------------------------------------ results (worker side)
    def fresh_work_dir(self, job_id: str, attempt: str) -> Path:
        """An empty directory for one attempt; debris of earlier (killed) attempts is removed first."""
        files = self.job(job_id)
        shutil.rmtree(files.work, ignore_errors=True)
        d = files.work / attempt
        d.mkdir(parents=True)
        return d

    def publish_outputs(self, job_id: str, work_dir: Path) -> list[str]:
        """Rename the finished files of ``work_dir`` into ``output/`` (each atomically); return their names.

        ``report.json`` goes last, so a reader that sees the report sees every other result too.
        """
        files = self.job(job_id)
        files.output.mkdir(parents=True, exist_ok=True)
        published = []
        for name in OUTPUT_FILES:
            src = work_dir / name
            if src.is_file():
                with open(src, "rb") as f:
                    os.fsync(f.fileno())
                os.replace(src, files.output / name)
                published.append(name)
        shutil.rmtree(files.work, ignore_errors=True)
        return published

    # ------------------------------------------------------------------ retention
    def iter_job_ids(self) -> Iterator[str]:
        for p in (self.root / "jobs").iterdir():
            if p.is_dir() and valid_job_id(p.name):
                yield p.name

    def sweep(self, now: float | None = None) -> SweepReport:
        """Remove the files of jobs past ``expires_at``; keep their small records as tombstones for a while.

        A job expires ``retention`` after it completed (``status.json``'s ``expires_at``). Its inputs,
        outputs and work files are deleted; ``job.json``/``status.json`` stay ``tombstone_s`` longer so
        the API can answer 410 rather than 404. Uploads abandoned mid-request are removed after an hour.
        """
        now = time.time() if now is None else now
        rep = SweepReport()
        for job_id in list(self.iter_job_ids()):
            status = self.read_status(job_id)
            if not status or status.get("expires_at_unix") is None:
                continue
            expires = float(status["expires_at_unix"])
            files = self.job(job_id)
            if now >= expires + self.tombstone_s:
                rep.bytes_freed += _tree_size(files.root)
                shutil.rmtree(files.root, ignore_errors=True)
                rep.removed_tombstones += 1
            elif now >= expires and (files.input.exists() or files.output.exists() or files.work.exists()):
                for d in (files.input, files.output, files.work):
                    rep.bytes_freed += _tree_size(d)
                    shutil.rmtree(d, ignore_errors=True)
                rep.expired_jobs += 1
        for d in (self.root / "uploads").iterdir():
            try:
                age = now - d.stat().st_mtime
            except FileNotFoundError:
                continue
            if d.is_dir() and age > STALE_UPLOAD_S:
                rep.bytes_freed += _tree_size(d)
                shutil.rmtree(d, ignore_errors=True)
                rep.removed_uploads += 1
        return rep


def _tree_size(path: Path) -> int:
    total = 0
    for dirpath, _, names in os.walk(path):
        for n in names:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(dirpath, n)).st_size
    return total
