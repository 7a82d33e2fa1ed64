"""Removing a glTF extension once it has been decoded (worker/draco.py, worker/meshopt.py)."""

from __future__ import annotations

from typing import Any


def drop_from(obj: dict[str, Any], name: str) -> None:
    """Delete ``obj["extensions"][name]``, and ``obj["extensions"]`` when that leaves it empty."""
    exts = obj.get("extensions")
    if isinstance(exts, dict) and name in exts:
        del exts[name]
        if not exts:
            del obj["extensions"]


def drop_from_lists(doc_json: dict[str, Any], name: str) -> None:
    """Take ``name`` out of ``extensionsUsed`` and ``extensionsRequired`` (each list dropped when empty)."""
    for key in ("extensionsUsed", "extensionsRequired"):
        names = [e for e in doc_json.get(key, []) or [] if e != name]
        if names:
            doc_json[key] = names
        else:
            doc_json.pop(key, None)
