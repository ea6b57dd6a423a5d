"""Rank and linear correlations for the diagnostics (no SciPy needed for two functions)."""

from __future__ import annotations

import numpy as np

__all__ = ["pearson", "spearman"]


def pearson(x: np.ndarray, y: np.ndarray) -> float:
    """NaN where either side is constant (a correlation is undefined there)."""
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


def _average_ranks(v: np.ndarray) -> np.ndarray:
    """Ranks with ties sharing their mean rank: sparse returns and success logits tie often."""
    values, inverse, counts = np.unique(v, return_inverse=True, return_counts=True)
    first = np.concatenate(([0], np.cumsum(counts)[:-1]))
    return (first + (counts - 1) / 2.0)[inverse.reshape(-1)]


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    return pearson(_average_ranks(np.asarray(x)), _average_ranks(np.asarray(y)))
