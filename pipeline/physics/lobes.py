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
    so that every quadrant and Im G = 0 are handled."""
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
            if a0 <= 0.0 or a1 <= 0.0:
                continue
            if abs(e1 - e0) > 0.5:  # phase wrapped between samples: no valid segment
                continue
            f0 = freq[i]
            f1 = freq[i + 1]
            # lobes whose speeds 60 f / (N + e) can fall inside the grid
            n_lo = max(int(60.0 * f0 / n_last - 1.0), 0)
            n_hi = int(60.0 * f1 / n0) + 1
            for lobe in range(n_lo, n_hi + 1):
                s0 = 60.0 * f0 / (lobe + e0)
                s1 = 60.0 * f1 / (lobe + e1)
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
                    v = a0 + t * (a1 - a0)
                    if v > best[r, j]:
                        best[r, j] = v
                        best_f[r, j] = f0 + t * (f1 - f0)
                        best_n[r, j] = lobe


def individual_lobes(G: np.ndarray, freq_hz: np.ndarray, ks: float, speed_range) -> list:
    """Lobes N = 0, 1, ... of one linearization as ``(N, speed rpm, b_lim m)``
    curves over the frequency grid (the same formulas as the envelope), only
    those reaching ``speed_range`` (rpm); b_lim is NaN where Re G >= 0 or the
    phase wraps between two samples."""
    G = np.asarray(G)
    freq = np.asarray(freq_hz, dtype=float)
    with np.errstate(divide="ignore"):
        b = np.where(G.real < 0, -1.0 / (2 * ks * G.real), np.nan)
    frac = np.mod(2.0 * np.arctan2(G.imag, G.real) - np.pi, 2 * np.pi) / (2 * np.pi)
    b[np.r_[False, np.abs(np.diff(frac)) > 0.5]] = np.nan
    lo, hi = speed_range
    out = []
    for lobe in range(0, int(60 * freq[-1] / lo) + 2):
        n = 60 * freq / (lobe + frac)
        if ((n >= lo) & (n <= hi) & np.isfinite(b)).any():
            out.append((lobe, n, b))
    return out
