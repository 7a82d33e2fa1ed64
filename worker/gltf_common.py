"""What the glTF container reader (worker/gltf.py) shares with its decoders (worker/draco.py,
worker/meshopt.py), which it imports: the accessor type tables, and removing an extension once decoded."""

from __future__ import annotations

from typing import Any

import numpy as np

COMPONENT_DTYPES: dict[int, np.dtype] = {
    5120: np.dtype("<i1"),
    5121: np.dtype("<u1"),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
TYPE_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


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
