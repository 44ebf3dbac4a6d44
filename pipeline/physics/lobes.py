"""Tlusty stability lobes of one linearization (docs/model.md section 5, paper eq. 1-3).

For every chatter frequency w where Re G(w) < 0 (G the oriented tool-point
receptance in m/N):

    b_lim(w) = -1 / (2 Ks Re G(w))                     (m)
    eps(w)   = 2 pi - 2 arctan(Re G / Im G)             (rad, in (pi, 2 pi))
    n(w, N)  = 60 (w / 2 pi) / (N + eps / 2 pi)          (rpm, lobe N = 0, 1, ...)

The lobe diagram is the lower envelope over N of b_lim as a function of n,
resampled onto a speed grid. Between frequency samples the envelope is
interpolated linearly in ``1/b_lim`` (linear in Re G), which stays accurate at
the nearly vertical lobe edges where b_lim itself does not.

Everything is vectorized over any leading axes of G (a whole load grid).
"""
from __future__ import annotations

import numpy as np

from .jit import njit


#: how far the chatter-frequency grid must reach around a mode of natural
#: frequency fn and damping ratio zeta: down to fn / (1 + BAND_BELOW zeta) and
#: up to fn (1 + BAND_ABOVE zeta). A mode's Re G < 0 lies above fn, deepest at
#: about fn (1 + zeta) and half as deep at about fn (1 + 2.4 zeta).
BAND_BELOW = 2.0
BAND_ABOVE = 4.0
#: the longest frequency step near a mode, per zeta fn sqrt(1 + x^2) with
#: x = (f - fn) / (zeta fn): G varies near a mode as 1 / (x - i), on the
#: scale sqrt(1 + x^2) in x, so linear interpolation between samples
#: DF_PER_BANDWIDTH of that scale apart errs by about DF_PER_BANDWIDTH^2 / 4
#: in G, and the phase turns by at most 0.07 rad per step. Measured on a
#: mode with zeta = 0.002 (tests/physics/test_lobes.py): the stability map
#: on a grid 10 zeta fn coarse differs from a grid 100x finer than zeta fn in
#: 19 % of its cells; refined with 0.1, 0.07, 0.05 in 0.026, 0.011, 0.007 %. The
#: paper slide's default grid, 0.125 Hz, is 0.068 zeta fn at its least
#: damped mode (zeta fn = 1.83 Hz), so it needs no refinement
#: (``resolving_grid``; docs/model.md section 5)
DF_PER_BANDWIDTH = 0.07
#: the least damping ratio of a mode whose lobes are computed
#: (``band_problems``; ``resolving_grid`` counts smaller ones as this)
ZETA_FLOOR = 1e-6
#: the most frequency points ``resolving_grid`` gives one linearization
MAX_POINTS = 10_000_000


def _modes(fn, zeta):
    fn = np.asarray(fn, dtype=float).ravel()
    zeta = np.asarray(zeta, dtype=float).ravel()
    ok = np.isfinite(fn) & np.isfinite(zeta) & (fn > 0) & (zeta >= 0)
    return fn, zeta, ok


def band_limits(fn, zeta) -> dict:
    """The chatter-frequency band a grid must cover to hold the modes ``fn``
    (Hz) and ``zeta`` (1), arrays of one shape (any), NaN entries ignored:
    for ``f_min`` the highest allowed lower end, for ``f_max`` the lowest
    allowed upper end (Hz), each as (limit, fn, zeta, index) of the mode
    that sets it, ``index`` its flat index in ``fn``. Empty when no mode is
    finite."""
    fn, zeta, ok = _modes(fn, zeta)
    if not ok.any():
        return {}
    where = np.flatnonzero(ok)
    fn, zeta = fn[ok], zeta[ok]
    out = {}
    for key, values, pick in (("f_min", fn / (1.0 + BAND_BELOW * zeta), np.argmin),
                              ("f_max", fn * (1.0 + BAND_ABOVE * zeta), np.argmax)):
        i = int(pick(values))
        out[key] = (float(values[i]), float(fn[i]), float(zeta[i]), int(where[i]))
    return out


def band_problems(fn, zeta, f_min: float, f_max: float) -> list:
    """The ends of ``band_limits`` that the band f_min..f_max (Hz) misses, and
    the least damped mode if its damping ratio is below ZETA_FLOOR (the lobes
    of an undamped mode are singular: the Tlusty lobes of a vanishing damping
    have bottoms near b = 0 over speed bands that the undamped ones lack), as
    (name, given, limit, fn, zeta, index) with name ``f_min``, ``f_max`` or
    ``zeta``; empty when the band holds every mode."""
    given = {"f_min": f_min, "f_max": f_max}
    out = []
    for key, (limit, f, z, i) in band_limits(fn, zeta).items():
        if (given[key] < limit) if key == "f_max" else (given[key] > limit):
            out.append((key, float(given[key]), limit, f, z, i))
    fn_, zeta_, ok = _modes(fn, zeta)
    if ok.any():
        i = int(np.flatnonzero(ok)[np.argmin(zeta_[ok])])
        if zeta_[i] < ZETA_FLOOR:
            out.append(("zeta", float(zeta_[i]), ZETA_FLOOR, float(fn_[i]), float(zeta_[i]), i))
    return out


def resolving_grid(freq, fn, zeta) -> np.ndarray:
    """The increasing grid ``freq`` (Hz) with each interval cut into equal
    parts where a mode of one linearization (``fn`` Hz, ``zeta``, 1-D) varies
    faster than the interval is long: parts no longer than DF_PER_BANDWIDTH
    zeta fn sqrt(1 + x^2), x taken at the interval's point nearest fn. Every
    point of ``freq`` stays; ``freq`` itself (the same array) when no interval
    needs it, as on the default grid of the paper's slide. A lightly damped
    mode adds a few hundred points at most, so a coarse grid
    stays cheap and still resolves its resonances."""
    f = np.asarray(freq, dtype=float)
    fn, zeta, ok = _modes(fn, zeta)
    if f.size < 2 or not ok.any():
        return f
    fn = fn[ok][:, None]
    width = np.maximum(zeta[ok], ZETA_FLOOR)[:, None] * fn
    lo, hi = f[:-1], f[1:]
    if (hi - lo).max() <= DF_PER_BANDWIDTH * width.min():  # no step is longer than the least it may be
        return f
    x = (np.clip(fn, lo, hi) - fn) / width
    longest = (DF_PER_BANDWIDTH * width * np.sqrt(1.0 + x * x)).min(axis=0)
    parts = np.maximum(np.ceil((hi - lo) / longest), 1.0)
    if parts.max() == 1.0:
        return f
    if parts.sum() > MAX_POINTS:
        raise ValueError(f"the chatter-frequency grid would need {parts.sum():.3g} points to resolve the modes "
                         f"{np.round(fn.ravel(), 3).tolist()} Hz; at most {MAX_POINTS:.0e}")
    parts = parts.astype(np.int64)
    start = np.cumsum(parts) - parts
    idx = np.repeat(np.arange(lo.size), parts)
    j = np.arange(int(parts.sum())) - np.repeat(start, parts)
    return np.append(lo[idx] + (hi - lo)[idx] * (j / parts[idx]), f[-1])


def lobe_envelope(G: np.ndarray, freq_hz: np.ndarray, ks: float, speeds_rpm: np.ndarray):
    """Lower envelope of the lobes on a uniform speed grid.

    Parameters
    ----------
    G : complex array (..., n_freq), oriented receptance u*G_xx in m/N
    freq_hz : (n_freq,) increasing chatter-frequency grid in Hz
    ks : specific cutting force in N/m^2
    speeds_rpm : (n_speed,) uniform, increasing spindle-speed grid in rpm

    Returns
    -------
    b_lim : (..., n_speed) limiting chip width in m (inf where no lobe reaches)
    chatter_frequency : (..., n_speed) Hz of the critical lobe (NaN where none)
    lobe_number : (..., n_speed) int N of the critical lobe (-1 where none)
    """
    G = np.asarray(G)
    freq = np.asarray(freq_hz, dtype=float)
    speeds = np.asarray(speeds_rpm, dtype=float)
    lead = G.shape[:-1]
    G2 = G.reshape(-1, G.shape[-1])
    n_rows, n_freq = G2.shape
    n_speed = speeds.size
    if n_speed > 1:
        step = (speeds[-1] - speeds[0]) / (n_speed - 1)
        if not np.allclose(np.diff(speeds), step, rtol=1e-6, atol=1e-9):
            raise ValueError("speeds_rpm must be a uniform grid")
    else:
        step = 1.0

    best = np.zeros((n_rows, n_speed))
    best_f = np.full((n_rows, n_speed), np.nan)
    best_n = np.full((n_rows, n_speed), -1, dtype=np.int64)
    _envelope_kernel(np.ascontiguousarray(G2, dtype=np.complex128), freq, float(ks),
                     float(speeds[0]), float(step), best, best_f, best_n)
    with np.errstate(divide="ignore"):
        b_lim = np.where(best > 0, 1.0 / best, np.inf)
    return (b_lim.reshape(lead + (n_speed,)), best_f.reshape(lead + (n_speed,)),
            best_n.reshape(lead + (n_speed,)))


def unconditional_limit(G: np.ndarray, ks: float) -> np.ndarray:
    """Minimum over all frequencies of b_lim in m: -1 / (2 Ks min Re G)."""
    re_min = np.min(np.asarray(G).real, axis=-1)
    with np.errstate(divide="ignore"):
        return np.where(re_min < 0, -1.0 / (2.0 * ks * re_min), np.inf)


@njit(cache=True)
def _envelope_kernel(G, freq, ks, n0, dn, best, best_f, best_n):
    """For every segment between two frequency samples with Re G < 0 and every
    lobe N whose speed range meets the grid, interpolate 1/b_lim linearly onto
    the grid speeds the segment spans and keep the maximum (= smallest b_lim).

    1/b_lim = -2 Ks Re G; the phase is eps = 2 arg(G) - pi (mod 2 pi): the same
    as docs/model.md section 5 writes 2 pi - 2 arctan(Re G / Im G) for Im G < 0, written with arctan2
    so that every quadrant and Im G = 0 are handled. A segment across which Re G changes sign
    is its part where Re G < 0, from the crossing (b_lim = inf, a whole revolution of phase)."""
    n_rows, n_freq = G.shape
    n_speed = best.shape[1]
    n_last = n0 + dn * (n_speed - 1)
    two_pi = 2.0 * np.pi
    for r in range(n_rows):
        a1 = -2.0 * ks * G[r, 0].real
        e1 = ((2.0 * np.arctan2(G[r, 0].imag, G[r, 0].real) - np.pi) % two_pi) / two_pi
        for i in range(n_freq - 1):
            a0, e0 = a1, e1
            g = G[r, i + 1]
            a1 = -2.0 * ks * g.real
            e1 = ((2.0 * np.arctan2(g.imag, g.real) - np.pi) % two_pi) / two_pi
            if a0 <= 0.0 and a1 <= 0.0:
                continue
            f0 = freq[i]
            f1 = freq[i + 1]
            ea, eb, aa, ab = e0, e1, a0, a1
            # Re G changes sign in the segment: clipped at the crossing (Re G linear between the
            # samples), where b_lim is inf and the phase is at its limit from the side where
            # Re G < 0, a whole revolution (1 for Im G < 0): the lobe's nearly vertical edge,
            # just above 60 f / (N + 1). Dropped, a resonance on a grid point lost b_lim up to
            # 1 / (2 x1) times its lowest (x1 = the next sample's (f - fn) / (zeta fn)), and those
            # speeds took a far lobe's value (docs/model.md section 5)
            if aa <= 0.0:
                f0 = f0 + (f1 - f0) * (aa / (aa - ab))
                aa = 0.0
                ea = 1.0 if eb >= 0.5 else 0.0
            elif ab <= 0.0:
                f1 = f0 + (f1 - f0) * (aa / (aa - ab))
                ab = 0.0
                eb = 1.0 if ea >= 0.5 else 0.0
            if abs(eb - ea) > 0.5:  # phase wrapped between samples: no valid segment
                continue
            # lobes whose speeds 60 f / (N + e) can fall inside the grid
            n_lo = max(int(60.0 * f0 / n_last - 1.0), 0)
            n_hi = int(60.0 * f1 / n0) + 1
            for lobe in range(n_lo, n_hi + 1):
                if lobe + ea <= 0.0 or lobe + eb <= 0.0:  # the lobe N = 0 at phase 0: infinite speed
                    continue
                s0 = 60.0 * f0 / (lobe + ea)
                s1 = 60.0 * f1 / (lobe + eb)
                lo = min(s0, s1)
                hi = max(s0, s1)
                if hi < n0 or lo > n_last:
                    continue
                j_lo = max(int(np.ceil((lo - n0) / dn - 1e-9)), 0)
                j_hi = min(int(np.floor((hi - n0) / dn + 1e-9)), n_speed - 1)
                span = s1 - s0
                for j in range(j_lo, j_hi + 1):
                    t = 0.5 if span == 0.0 else (n0 + j * dn - s0) / span
                    t = min(max(t, 0.0), 1.0)
                    v = aa + t * (ab - aa)
                    if v > best[r, j]:
                        best[r, j] = v
                        best_f[r, j] = f0 + t * (f1 - f0)
                        best_n[r, j] = lobe


def phase_fraction(G) -> np.ndarray:
    """eps / 2 pi in [0, 1) of the receptance G: the phase eps = 2 arg(G) - pi (mod 2 pi) of
    docs/model.md section 5, as ``_envelope_kernel`` computes it sample by sample."""
    G = np.asarray(G)
    return np.mod(2.0 * np.arctan2(G.imag, G.real) - np.pi, 2 * np.pi) / (2 * np.pi)


def individual_lobes(G: np.ndarray, freq_hz: np.ndarray, ks: float, speed_range) -> list:
    """Lobes N = 0, 1, ... of one linearization as ``(N, speed rpm, b_lim m)``
    curves over the frequency grid (the same formulas as the envelope), only
    those reaching ``speed_range`` (rpm); b_lim is NaN where Re G >= 0 or the
    phase wraps between two samples."""
    G = np.asarray(G)
    freq = np.asarray(freq_hz, dtype=float)
    with np.errstate(divide="ignore"):
        b = np.where(G.real < 0, -1.0 / (2 * ks * G.real), np.nan)
    frac = phase_fraction(G)
    b[np.r_[False, np.abs(np.diff(frac)) > 0.5]] = np.nan
    lo, hi = speed_range
    out = []
    for lobe in range(0, int(60 * freq[-1] / lo) + 2):
        n = 60 * freq / (lobe + frac)
        if ((n >= lo) & (n <= hi) & np.isfinite(b)).any():
            out.append((lobe, n, b))
    return out



def lobe_crossings(G: np.ndarray, freq_hz: np.ndarray, ks: float, speeds_rpm) -> tuple[np.ndarray, np.ndarray]:
    """Every lobe of one linearization at each speed, not only the envelope's:
    for each chatter band (a maximal run of frequency samples with Re G < 0: one
    mode's band on the paper's slide) and each lobe number N, the chatter
    frequency at which lobe N of that band passes the speed, and its b_lim. The
    formulas and the interpolation are the envelope's (``_envelope_kernel``):
    1/b_lim and the frequency linear between samples along the lobe's speed
    n(f) = 60 f / (N + eps / 2 pi), a band clipped at its crossings of Re G = 0.

    ``G`` (n_freq,) complex m/N; returns ``b_lim`` (S, B, L) m (inf where lobe N
    of band B does not reach the speed) and ``frequency`` (S, B, L) Hz (NaN
    there), L = the lobe numbers whose speeds can meet the grid. Where a lobe
    passes a speed twice within a band, the smaller b_lim is kept. The minimum
    over (B, L) is the envelope's critical lobe."""
    G = np.asarray(G).ravel()
    freq = np.asarray(freq_hz, dtype=float)
    speeds = np.atleast_1d(np.asarray(speeds_rpm, dtype=float))
    a = -2.0 * ks * G.real  # 1 / b_lim, > 0 in a band
    frac = phase_fraction(G)
    inside = a > 0
    starts = np.flatnonzero(inside & ~np.r_[False, inside[:-1]])
    stops = np.flatnonzero(inside & ~np.r_[inside[1:], False])  # inclusive
    n_lobe = int(60.0 * freq[-1] / max(speeds.min(), 1e-9)) + 2
    b_out = np.full((speeds.size, starts.size, n_lobe), np.inf)
    f_out = np.full(b_out.shape, np.nan)
    for bi, (i0, i1) in enumerate(zip(starts, stops)):
        ff, aa, ee = freq[i0:i1 + 1], a[i0:i1 + 1], frac[i0:i1 + 1]
        # the band's ends at the crossings of Re G = 0 (b_lim = inf, the phase at its limit), as the envelope
        if i0 > 0:
            fc = freq[i0 - 1] + (freq[i0] - freq[i0 - 1]) * (a[i0 - 1] / (a[i0 - 1] - a[i0]))
            ff, aa, ee = np.r_[fc, ff], np.r_[0.0, aa], np.r_[1.0 if ee[0] >= 0.5 else 0.0, ee]
        if i1 < freq.size - 1:
            fc = freq[i1] + (freq[i1 + 1] - freq[i1]) * (a[i1] / (a[i1] - a[i1 + 1]))
            ff, aa, ee = np.r_[ff, fc], np.r_[aa, 0.0], np.r_[ee, 1.0 if ee[-1] >= 0.5 else 0.0]
        seg = np.abs(np.diff(ee)) <= 0.5  # no phase wrap between the samples
        for lobe in range(n_lobe):
            denom = lobe + ee
            ok_pt = denom > 0
            n = 60.0 * ff / np.where(ok_pt, denom, 1.0)
            ok = seg & ok_pt[:-1] & ok_pt[1:]
            up = np.diff(n) > 0
            # runs of valid segments along which n(f) is monotonic: each passes a speed at most once
            brk = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]) != 0)
            for s0, s1 in zip(brk[::2], brk[1::2]):  # segments s0..s1-1, samples s0..s1
                turns = np.flatnonzero(np.diff(up[s0:s1].astype(np.int8)) != 0) + s0 + 1
                for r0, r1 in zip(np.r_[s0, turns], np.r_[turns, s1]):
                    nn, fr, ar = n[r0:r1 + 1], ff[r0:r1 + 1], aa[r0:r1 + 1]
                    if nn[-1] < nn[0]:
                        nn, fr, ar = nn[::-1], fr[::-1], ar[::-1]
                    hit = np.flatnonzero((speeds >= nn[0]) & (speeds <= nn[-1]))
                    if not hit.size:
                        continue
                    inv = np.interp(speeds[hit], nn, ar)
                    with np.errstate(divide="ignore"):
                        bl = np.where(inv > 0, 1.0 / np.where(inv > 0, inv, 1.0), np.inf)
                    better = bl < b_out[hit, bi, lobe]
                    b_out[hit[better], bi, lobe] = bl[better]
                    f_out[hit[better], bi, lobe] = np.interp(speeds[hit[better]], nn, fr)
    return b_out, f_out
