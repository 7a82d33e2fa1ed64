"""Contact sheets and statistics of a generated dataset (``rdmesh data preview``).

One PNG per family (and one for the real assets): each row is one clip, its condition mesh and
frames 1 and T rendered flat-shaded, then eight frames of its framed silhouette video. ``stats.json``
gives vertex counts, motion and jump magnitudes (with histograms), and the family, kind, motion and
condition mix.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from model.data.dataset import ShardDataset
from model.data.render import shaded_render

__all__ = ["contact_sheets", "dataset_stats", "preview"]


def _percentiles(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0:
        return {}
    q = np.percentile(a, [0, 10, 50, 90, 100])
    return {"mean": round(float(a.mean()), 5), "min": round(float(q[0]), 5), "p10": round(float(q[1]), 5),
            "median": round(float(q[2]), 5), "p90": round(float(q[3]), 5), "max": round(float(q[4]), 5)}


def dataset_stats(metas: list[dict[str, Any]]) -> dict[str, Any]:
    """Summary numbers of a list of per-sample metadata."""
    by_cond: dict[str, list[float]] = {}
    for m in metas:
        by_cond.setdefault(m["condition"], []).append(m["jump_mean"])
    jumps = [m["jump_mean"] for m in metas]
    hist, edges = np.histogram(jumps, bins=10, range=(0.0, max(max(jumps, default=1.0), 1e-6)))
    return {
        "samples": len(metas),
        "family_mix": dict(sorted(Counter(m["family"] for m in metas).items())),
        "kind_mix": dict(sorted(Counter(f"{m['family']}/{m['kind']}" for m in metas).items())),
        "motion_mix": dict(sorted(Counter(m["motion"].split(":")[0] if m["family"] != "real" else "real clip"
                                          for m in metas).items())),
        "condition_mix": dict(sorted(Counter(m["condition"] for m in metas).items())),
        "vertices": _percentiles([m["n_vertices"] for m in metas]),
        "faces_per_vertex": _percentiles([m["n_faces"] / m["n_vertices"] for m in metas]),
        "motion_max": _percentiles([m["motion_max"] for m in metas]),
        "motion_mean": _percentiles([m["motion_mean"] for m in metas]),
        "jump_mean": _percentiles(jumps),
        "jump_mean_by_condition": {k: _percentiles(v) for k, v in sorted(by_cond.items())},
        "jump_mean_histogram": {"edges": [round(float(e), 4) for e in edges], "counts": hist.tolist()},
        "yaw_deg": _percentiles([m["yaw_deg"] for m in metas]),
        "real_reposed_share": (float(np.mean([m.get("reposed", False) for m in metas if m["family"] == "real"]))
                               if any(m["family"] == "real" for m in metas) else None),
    }


def _tile(img: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(img).resize((size, size), Image.BILINEAR))


def contact_sheets(ds: ShardDataset, indices: dict[str, list[int]], out_dir: Path, tile: int = 96,
                   frames: int = 8) -> list[Path]:
    """One PNG per group: rows of [cond, frame 1, frame T | `frames` silhouettes]."""
    from PIL import Image, ImageDraw

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for group, idx in sorted(indices.items()):
        rows = []
        for i in idx:
            item = ds[i]
            seq, cond, faces = item["seq"].numpy(), item["cond"].numpy(), item["faces"].numpy()
            sil = item["silhouettes"].numpy()
            both = np.concatenate([seq, cond[None]], axis=0)
            meshes = [shaded_render(v, faces, tile, yaw_deg=30.0, frame_of=both) for v in (cond, seq[0], seq[-1])]
            picks = np.linspace(0, sil.shape[0] - 1, frames).round().astype(int)
            masks = [_tile((255 - 255 * sil[k]).astype(np.uint8), tile) for k in picks]
            gap = np.full((tile, 6), 255, np.uint8)
            row = np.concatenate(meshes + [gap] + masks, axis=1)
            label = np.full((14, row.shape[1]), 255, np.uint8)
            img = Image.fromarray(label)
            m = item["meta"]
            text = (f"{m['kind']} | {m['motion'][:38]} | cond={m['condition']} | N={m['n_vertices']} "
                    f"| jump={m['jump_mean']:.3f} motion={m['motion_max']:.2f} yaw={m['yaw_deg']:+.0f}")
            ImageDraw.Draw(img).text((2, 1), text, fill=0)
            rows.append(np.concatenate([np.asarray(img), row], axis=0))
        if not rows:
            continue
        sheet = np.concatenate(rows, axis=0)
        header = np.full((16, sheet.shape[1]), 255, np.uint8)
        himg = Image.fromarray(header)
        ImageDraw.Draw(himg).text((2, 2), f"{group}: condition mesh, frame 1, frame T | framed silhouettes", fill=0)
        path = out_dir / f"sheet_{group}.png"
        Image.fromarray(np.concatenate([np.asarray(himg), sheet], axis=0)).save(path, optimize=True)
        written.append(path)
    return written


def preview(root: Path, out_dir: Path, per_group: int = 8, seed: int = 0) -> dict[str, Any]:
    """Contact sheets (``per_group`` clips of every family and of the real assets) and ``stats.json``."""
    ds = ShardDataset(root)
    metas = [ds.headers[s]["samples"][i] for s, i in ds.index]
    rng = np.random.default_rng(seed)
    groups: dict[str, list[int]] = {}
    for k, m in enumerate(metas):
        groups.setdefault(m["family"], []).append(k)
    picked = {g: sorted(rng.choice(v, size=min(per_group, len(v)), replace=False).tolist()) for g, v in groups.items()}
    out_dir = Path(out_dir)
    sheets = contact_sheets(ds, picked, out_dir)
    stats = dataset_stats(metas)
    stats["sheets"] = [p.name for p in sheets]
    (out_dir / "stats.json").write_text(json.dumps(stats, indent=1))
    return stats
