"""Evaluation metrics of the paper, shared by training validation and ``rdmesh eval``."""

from __future__ import annotations

import numpy as np


def eucd_per_frame(pred: np.ndarray, gt: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """The paper's EucD, per frame: (T,) mean per-vertex Euclidean distance after normalisation.

    pred, gt: (T, N, 3); rest: (N, 3) the condition mesh. Ground truth and prediction are each
    centred on their own first-frame centroid and both divided by s = max |rest − centroid(rest)|
    (the largest absolute coordinate), so the figure is scale-free (shared/data/dev/README.md).
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    rest = np.asarray(rest, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or rest.shape != gt.shape[1:]:
        raise ValueError(f"shapes differ: pred {pred.shape}, gt {gt.shape}, rest {rest.shape}")
    s = float(np.abs(rest - rest.mean(axis=0)).max())
    s = s if s > 0 else 1.0
    p = (pred - pred[0].mean(axis=0)) / s
    g = (gt - gt[0].mean(axis=0)) / s
    return np.linalg.norm(p - g, axis=-1).mean(axis=-1)


def eucd(pred: np.ndarray, gt: np.ndarray, rest: np.ndarray) -> float:
    """Mean EucD over frames."""
    return float(eucd_per_frame(pred, gt, rest).mean())


def silhouette_iou(a: np.ndarray, b: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Per-frame IoU of two mask stacks (T, H, W) binarised at ``threshold``; empty/empty counts as 1."""
    a = np.asarray(a) > threshold
    b = np.asarray(b) > threshold
    inter = (a & b).sum(axis=(-2, -1))
    union = (a | b).sum(axis=(-2, -1))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)
