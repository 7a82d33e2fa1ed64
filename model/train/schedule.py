"""Learning-rate schedule: linear warm-up, then cosine decay to a floor."""

from __future__ import annotations

import math


def warmup_cosine(step: int, total: int, warmup: int, base_lr: float, min_ratio: float = 0.05) -> float:
    """Learning rate at ``step`` (0-based): ``base_lr·(step+1)/warmup`` during warm-up, then a cosine
    from ``base_lr`` down to ``min_ratio·base_lr`` at ``total``."""
    if step < warmup:
        return base_lr * (step + 1) / warmup
    frac = min(1.0, (step - warmup) / max(1, total - warmup))
    return base_lr * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * frac)))
