"""Where a spectral peak lies between the bins of a discrete spectrum: one
reading for the chatter frequency of a cut (``cut.peak_frequency``) and the
resonance of an impact (``impact.peak_frequency``)."""
from __future__ import annotations

import numpy as np


def bin_offset(m_left, m_peak, m_right):
    """Where a peak lies between the bins, in bins from the largest one (-0.5 ..
    0.5): the vertex of the parabola through the log magnitudes of that bin and
    its two neighbours (a resonance's peak is that parabola to second order);
    0 where they do not curve down (a zero magnitude, a flat top)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        lm = np.log(m_left)
        l0 = np.log(m_peak)
        lq = np.log(m_right)
        den = lm - 2.0 * l0 + lq
        delta = np.where(np.isfinite(den) & (den < 0), 0.5 * (lm - lq) / den, 0.0)
    return np.clip(np.nan_to_num(delta), -0.5, 0.5)
