"""SLOP synthesis (docs/model.md section 6, paper section 6): the stability map of a feed from
the surface b_lim(load, spindle_speed) of per-load linearizations.

A cut (n, b) at feed h loads the structure with F_x(b, h); it is SLOP-stable
when b < b_lim(F_x(b, h), n) on every stable static branch at that load.
"""
from __future__ import annotations

import numpy as np


def surface_at_loads(b_lim, chatter_frequency, loads, at):
    """The surface b_lim(branch, load, speed) evaluated at the loads ``at``.

    Between two cached loads ``1/b_lim`` is interpolated linearly (it is linear
    in Re G, and 0 where no lobe reaches); a branch that exists at only one of
    the two neighbouring loads takes that load's value. The chatter frequency
    is taken from the nearer cached load. Returns arrays (branch, len(at), speed)
    with NaN where a branch has no solution.
    """
    b_lim = np.asarray(b_lim, dtype=float)
    loads = np.asarray(loads, dtype=float)
    at = np.asarray(at, dtype=float)
    if at.min() < loads[0] - 1e-9 or at.max() > loads[-1] + 1e-9:
        raise ValueError(f"loads {at.min():.4g}..{at.max():.4g} N are outside the cached "
                         f"range {loads[0]:.4g}..{loads[-1]:.4g} N")
    hi = np.clip(np.searchsorted(loads, at, side="left"), 1, loads.size - 1) if loads.size > 1 else np.zeros(at.size, int)
    lo = np.maximum(hi - 1, 0)
    span = loads[hi] - loads[lo]
    t = np.where(span > 0, (at - loads[lo]) / np.where(span > 0, span, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)[None, :, None]
    with np.errstate(divide="ignore"):
        inv = 1.0 / b_lim  # inf b_lim -> 0, NaN stays NaN
    inv_lo, inv_hi = inv[:, lo], inv[:, hi]
    inv_at = np.where(np.isnan(inv_lo), inv_hi, np.where(np.isnan(inv_hi), inv_lo, inv_lo + t * (inv_hi - inv_lo)))
    with np.errstate(divide="ignore"):
        b_at = 1.0 / inv_at
    nearest = np.where(t[0, :, 0] <= 0.5, lo, hi)
    freq = np.asarray(chatter_frequency, dtype=float)
    f_near, f_other = freq[:, nearest], freq[:, np.where(nearest == lo, hi, lo)]
    f_at = np.where(np.isnan(f_near), f_other, f_near)
    return b_at, f_at


def stability_map(chip_width, b_lim_at, chatter_frequency_at):
    """SLOP stable/unstable map over (chip_width, speed).

    ``chip_width`` (W,) mm; ``b_lim_at`` (branch, W, S) mm: the surface at
    each chip width's own load. A cut is stable when it is below b_lim on every
    branch present there. Returns ``stable`` (W, S) bool, the chatter frequency
    (W, S) Hz of the most critical branch where unstable (NaN where stable) and
    ``b_crit`` (S,) mm, the smallest unstable chip width per speed (NaN where
    every chip width of the grid is stable; islands above it stay in the map).
    """
    b = np.asarray(chip_width, dtype=float)[None, :, None]
    b_lim_at = np.asarray(b_lim_at, dtype=float)
    below = np.where(np.isnan(b_lim_at), True, b < b_lim_at)
    stable = np.all(below, axis=0)
    crit = np.nanargmin(np.where(np.isnan(b_lim_at), np.inf, b_lim_at), axis=0)
    freq = np.take_along_axis(np.asarray(chatter_frequency_at, dtype=float), crit[None], 0)[0]
    freq = np.where(stable, np.nan, freq)
    return stable, freq, smallest_unstable(chip_width, stable)


def smallest_unstable(chip_width, stable) -> np.ndarray:
    """Boundary of a stability map (chip_width, speed): the smallest unstable chip
    width per speed, NaN where every chip width is stable."""
    stable = np.asarray(stable, dtype=bool)
    first = np.argmax(~stable, axis=0)
    return np.where((~stable).any(axis=0), np.asarray(chip_width, dtype=float)[first], np.nan)
