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
  ``-T <= t < 0``, with amplitude ``0 < a <= a_max``, at each of the seed
  frequencies of the cut's own linearization: the chatter frequency of the
  critical lobe, and of every other chatter band's own lobe at the cut's
  speed (``band_seeds``: each mode's lobe on the paper's slide, 76 and
  203 Hz). A seed at another mode's frequency can end on the critical mode's
  orbit where the critical lobe's own seed returns (the tool leaves the cut
  and the orbit is reached from another side); the critical waviness is the
  smallest over the frequencies.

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

Undecided verdicts: a start of few revolutions (15 at 0.16 mm/rev) cannot
tell a slow growth from a slow decay. Both criteria name the cuts whose
ratio A_end / A_prev lies within a band of their threshold
(``undecided_growth``, ``undecided_sustained``); those are run again, longer.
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


def undecided_growth(a_first, a_prev, a_end, band: float):
    """Verdicts of the growth criterion (the sweep's) that a longer run could
    change: the ratio A_end / A_prev within a factor ``1 + band`` of 1, and
    the response not yet decayed to a thousandth of its start."""
    a_first, a_prev, a_end = (np.asarray(x, dtype=float) for x in (a_first, a_prev, a_end))
    with np.errstate(invalid="ignore", divide="ignore"):
        q = a_end / a_prev
        return (np.abs(np.log(q)) < np.log1p(band)) & (a_end >= 1e-3 * a_first)


def undecided_sustained(a_first, a_prev, a_end, *, rho: float, delta: float, band: float):
    """Verdicts of ``sustained`` that a longer run could change: still above
    ``rho A_0``, decaying, but by less than ``1 - (1 - delta) / (1 + band)`` per
    window and more than ``delta / 2``: a slow return to the equilibrium (which
    keeps its rate) or a slow approach to an orbit (whose ratio tends to 1)."""
    a_first, a_prev, a_end = (np.asarray(x, dtype=float) for x in (a_first, a_prev, a_end))
    with np.errstate(invalid="ignore", divide="ignore"):
        q = a_end / a_prev
        return (q > (1.0 - delta) / (1.0 + band)) & (q < 1.0 - delta / 2) & (a_end >= rho * a_first / (1.0 + band))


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


def band_seeds(b_lim, frequency) -> tuple[np.ndarray, np.ndarray]:
    """Each chatter band's own lobe at each speed: of the lobes of a band (one
    mode's on the paper's slide) passing the speed, the one with the smallest
    b_lim. ``b_lim`` (S, B, L) m and ``frequency`` (S, B, L) Hz as
    ``physics.lobes.lobe_crossings`` gives them; returns (S, B) frequencies Hz
    and b_lim m, the bands ordered by that b_lim per speed (the critical lobe
    first; NaN and inf where a band has no lobe at the speed)."""
    b_lim = np.asarray(b_lim, dtype=float)
    frequency = np.asarray(frequency, dtype=float)
    head = np.argmin(b_lim, axis=2)[..., None]
    b = np.take_along_axis(b_lim, head, 2)[..., 0]
    f = np.where(np.isfinite(b), np.take_along_axis(frequency, head, 2)[..., 0], np.nan)
    order = np.argsort(b, axis=1, kind="stable")
    return np.take_along_axis(f, order, 1), np.take_along_axis(b, order, 1)


def zones(local_stable, coexists) -> np.ndarray:
    local_stable = np.asarray(local_stable, dtype=bool)
    out = np.full(local_stable.shape, UNSTABLE, dtype=np.int8)
    out[local_stable & ~np.asarray(coexists, dtype=bool)] = ROBUST
    out[local_stable & np.asarray(coexists, dtype=bool)] = UNSAFE
    return out


def next_to_boundary(stable) -> np.ndarray:
    """Cuts of a (chip_width, spindle_speed) map with a neighbour (of the 8) of
    the other verdict: the cuts adjacent to its boundary."""
    stable = np.asarray(stable, dtype=bool)
    pad = np.pad(stable, 1, mode="edge")
    n, m = stable.shape
    out = np.zeros_like(stable)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            out |= pad[1 + di:1 + di + n, 1 + dj:1 + dj + m] != stable
    return out


def bisect_levels(lo, hi, rel: float) -> int:
    """Bisection steps (in log space) that bring [lo, hi] to hi/lo <= 1 + rel."""
    ratio = np.log(np.asarray(hi, float) / np.asarray(lo, float))
    return int(np.max(np.ceil(np.log2(np.maximum(ratio / np.log1p(rel), 1.0)))))


def growth_per_revolution(a_prev, a_end, window: int = 5) -> np.ndarray:
    """Growth rate per revolution (1/rev, < 0: decay) of a response from the
    criterion's windows: ln(A_end / A_prev) / window."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.log(np.asarray(a_end, float) / np.asarray(a_prev, float)) / window


def crossing(x, y) -> float:
    """The zero of the straight line fitted to y(x) (e.g. a growth rate against
    the chip width: the stability boundary of a simulation)."""
    k, c = np.polyfit(np.asarray(x, float), np.asarray(y, float), 1)
    return float(-c / k)


def power_law(distance, amplitude) -> tuple[float, float]:
    """Exponent p of ``amplitude ~ distance**p`` (least squares in log-log) and
    its standard error: 0.5 for the orbit of a Hopf bifurcation."""
    lx, ly = np.log(np.asarray(distance, float)), np.log(np.asarray(amplitude, float))
    (p, c), res, *_ = np.linalg.lstsq(np.vstack([lx, np.ones_like(lx)]).T, ly, rcond=None)
    s2 = float(res[0]) / max(lx.size - 2, 1) if res.size else 0.0
    return float(p), float(np.sqrt(s2 / np.sum((lx - lx.mean()) ** 2)))


def removal_rate(chip_width_m, feed_m: float, cutting_speed_m_s) -> np.ndarray:
    """Material removal rate b h v_c (m^3/s)."""
    return np.asarray(chip_width_m, float) * feed_m * np.asarray(cutting_speed_m_s, float)


def _margin_boxes(chip_width, spindle_speed, width_margin: float, speed_margin: float):
    """Per chip width and per speed, the grid indices of the margin box
    ``[b, (1 + w) b] x [(1 - s) n, (1 + s) n]`` (rows ``i..r_hi - 1``, columns
    ``c_lo..c_hi - 1``) and whether the grid holds it whole and resolves it
    (``fits_b`` (W,), ``fits_n`` (S,); ``safe_with_margins``)."""
    b = np.asarray(chip_width, dtype=float)
    n = np.asarray(spindle_speed, dtype=float)
    tb, tn = 1e-9 * max(abs(b).max(), 1.0), 1e-9 * max(abs(n).max(), 1.0)
    i, j = np.arange(b.size), np.arange(n.size)
    r_hi = np.searchsorted(b, b * (1 + width_margin) + tb, side="right")  # exclusive
    c_lo = np.searchsorted(n, n * (1 - speed_margin) - tn, side="left")
    c_hi = np.searchsorted(n, n * (1 + speed_margin) + tn, side="right")  # exclusive
    inside_b = b[-1] >= b * (1 + width_margin) - tb
    inside_n = (n[0] <= n * (1 - speed_margin) + tn) & (n[-1] >= n * (1 + speed_margin) - tn)
    # resolved: the next grid point towards each edge the box must cover lies within the box
    resolved_b = (r_hi >= i + 2) if width_margin > 0 else np.ones(b.size, bool)
    resolved_n = (c_lo <= j - 1) & (c_hi >= j + 2) if speed_margin > 0 else np.ones(n.size, bool)
    return r_hi, c_lo, c_hi, inside_b & resolved_b, inside_n & resolved_n


def safe_with_margins(ok, chip_width, spindle_speed, width_margin: float, speed_margin: float) -> np.ndarray:
    """Cuts (chip_width, spindle_speed) that stay ``ok`` if the chip width grows
    by up to ``width_margin`` (relative) and the speed drifts by up to
    +-``speed_margin`` (relative): every grid cut with b' in [b, (1 + w) b] and
    n' in [(1 - s) n, (1 + s) n] is ok, that box lies inside the grid (beyond
    the grid nothing is known), and the grid resolves it: the next grid
    point towards each edge the box must cover (the next wider chip, the next
    slower and the next faster speed) lies within the box. A grid coarser than
    the margins holds only the cut itself in its box: nothing is known of the
    drift the margin promises to survive, so such a cut is not counted (a
    margin of 0 needs no neighbour). One 2-D prefix sum of the cuts not ok
    answers every box at once."""
    ok = np.asarray(ok, dtype=bool)
    r_hi, c_lo, c_hi, fits_b, fits_n = _margin_boxes(chip_width, spindle_speed, width_margin, speed_margin)
    bad = np.zeros((ok.shape[0] + 1, ok.shape[1] + 1))
    bad[1:, 1:] = np.cumsum(np.cumsum(~ok, axis=0), axis=1)
    r0, r1 = np.arange(ok.shape[0])[:, None], r_hi[:, None]
    c0, c1 = c_lo[None, :], c_hi[None, :]
    count = bad[r1, c1] - bad[r0, c1] - bad[r1, c0] + bad[r0, c0]
    return (count == 0) & fits_b[:, None] & fits_n[None, :]


def margin_box(chip_width, spindle_speed, i: int, j: int, width_margin: float, speed_margin: float) -> tuple:
    """The grid cuts the margin rule checked for cut (i, j): (first, last chip
    width, first, last speed) of its box, in the grid's units."""
    b, n = np.asarray(chip_width, dtype=float), np.asarray(spindle_speed, dtype=float)
    r_hi, c_lo, c_hi, _, _ = _margin_boxes(b, n, width_margin, speed_margin)
    return float(b[i]), float(b[r_hi[i] - 1]), float(n[c_lo[j]]), float(n[c_hi[j] - 1])


def margin_steps(chip_width, spindle_speed, width_margin: float, speed_margin: float) -> tuple[float, float]:
    """Grid steps (chip width, speed; in the grid's units) with which a
    uniform grid over the same range surely resolves the margins at some cut:
    ``w b_max / (1 + w)^2`` and ``s n_max / (1 + s)^2``. A cut b resolves its
    box when step <= w b and fits the grid when (1 + w) b <= b_max, so the
    cuts in [step / w, b_max / (1 + w)] do; that interval holds a grid point
    whenever it is at least a step long, which these steps make sure of
    (likewise for the speeds, whose lowest cut must also keep (1 - s) n above
    the grid's start). inf for a margin of 0."""
    b, n = np.asarray(chip_width, dtype=float), np.asarray(spindle_speed, dtype=float)
    db = width_margin * b[-1] / (1 + width_margin) ** 2 if width_margin > 0 else np.inf
    dn = speed_margin * n[-1] / (1 + speed_margin) ** 2 if speed_margin > 0 else np.inf
    return float(db), float(dn)


def pockets(ok_speeds) -> list[slice]:
    """Runs of consecutive speeds where ``ok_speeds`` holds (the stable pockets)."""
    ok = np.asarray(ok_speeds, dtype=bool)
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(int), 0]))
    return [slice(a, b) for a, b in zip(edges[::2], edges[1::2])]


def speed_pockets(reach, prominence: float) -> list[slice]:
    """The stable pockets of speed of a stable reach (the width up to which the
    cuts are ok, per speed): the ranges between the valleys that separate its
    peaks of at least ``prominence`` (the lobes' tips between the pockets)."""
    from scipy.signal import find_peaks

    reach = np.asarray(reach, dtype=float)
    peaks, _ = find_peaks(np.r_[-np.inf, reach, -np.inf], prominence=prominence)
    peaks = peaks - 1
    if peaks.size < 2:
        return [slice(0, reach.size)]
    cuts = [int(a + np.argmin(reach[a:b + 1])) for a, b in zip(peaks[:-1], peaks[1:])]
    edges = [0, *cuts, reach.size]
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]


def recommend(ok, chip_width_m, spindle_speed_rpm, rate, prominence: int = 2) -> list[dict]:
    """The most productive cut of ``ok`` (by ``rate`` (chip_width, speed)), then
    the best of each other stable pocket of speed (``speed_pockets`` of the
    reach of ``ok`` from the narrowest width, peaks at least ``prominence``
    grid widths high). Dicts with the indices and the pocket (first, last
    speed index); the best first, the pockets' by rate."""
    ok = np.asarray(ok, dtype=bool)
    rate = np.where(ok, np.asarray(rate, float), -np.inf)
    if not ok.any():
        return []
    reach = np.where(ok.all(axis=0), ok.shape[0], np.argmin(ok, axis=0))  # the lobes' reading, per speed
    out = []
    for pocket in speed_pockets(reach, prominence):
        sub = rate[:, pocket]
        if not np.isfinite(sub).any():
            continue
        i, j = np.unravel_index(np.argmax(sub), sub.shape)
        out.append({"chip_width_index": int(i), "spindle_speed_index": int(pocket.start + j),
                    "rate": float(sub[i, j]), "pocket": (int(pocket.start), int(pocket.stop - 1))})
    return sorted(out, key=lambda d: -d["rate"])


def margin_fits(chip_width, spindle_speed, width_margin: float, speed_margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Per chip width (W,) and per speed (S,): the grid holds its margin box
    whole and resolves it (``safe_with_margins``'s condition on the grid
    alone, whatever the map)."""
    return _margin_boxes(chip_width, spindle_speed, width_margin, speed_margin)[3:]
