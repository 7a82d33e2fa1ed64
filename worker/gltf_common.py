"""What the glTF container reader and writer (worker/gltf.py) share with its decoders (worker/draco.py,
worker/meshopt.py) and the export's pruning (worker/gltf_prune.py), which it imports: the accessor type tables,
accessor bounds, the appearance extensions, and removing an extension once decoded."""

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

#: Extensions of appearance only (textures, materials, lights): the geometry we read does not depend on
#: them and the export keeps them verbatim, ``extensionsRequired`` included, so a file that requires one
#: is accepted and its output requires it too. KHR_texture_basisu is not among them: the service's page
#: (three.js without a KTX2 transcoder) could not show such a result.
APPEARANCE_EXTENSIONS = frozenset({
    "EXT_texture_webp",
    "EXT_texture_avif",
    "KHR_texture_transform",
    "KHR_lights_punctual",
    "KHR_materials_anisotropy",
    "KHR_materials_clearcoat",
    "KHR_materials_dispersion",
    "KHR_materials_emissive_strength",
    "KHR_materials_ior",
    "KHR_materials_iridescence",
    "KHR_materials_sheen",
    "KHR_materials_specular",
    "KHR_materials_transmission",
    "KHR_materials_unlit",
    "KHR_materials_volume",
})


def accessor_bounds(rows: np.ndarray) -> tuple[list[float | int], list[float | int]]:
    """An accessor's ``min`` and ``max`` from its (count, components) values, as JSON numbers of the values'
    own kind (floats for FLOAT data, integers otherwise); zeros for an empty accessor."""
    if rows.shape[0] == 0:
        return [0] * rows.shape[1], [0] * rows.shape[1]
    cast = float if rows.dtype.kind == "f" else int
    return [cast(x) for x in rows.min(axis=0)], [cast(x) for x in rows.max(axis=0)]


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
