"""Mahalanobis gating (pure functions).

A measurement with innovation ``y`` and innovation covariance ``S`` is
accepted when its normalised innovation squared ``NIS = y^T S^-1 y`` is below
the chi-square quantile for its dimension at the configured probability.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@lru_cache(maxsize=64)
def chi2_threshold(dof: float, probability: float) -> float:
    """Chi-square quantile: P(NIS < threshold) = probability for ``dof`` degrees of freedom
    (a whole number for a NIS; a fractional one for a Satterthwaite approximation)."""
    if not dof > 0.0:
        raise ValueError(f"dof must be > 0, got {dof}")
    if not 0.0 < probability < 1.0:
        raise ValueError(f"0 < probability < 1, got {probability}")
    # scipy.stats.chi2.ppf is 2 gammaincinv(dof / 2, p) (its _ppf, times scale 1 plus loc
    # 0): the same number from scipy.special alone, without importing scipy.stats (0.5 s of
    # the daemon's start-up); imported when first needed
    from scipy.special import gammaincinv

    return float(2 * gammaincinv(dof / 2, probability))


def nis(y: np.ndarray, S: np.ndarray) -> float:
    """Normalised innovation squared y^T S^-1 y (inf if S is singular)."""
    try:
        return float(y @ np.linalg.solve(S, y))
    except np.linalg.LinAlgError:
        return float("inf")


@dataclass(frozen=True, slots=True)
class GateResult:
    accepted: bool
    nis: float
    threshold: float
    reason: str


def gate(y: np.ndarray, S: np.ndarray, probability: float) -> GateResult:
    """Gate one innovation; the reason says why in words an operator can act on."""
    d2 = nis(y, S)
    thr = chi2_threshold(len(y), probability)
    if not np.isfinite(d2):
        return GateResult(False, d2, thr, "innovation covariance singular")
    if d2 > thr:
        return GateResult(False, d2, thr, f"NIS {d2:.1f} > gate {thr:.1f}")
    return GateResult(True, d2, thr, "fused")
