"""Resumable training state: one ``torch.save`` file per run stage, written atomically.

The state is plain data (state dicts, ints, floats, strings, lists, RNG byte tensors), so it loads
with ``weights_only=True``. A JSONL logger and the elapsed-time bookkeeping live here too.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import torch


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically (a temporary file renamed over it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a state written by :func:`save_checkpoint` (``weights_only=True``)."""
    return torch.load(str(path), map_location="cpu", weights_only=True)


class JSONLLogger:
    """Appends one JSON object per line; every record gets ``time`` (UTC seconds) and ``kind``."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def log(self, kind: str, **fields: Any) -> None:
        rec = {"time": round(time.time(), 3), "kind": kind, **fields}
        with self.path.open("a") as f:
            f.write(json.dumps(rec, default=float) + "\n")


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """All records of a JSONL log (an empty list when absent)."""
    p = Path(path)
    if not p.is_file():
        return []
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def last_val_step(log: JSONLLogger) -> int | None:
    """The step of the last ``val`` record of a log (None when there is none)."""
    recs = [r for r in read_jsonl(log.path) if r.get("kind") == "val"]
    return recs[-1]["step"] if recs else None
