"""Structural check of the glTF JSON fields we read, before any of them is used.

A user's file can put any JSON value anywhere; this turns every wrong type or dangling reference
in the parts of glTF 2.0 we rely on into ``InvalidMesh("malformed" | "bad_reference")`` up front,
so the readers after it can index without guarding every access. (The full JSON schema of glTF
is much larger and the Khronos validator is a node program; we check only what we consume.)
"""

from __future__ import annotations

import math
from typing import Any

from worker.errors import InvalidMesh

INT, NUM, STR, BOOL, DICT = "int", "num", "str", "bool", "dict"

# field -> (kind, referenced top-level array or None)
FIELDS: dict[str, dict[str, tuple[str, str | None]]] = {
    "accessors": {
        "bufferView": (INT, "bufferViews"),
        "byteOffset": (INT, None),
        "componentType": (INT, None),
        "count": (INT, None),
        "type": (STR, None),
        "normalized": (BOOL, None),
        "sparse": (DICT, None),
    },
    "bufferViews": {"buffer": (INT, "buffers"), "byteOffset": (INT, None), "byteLength": (INT, None)},
    "buffers": {"byteLength": (INT, None), "uri": (STR, None)},
    "images": {"uri": (STR, None), "bufferView": (INT, "bufferViews")},
    "meshes": {},
    "nodes": {"mesh": (INT, "meshes"), "skin": (INT, "skins")},
    "scenes": {},
    "skins": {"inverseBindMatrices": (INT, "accessors")},
    "animations": {},
    "materials": {},
    "textures": {},
}
NODE_VECTORS = {"matrix": 16, "translation": 3, "rotation": 4, "scale": 3}


def check_structure(doc: dict[str, Any]) -> None:
    """Raise InvalidMesh when a field we read has the wrong JSON type or refers to nothing."""
    sizes = {}
    for key in FIELDS:
        arr = doc.get(key, [])
        if not isinstance(arr, list) or not all(isinstance(x, dict) for x in arr):
            raise InvalidMesh("malformed", f"'{key}' must be a list of objects")
        sizes[key] = len(arr)
    for key, fields in FIELDS.items():
        for i, item in enumerate(doc.get(key, [])):
            for name, (kind, ref) in fields.items():
                if name in item:
                    _check_value(item[name], kind, f"{key}[{i}].{name}")
                    if ref is not None:
                        _check_ref(item[name], ref, sizes, f"{key}[{i}].{name}")
    if "scene" in doc:
        _check_value(doc["scene"], INT, "scene")
        _check_ref(doc["scene"], "scenes", sizes, "scene")
    for i, scene in enumerate(doc.get("scenes", [])):
        _int_list(scene.get("nodes", []), "nodes", sizes, f"scenes[{i}].nodes")
    for i, node in enumerate(doc.get("nodes", [])):
        _int_list(node.get("children", []), "nodes", sizes, f"nodes[{i}].children")
        for name, n in NODE_VECTORS.items():
            if name in node:
                _num_list(node[name], f"nodes[{i}].{name}", length=n)
        if "weights" in node:
            _num_list(node["weights"], f"nodes[{i}].weights")
    for i, skin in enumerate(doc.get("skins", [])):
        _int_list(skin.get("joints", []), "nodes", sizes, f"skins[{i}].joints")
    for i, mesh in enumerate(doc.get("meshes", [])):
        prims = mesh.get("primitives", [])
        if not isinstance(prims, list) or not all(isinstance(p, dict) for p in prims):
            raise InvalidMesh("malformed", f"meshes[{i}].primitives must be a list of objects")
        if "weights" in mesh:
            _num_list(mesh["weights"], f"meshes[{i}].weights")
        for j, prim in enumerate(prims):
            where = f"meshes[{i}].primitives[{j}]"
            _attr_map(prim.get("attributes", {}), sizes, f"{where}.attributes")
            targets = prim.get("targets", [])
            if not isinstance(targets, list):
                raise InvalidMesh("malformed", f"{where}.targets must be a list")
            for k, tgt in enumerate(targets):
                _attr_map(tgt, sizes, f"{where}.targets[{k}]")
            for name, ref in (("indices", "accessors"), ("mode", None), ("material", "materials")):
                if name in prim:
                    _check_value(prim[name], INT, f"{where}.{name}")
                    if ref:
                        _check_ref(prim[name], ref, sizes, f"{where}.{name}")
    for i, anim in enumerate(doc.get("animations", [])):
        samplers, channels = anim.get("samplers", []), anim.get("channels", [])
        if not isinstance(samplers, list) or not isinstance(channels, list):
            raise InvalidMesh("malformed", f"animations[{i}] samplers/channels must be lists")
        for k, s in enumerate(samplers):
            if not isinstance(s, dict):
                raise InvalidMesh("malformed", f"animations[{i}].samplers[{k}] must be an object")
            for name in ("input", "output"):
                _check_value(s.get(name), INT, f"animations[{i}].samplers[{k}].{name}")
                _check_ref(s[name], "accessors", sizes, f"animations[{i}].samplers[{k}].{name}")
            if "interpolation" in s:
                _check_value(s["interpolation"], STR, f"animations[{i}].samplers[{k}].interpolation")
        for k, ch in enumerate(channels):
            if not isinstance(ch, dict) or not isinstance(ch.get("target"), dict):
                raise InvalidMesh("malformed", f"animations[{i}].channels[{k}] must have a target object")
            _check_value(ch.get("sampler"), INT, f"animations[{i}].channels[{k}].sampler")
            if not 0 <= ch["sampler"] < len(samplers):
                raise InvalidMesh("bad_reference", f"animations[{i}].channels[{k}].sampler refers to nothing")
            if "node" in ch["target"]:
                _check_value(ch["target"]["node"], INT, f"animations[{i}].channels[{k}].target.node")
            _check_value(ch["target"].get("path"), STR, f"animations[{i}].channels[{k}].target.path")


def _check_value(value: Any, kind: str, where: str) -> None:
    ok = {
        INT: isinstance(value, int) and not isinstance(value, bool),
        NUM: isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value),
        STR: isinstance(value, str),
        BOOL: isinstance(value, bool),
        DICT: isinstance(value, dict),
    }[kind]
    if not ok:
        raise InvalidMesh("malformed", f"{where} must be a {'number' if kind == NUM else kind}, got {value!r:.40}")


def _check_ref(value: int, ref: str, sizes: dict[str, int], where: str) -> None:
    if not 0 <= value < sizes.get(ref, 0):
        raise InvalidMesh("bad_reference", f"{where} = {value} refers to a missing entry of '{ref}'")


def _int_list(value: Any, ref: str, sizes: dict[str, int], where: str) -> None:
    if not isinstance(value, list):
        raise InvalidMesh("malformed", f"{where} must be a list")
    for v in value:
        _check_value(v, INT, where)
        _check_ref(v, ref, sizes, where)


def _num_list(value: Any, where: str, length: int | None = None) -> None:
    if not isinstance(value, list) or (length is not None and len(value) != length):
        raise InvalidMesh("malformed", f"{where} must be a list of {length or 'some'} numbers")
    for v in value:
        _check_value(v, NUM, where)


def _attr_map(value: Any, sizes: dict[str, int], where: str) -> None:
    if not isinstance(value, dict):
        raise InvalidMesh("malformed", f"{where} must be an object")
    for name, acc in value.items():
        _check_value(acc, INT, f"{where}.{name}")
        _check_ref(acc, "accessors", sizes, f"{where}.{name}")
