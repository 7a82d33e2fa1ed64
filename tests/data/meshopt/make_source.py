"""Writes source.glb, the input of the meshopt fixtures (see make.sh): an indexed grid with normals (in every
direction) and UVs, an indexed triangle strip, and a node animated in rotation and translation.

Run from the repository root: ``python tests/data/meshopt/make_source.py``. Deterministic.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from tests.gltf_cases import ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER, AssetWriter, grid_surface, quat  # noqa: E402


def main() -> None:
    w = AssetWriter()
    v, f, uv = grid_surface(10, seam=True)
    v = v + np.stack([np.zeros(len(v)), 0.1 * np.sin(3 * v[:, 0]), np.zeros(len(v))], 1).astype(np.float32)
    # normals in every direction, so the octahedral filter's fold of the lower hemisphere is exercised
    normals = np.random.default_rng(0).normal(size=(len(v), 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    grid = w.primitive(v, f.astype(np.uint16), uvs=uv, material=w.material((0.8, 0.8, 0.8, 1.0)))
    grid["attributes"]["NORMAL"] = w.bin.add_accessor(normals.astype(np.float32), "VEC3", target=ARRAY_BUFFER)
    strip_v = (np.array([[i // 2, i % 2, 0] for i in range(12)], np.float32) * 0.15).astype(np.float32)
    strip = w.primitive(strip_v, None, mode=5)
    strip["indices"] = w.bin.add_accessor(np.arange(12, dtype=np.uint16)[::-1].copy().reshape(-1, 1), "SCALAR",
                                          target=ELEMENT_ARRAY_BUFFER)
    w.node(mesh=w.mesh([grid]))
    spinner = w.node(mesh=w.mesh([strip]), translation=[0.0, 0.0, 0.5])
    t = np.linspace(0, 1, 12, dtype=np.float32).reshape(-1, 1)
    rot = np.array([quat((0.3, 1.0, 0.2), 300 * float(x)) for x in t[:, 0]], np.float32)
    tra = np.stack([0.2 * np.sin(6 * t[:, 0]), np.zeros(12), 0.5 + 0.1 * t[:, 0]], 1).astype(np.float32)
    inp = w.bin.add_accessor(t, "SCALAR", with_bounds=True)
    w.doc["animations"] = [{
        "samplers": [{"input": inp, "output": w.bin.add_accessor(rot, "VEC4")},
                     {"input": inp, "output": w.bin.add_accessor(tra, "VEC3")}],
        "channels": [{"sampler": 0, "target": {"node": spinner, "path": "rotation"}},
                     {"sampler": 1, "target": {"node": spinner, "path": "translation"}}],
    }]
    out = Path(__file__).resolve().parent / "source.glb"
    out.write_bytes(w.glb())
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
