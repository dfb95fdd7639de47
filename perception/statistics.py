"""Statistics over evaluation results: bootstrap intervals and the visible-fraction bins.

Kept apart from `perception.metrics` (one function per metric of one estimate): these work on
sets of results, the protocol's bins and intervals (docs/architecture.md).
"""

from __future__ import annotations

import numpy as np

from geometry import check_int, check_number
from perception.exceptions import InvalidInputError

__all__ = [
    "MIN_INTERVAL_CLUSTERS",
    "VISIBILITY_BINS",
    "bootstrap_interval",
    "interval_or_none",
    "visibility_bin",
]


def bootstrap_interval(
    values: np.ndarray,
    groups: np.ndarray | None = None,
    *,
    level: float = 0.95,
    reps: int = 2000,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile-bootstrap interval (lo, hi) of the mean of values [N] (0/1 successes, or
    per-query differences between two estimators for a paired comparison).

    groups [N]: a cluster label per value (the object, the episode). Whole clusters are
    resampled with replacement, because the queries of one object or one scene are not
    independent; None treats every value as its own cluster. Seeded: the same call gives
    the same interval.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if len(v) == 0:
        raise InvalidInputError("bootstrap_interval needs at least one value")
    if not np.isfinite(v).all():
        raise InvalidInputError("values hold NaN or inf: score failures as 0, not inf")
    check_number(level, "level", 0, 1, low_open=True, high_open=True, error=InvalidInputError)
    check_int(reps, "reps", 1, error=InvalidInputError)
    g = np.arange(len(v)) if groups is None else np.asarray(groups).reshape(-1)
    if len(g) != len(v):
        raise InvalidInputError(f"groups has {len(g)} labels for {len(v)} values")
    _, label = np.unique(g, return_inverse=True)
    sums = np.bincount(label, weights=v)
    counts = np.bincount(label).astype(np.float64)
    pick = np.random.default_rng(seed).integers(0, len(sums), size=(reps, len(sums)))
    means = sums[pick].sum(axis=1) / counts[pick].sum(axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(means, [tail, 100.0 - tail])
    return float(lo), float(hi)


# The fewest clusters (episodes) a bootstrap interval is given for: with fewer, resampling
# them gives an interval that says nothing (one episode: [d, d] whatever d is).
MIN_INTERVAL_CLUSTERS = 10


def interval_or_none(
    values: np.ndarray, groups: np.ndarray | None = None, **kwargs: object
) -> tuple[float, float] | None:
    """`bootstrap_interval(values, groups, **kwargs)`, or None where there are fewer than
    MIN_INTERVAL_CLUSTERS clusters (distinct groups; values without groups: values): too few
    for an interval, which a report says instead of printing one."""
    n = len(np.unique(np.asarray(groups).reshape(-1))) if groups is not None else np.size(values)
    if n < MIN_INTERVAL_CLUSTERS:
        return None
    return bootstrap_interval(values, groups, **kwargs)


# Visible-fraction bins of the evaluation protocol (docs/architecture.md): [lo, hi), the last
# one closed.
VISIBILITY_BINS: tuple[tuple[str, float, float], ...] = (
    ("0.0-0.3", 0.0, 0.3),
    ("0.3-0.5", 0.3, 0.5),
    ("0.5-0.7", 0.5, 0.7),
    ("0.7-0.9", 0.7, 0.9),
    ("0.9-1.0", 0.9, 1.0),
)


def visibility_bin(fraction: float | None) -> str | None:
    """Name of the visibility bin of `fraction` in [0, 1] ([lo, hi), the last closed); None
    for None (an episode without a target). Other values raise InvalidInputError."""
    if fraction is None:
        return None
    if not 0.0 <= fraction <= 1.0:  # also refuses NaN
        raise InvalidInputError(f"visible fraction must be in [0, 1], got {fraction}")
    for name, lo, hi in VISIBILITY_BINS:
        if lo <= fraction < hi or (hi == VISIBILITY_BINS[-1][2] and fraction == hi):
            return name
    return None
