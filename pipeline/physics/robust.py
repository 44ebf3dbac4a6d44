"""Robust stability: where a locally stable cut can still be thrown onto a
chatter orbit (the unsafe zone), how large a disturbance it takes, and which
cuts to recommend. Pure functions on arrays, SI units.

Zones of a cut (the ``zone`` codes)::

    0  robustly stable: locally stable, and no disturbance of the family ends in chatter
    1  unsafe: locally stable (a small disturbance of the static equilibrium dies out),
       but some disturbance of the family ends on sustained chatter
    2  unstable: the static equilibrium itself is unstable (SLOP's verdict)

The disturbance family (docs/model.md, "Robust stability"):

- the paper's step entry: at rest and undeflected, full chip at t = 0; its
  size is the tool's distance from the static equilibrium, |x_P0|;
- seeded chatter: the static equilibrium, with the surface left by the
  previous revolution waved, ``r(t) = -x_P0 + a sin(2 pi f t)`` for
  ``-T <= t < 0``, at the chatter frequency f of the critical lobe of the
  cut's own linearization, with amplitude ``0 < a <= a_max``.

Sustained chatter from a large start: the response does not return to the
equilibrium. With A the half peak-to-peak of x_P over a window (A_0 over the
first revolution, A_end over the last ``window`` revolutions, A_prev over the
``window`` before), the start ends in chatter when

    A_end >= rho A_0      and      A_end >= (1 - delta) A_prev

It has not decayed to a small fraction of its start, and it is no longer
decaying appreciably: it grows, or it has settled on an orbit (a start larger
than the orbit decays *onto* it, which the sweep's growth criterion would call
stable). A cut returning to the equilibrium decays geometrically, so one that
decays by less than ``delta`` per window and is still above ``rho A_0`` after
the whole run is counted as chatter: that misjudges only cuts whose damping is
within about ``delta / window`` per revolution of zero, i.e. cuts at a zone
boundary (the convergence study in README measures it).
"""
from __future__ import annotations

import numpy as np

ROBUST, UNSAFE, UNSTABLE = 0, 1, 2
MEANINGS = ("robustly_stable", "unsafe", "unstable")


def sustained(a_first, a_prev, a_end, *, rho: float = 0.1, delta: float = 0.05):
    """Chatter (True) or return to the equilibrium (False) of large starts."""
    a_first, a_prev, a_end = (np.asarray(x, dtype=float) for x in (a_first, a_prev, a_end))
    bad = ~np.isfinite(a_end)  # a run that diverged did not return
    with np.errstate(invalid="ignore"):
        return bad | ((a_end >= rho * a_first) & (a_end >= (1.0 - delta) * a_prev))


def waviness(x_p0, amplitude, frequency, period, dt: float, n_hist: int) -> np.ndarray:
    """Surface history r at the samples t_k = (k - n_hist) dt, k = 0..n_hist-1
    (the samples before t = 0), per cut: ``-x_P0 + a sin(2 pi f t)`` within the
    previous revolution (-T <= t < 0), ``-x_P0`` before it. Shapes: ``x_p0``,
    ``amplitude``, ``frequency``, ``period`` (T, s) (n,) or scalars -> (n, n_hist)."""
    t = ((np.arange(n_hist) - n_hist) * dt)[None, :]
    x_p0, a, f, period = (np.atleast_1d(np.asarray(v, dtype=float))[:, None]
                          for v in (x_p0, amplitude, frequency, period))
    wave = np.where(t >= -period, a * np.sin(2 * np.pi * f * t), 0.0)
    return -x_p0 + wave


def zones(local_stable, coexists) -> np.ndarray:
    local_stable = np.asarray(local_stable, dtype=bool)
    out = np.full(local_stable.shape, UNSTABLE, dtype=np.int8)
    out[local_stable & ~np.asarray(coexists, dtype=bool)] = ROBUST
    out[local_stable & np.asarray(coexists, dtype=bool)] = UNSAFE
    return out


def bisect_levels(lo, hi, rel: float) -> int:
    """Bisection steps (in log space) that bring [lo, hi] to hi/lo <= 1 + rel."""
    ratio = np.log(np.asarray(hi, float) / np.asarray(lo, float))
    return int(np.max(np.ceil(np.log2(np.maximum(ratio / np.log1p(rel), 1.0)))))


def removal_rate(chip_width_m, feed_m: float, cutting_speed_m_s) -> np.ndarray:
    """Material removal rate b h v_c (m^3/s)."""
    return np.asarray(chip_width_m, float) * feed_m * np.asarray(cutting_speed_m_s, float)


def safe_with_margins(ok, chip_width, spindle_speed, width_margin: float, speed_margin: float) -> np.ndarray:
    """Cuts (chip_width, spindle_speed) that stay ``ok`` if the chip width grows
    by ``width_margin`` (relative) and the speed drifts by +-``speed_margin``
    (relative): every grid cut in that box must be ok (cuts beyond the grid are
    not known to be ok)."""
    ok = np.asarray(ok, dtype=bool)
    b = np.asarray(chip_width, float)
    n = np.asarray(spindle_speed, float)
    out = np.zeros_like(ok)
    # per row: the widths up to b (1 + margin); per column: the speeds within +-margin
    w_hi = np.searchsorted(b, b * (1 + width_margin) * (1 + 1e-12), side="right")
    n_lo = np.searchsorted(n, n * (1 - speed_margin) * (1 - 1e-12), side="left")
    n_hi = np.searchsorted(n, n * (1 + speed_margin) * (1 + 1e-12), side="right")
    inside = (b * (1 + width_margin) <= b[-1] * (1 + 1e-12))[:, None] & \
             ((n * (1 - speed_margin) >= n[0] * (1 - 1e-12)) & (n * (1 + speed_margin) <= n[-1] * (1 + 1e-12)))[None, :]
    # a 2-D prefix sum of the not-ok cells answers "all ok in the box" in O(1) per cut
    bad = np.pad(np.cumsum(np.cumsum(~ok, axis=0), axis=1), ((1, 0), (1, 0)))
    for i in range(b.size):
        r0, r1 = i, w_hi[i]
        c0, c1 = n_lo, n_hi
        count = bad[r1, c1] - bad[r0, c1] - bad[r1, c0] + bad[r0, c0]
        out[i] = (count == 0) & ok[i]
    return out & inside


def pockets(ok_speeds) -> list[slice]:
    """Runs of consecutive speeds where ``ok_speeds`` holds (the stable pockets)."""
    ok = np.asarray(ok_speeds, dtype=bool)
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(int), 0]))
    return [slice(a, b) for a, b in zip(edges[::2], edges[1::2])]


def recommend(ok, chip_width_m, spindle_speed_rpm, rate) -> list[dict]:
    """The most productive cut of ``ok`` (by ``rate`` (chip_width, speed)) and the
    best of each pocket of speeds holding an ok cut: dicts with the indices,
    sorted by rate."""
    ok = np.asarray(ok, dtype=bool)
    rate = np.where(ok, np.asarray(rate, float), -np.inf)
    out = []
    for pocket in pockets(ok.any(axis=0)):
        sub = rate[:, pocket]
        i, j = np.unravel_index(np.argmax(sub), sub.shape)
        out.append({"chip_width_index": int(i), "spindle_speed_index": int(pocket.start + j),
                    "rate": float(sub[i, j]), "pocket": (int(pocket.start), int(pocket.stop - 1))})
    return sorted(out, key=lambda d: -d["rate"])
