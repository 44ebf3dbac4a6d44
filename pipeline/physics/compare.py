"""SLOP vs time domain, cut by cut (pure functions on arrays).

Categories of a cut (the ``agreement`` codes):

    0  both stable
    1  both unstable
    2  SLOP-only unstable   (SLOP conservative)
    3  time-domain-only unstable   (missed chatter)
"""
from __future__ import annotations

import numpy as np

BOTH_STABLE, BOTH_UNSTABLE, SLOP_ONLY, TIMEDOMAIN_ONLY = 0, 1, 2, 3
MEANINGS = ("both_stable", "both_unstable", "slop_only_unstable", "timedomain_only_unstable")


def agreement(slop_stable: np.ndarray, td_stable: np.ndarray) -> np.ndarray:
    """Category code per cut (int8), from two boolean maps of the same grid."""
    s = np.asarray(slop_stable, dtype=bool)
    t = np.asarray(td_stable, dtype=bool)
    out = np.full(s.shape, BOTH_STABLE, dtype=np.int8)
    out[~s & ~t] = BOTH_UNSTABLE
    out[~s & t] = SLOP_ONLY
    out[s & ~t] = TIMEDOMAIN_ONLY
    return out


def fractions(codes: np.ndarray) -> dict[str, float]:
    """Share of the cuts in each category."""
    codes = np.asarray(codes)
    return {name: float(np.mean(codes == i)) for i, name in enumerate(MEANINGS)}
