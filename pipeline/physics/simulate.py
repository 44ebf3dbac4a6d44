"""Nonlinear time-domain simulation of regenerative chatter in grooving (SPEC 6).

Pure functions, no I/O. SI units throughout (m, s, N, kg, rad, Hz, rpm for
spindle speed).

Model
-----
The structure is any 2-DOF, 2-joint structure offering ``joint_matrix`` A,
``tool_vector`` p, ``mass_matrix`` M and ``damping`` b (e.g. ``Slide``)::

    M q'' = -A^T (f(A q) + b * (A q')) + p F_tool

with ``f`` the full nonlinear joint law (``law.kernel``) applied to each joint.

Cutting force on the structure at the tool, in +X::

    F(t) = u * Ks * b * max(h(t), 0),    h(t) = h0 - x_P(t) - r(t - T),  T = 60/n

``u`` is the direction factor (the pipeline passes ``u = sin(beta)``, the same
factor the lobes use in ``G = u G_xx``). ``r`` is the surface left by the tool,
measured from the nominal feed position of its revolution::

    r(t) = max(-x_P(t), r(t - T) - h0)

so that ``h = h0 + x_P(t-T) - x_P(t)`` while the tool stays in the cut, and the
surface keeps what the earlier revolution left while it is out of the cut
(surface memory, not just the last tool position).

Starts
------
``start="step"`` (SPEC 6 default): q = q' = 0, smooth surface (r = 0 on
[-T, 0)), full nominal chip at t = 0; the step load is the perturbation.
``start="static"``: static equilibrium of the nominal load
``F0 = u Ks b h0`` (closed-form load split + ``law.deflections``, stable root of
smallest magnitude, or ``q_static`` passed in), history r = -x_P0 (so h = h0 at
rest), plus a tool displacement kick of ``kick`` m (q += kick p / |p|^2).

Numerics
--------
Classical RK4 with fixed step ``dt``. The delayed surface at the stage times
``t_n + c dt - T`` (c = 0, 1/2, 1) is interpolated from the stored samples of r by
4-point (cubic) Lagrange interpolation. Because T and dt are fixed, the
fractional delay, the stencil offsets and the weights are the same at every
step, so they are computed once per cut. Cubic rather than linear
interpolation keeps the error of the delayed term O(dt^4), like RK4 itself, in
smooth parts of the motion: linear interpolation attenuates the delayed
oscillation by about f(1-f)(w dt)^2/2 (f the fractional delay), up to 1e-4 at
80 Hz and 6e-4 at 200 Hz for dt = 5e-5 s, an O(dt^2) error that would dominate
the RK4 error, for a saving of a few multiply-adds per step. At the kinks of r
(tool leaving / re-entering the cut) every scheme drops to low order locally;
the halving-dt test bounds the effect.

The surface history is a flat array of length (steps per revolution + signal
length) reused from cut to cut; the tool signal x_P is kept for the run (about
10^4 - 10^5 doubles) to measure the windows below.

Per-cut outputs
---------------
- ``max_deflection``: max |x_P| over the run (m).
- ``amplitude``: half peak-to-peak of x_P over the last 5 revolutions (m) (= A_end).
- ``chatter_frequency``: dominant spectral peak (Hz) of x_P over the last
  ``spectrum_revs`` (default 20, at most half the run) whole revolutions,
  block-averaged down to about ``spectrum_rate`` (default 5 kHz), linearly
  detrended, Hann-windowed, zero-padded to at least twice its length, peak
  refined by parabolic interpolation of the log magnitude. 20 revolutions give
  a bin of 2.5 Hz at 3000 rpm and 5 Hz at 6000 rpm before refinement. NaN when
  the detrended window is flat (peak-to-peak <= ``flat_tol`` * max_deflection).
- ``lost_contact``: h <= 0 at any step.
- ``stable``: SPEC 6 criterion. A = half peak-to-peak of x_P over a window,
  A_first over the first revolution, A_end over the last 5 revolutions, A_prev
  over the 5 before: unstable when A_end > r1 A_first, or when A_end > A_prev
  and A_end > r0 A_first. Window amplitudes below 1e-13 max_deflection
  (round-off of x_P) count as zero for the verdict, so a run resting exactly at
  equilibrium is stable. A run that produced a non-finite value is unstable
  with NaN outputs.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .joints import KERNEL_HERTZ, KERNEL_LINEAR, KERNEL_PPOLY

__all__ = [
    "kernel_law_eval",
    "simulate_cuts",
    "free_response",
    "static_state",
    "CUT_OUTPUTS",
]

#: names, units and meaning of the arrays ``simulate_cuts`` returns
CUT_OUTPUTS = {
    "max_deflection": ("m", "max |x_P| over the run"),
    "amplitude": ("m", "half peak-to-peak of x_P over the last 5 revolutions"),
    "chatter_frequency": ("Hz", "dominant spectral peak of x_P at the end of the run"),
    "lost_contact": ("1", "chip thickness <= 0 at some step"),
    "stable": ("1", "stable verdict of the SPEC 6 criterion"),
    "a_first": ("m", "half peak-to-peak of x_P over the first revolution"),
    "a_prev": ("m", "half peak-to-peak of x_P over revolutions -10..-5"),
    "n_steps": ("1", "integration steps of the run"),
}

_MIN_STEPS_PER_REV = 20
_MIN_REVS = 11  # first revolution + the two 5-revolution windows
#: amplitudes below this fraction of max |x_P| are round-off for the verdict
_ROUNDOFF = 1e-13


# ---------------------------------------------------------------------------
# joint laws (njit twin of joints.evaluate_kernel_law)
# ---------------------------------------------------------------------------
@njit(cache=True, error_model="numpy", inline="always")
def _ppoly_eval(lp, d):
    n = int(lp[0])
    cb = n + 2  # offset of the coefficients
    x_first = lp[1]
    x_last = lp[n + 1]
    if d <= x_first:
        s = lp[cb + 2]
        return lp[cb + 3] + s * (d - x_first), s
    if d >= x_last:
        i = n - 1
        t = x_last - lp[n]
        o = cb + 4 * i
        a, b, c, e = lp[o], lp[o + 1], lp[o + 2], lp[o + 3]
        f = ((a * t + b) * t + c) * t + e
        s = (3.0 * a * t + 2.0 * b) * t + c
        return f + s * (d - x_last), s
    lo = 0
    hi = n  # x[lo] <= d < x[hi]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if lp[1 + mid] <= d:
            lo = mid
        else:
            hi = mid
    t = d - lp[1 + lo]
    o = cb + 4 * lo
    a, b, c, e = lp[o], lp[o + 1], lp[o + 2], lp[o + 3]
    return ((a * t + b) * t + c) * t + e, (3.0 * a * t + 2.0 * b) * t + c


@njit(cache=True, error_model="numpy", inline="always")
def _law_eval(code, k0, k1, lp, d):
    """(force, stiffness); k0, k1 = params[0], params[1] pre-extracted."""
    if code == 1:  # Hertz [k, x0]
        up = k1 + d
        if up < 0.0:
            up = 0.0
        dn = k1 - d
        if dn < 0.0:
            dn = 0.0
        su = math.sqrt(up)
        sd = math.sqrt(dn)
        return k0 * (up * su - dn * sd), 1.5 * k0 * (su + sd)
    if code == 0:  # linear [k]
        return k0 * d, k0
    return _ppoly_eval(lp, d)


@njit(cache=True, error_model="numpy", inline="always")
def _law_force(code, k0, k1, lp, d):
    if code == 1:
        up = k1 + d
        if up < 0.0:
            up = 0.0
        dn = k1 - d
        if dn < 0.0:
            dn = 0.0
        return k0 * (up * math.sqrt(up) - dn * math.sqrt(dn))
    if code == 0:
        return k0 * d
    return _ppoly_eval(lp, d)[0]


@njit(cache=True)
def _kernel_law_eval(code, params, d):
    k0 = params[0]
    k1 = params[1] if params.shape[0] > 1 else 0.0
    return _law_eval(code, k0, k1, params, d)


def kernel_law_eval(code: int, params: np.ndarray, d: float) -> tuple[float, float]:
    """Compiled twin of ``joints.evaluate_kernel_law``: (force N, stiffness N/m)."""
    if code not in (KERNEL_LINEAR, KERNEL_HERTZ, KERNEL_PPOLY):
        raise ValueError(f"code={code!r}: unknown joint kernel code")
    return _kernel_law_eval(int(code), np.ascontiguousarray(params, dtype=np.float64), float(d))


# ---------------------------------------------------------------------------
# equations of motion and one RK4 step (the single place for both)
# ---------------------------------------------------------------------------
# st: structure tuple (Mi00, Mi01, Mi10, Mi11, a00, a01, a10, a11, p0, p1, b0, b1)
@njit(cache=True, error_model="numpy", inline="always")
def _accel(st, code, k0, k1, lp, q1, q2, v1, v2, force):
    d1 = st[4] * q1 + st[5] * q2
    d2 = st[6] * q1 + st[7] * q2
    f1 = _law_force(code, k0, k1, lp, d1) + st[10] * (st[4] * v1 + st[5] * v2)
    f2 = _law_force(code, k0, k1, lp, d2) + st[11] * (st[6] * v1 + st[7] * v2)
    g1 = st[8] * force - (st[4] * f1 + st[6] * f2)
    g2 = st[9] * force - (st[5] * f1 + st[7] * f2)
    return st[0] * g1 + st[1] * g2, st[2] * g1 + st[3] * g2


@njit(cache=True, error_model="numpy", inline="always")
def _cut_force(st, gain, h0, q1, q2, rdel):
    h = h0 - (st[8] * q1 + st[9] * q2) - rdel
    if h > 0.0:
        return gain * h
    return 0.0


@njit(cache=True, error_model="numpy", inline="always")
def _rk4_step(st, code, k0, k1, lp, q1, q2, v1, v2, dt, fa, fb, fc, gain, h0, ra, rb, rc):
    """One RK4 step. Tool force at the stage times: external fa, fb, fc (t, t+dt/2,
    t+dt) plus the cutting force gain*max(h0 - x_P - r_del, 0) with the delayed
    surface ra, rb, rc at the same stage times (gain = 0: no cutting)."""
    hdt = 0.5 * dt
    a1, a2 = _accel(st, code, k0, k1, lp, q1, q2, v1, v2,
                    fa + _cut_force(st, gain, h0, q1, q2, ra))
    q1b = q1 + hdt * v1
    q2b = q2 + hdt * v2
    v1b = v1 + hdt * a1
    v2b = v2 + hdt * a2
    b1, b2 = _accel(st, code, k0, k1, lp, q1b, q2b, v1b, v2b,
                    fb + _cut_force(st, gain, h0, q1b, q2b, rb))
    q1c = q1 + hdt * v1b
    q2c = q2 + hdt * v2b
    v1c = v1 + hdt * b1
    v2c = v2 + hdt * b2
    c1, c2 = _accel(st, code, k0, k1, lp, q1c, q2c, v1c, v2c,
                    fb + _cut_force(st, gain, h0, q1c, q2c, rb))
    q1d = q1 + dt * v1c
    q2d = q2 + dt * v2c
    v1d = v1 + dt * c1
    v2d = v2 + dt * c2
    e1, e2 = _accel(st, code, k0, k1, lp, q1d, q2d, v1d, v2d,
                    fc + _cut_force(st, gain, h0, q1d, q2d, rc))
    s = dt / 6.0
    return (q1 + s * (v1 + 2.0 * (v1b + v1c) + v1d),
            q2 + s * (v2 + 2.0 * (v2b + v2c) + v2d),
            v1 + s * (a1 + 2.0 * (b1 + c1) + e1),
            v2 + s * (a2 + 2.0 * (b2 + c2) + e2))


# ---------------------------------------------------------------------------
# one cut
# ---------------------------------------------------------------------------
@njit(cache=True, error_model="numpy", inline="always")
def _lagrange4(f):
    """Weights of the nodes -1, 0, 1, 2 for cubic interpolation at 0 <= f < 1."""
    return (-f * (f - 1.0) * (f - 2.0) / 6.0,
            (f + 1.0) * (f - 1.0) * (f - 2.0) / 2.0,
            -(f + 1.0) * f * (f - 2.0) / 2.0,
            (f + 1.0) * f * (f - 1.0) / 6.0)


@njit(cache=True, error_model="numpy")
def _run_cut(st, code, k0, k1, lp, gain, h0, delay, n_steps, dt,
             q1, q2, v1, v2, r_init, xbuf, rbuf):
    """Integrate one cut; x_P samples into xbuf[0 : n_steps + 1]. ``delay`` = T/dt
    (> 3). rbuf holds r at index n + nh for step n (history r_init below nh).
    Returns lost_contact."""
    nh = int(math.ceil(delay)) + 3
    # stencil of the delayed time at stage c: node offsets j-1..j+2 from step n
    jb = int(math.floor(0.5 - delay))
    fb = (0.5 - delay) - jb
    jc = int(math.floor(1.0 - delay))
    fc = (1.0 - delay) - jc
    wb0, wb1, wb2, wb3 = _lagrange4(fb)
    wc0, wc1, wc2, wc3 = _lagrange4(fc)
    for i in range(nh):
        rbuf[i] = r_init
    p0 = st[8]
    p1 = st[9]
    xp = p0 * q1 + p1 * q2
    xbuf[0] = xp
    rd = r_init  # r(0 - T)
    lost = (h0 - xp - rd) <= 0.0
    r = -xp
    if rd - h0 > r:
        r = rd - h0
    rbuf[nh] = r
    for n in range(n_steps):
        o = n + nh
        ib = o + jb
        ic = o + jc
        rdb = wb0 * rbuf[ib - 1] + wb1 * rbuf[ib] + wb2 * rbuf[ib + 1] + wb3 * rbuf[ib + 2]
        rdc = wc0 * rbuf[ic - 1] + wc1 * rbuf[ic] + wc2 * rbuf[ic + 1] + wc3 * rbuf[ic + 2]
        q1, q2, v1, v2 = _rk4_step(st, code, k0, k1, lp, q1, q2, v1, v2, dt,
                                   0.0, 0.0, 0.0, gain, h0, rd, rdb, rdc)
        xp = p0 * q1 + p1 * q2
        xbuf[n + 1] = xp
        if h0 - xp - rdc > 0.0:
            rbuf[o + 1] = -xp
        else:
            lost = True
            rbuf[o + 1] = rdc - h0
        rd = rdc
    return lost


@njit(cache=True, error_model="numpy")
def _half_p2p(x, i0, i1):
    lo = x[i0]
    hi = x[i0]
    for i in range(i0 + 1, i1):
        v = x[i]
        if v < lo:
            lo = v
        if v > hi:
            hi = v
    return 0.5 * (hi - lo)


@njit(cache=True, error_model="numpy")
def _spectrum_row(x, i_end, n_dec, m, row):
    """Block-average x[i_end - n_dec*m : i_end] by m, detrend (least-squares
    line), Hann-window into row[:n_dec], zero the rest. Returns the detrended
    peak-to-peak."""
    i0 = i_end - n_dec * m
    inv_m = 1.0 / m
    st = 0.0
    sy = 0.0
    for j in range(n_dec):
        acc = 0.0
        b = i0 + j * m
        for i in range(m):
            acc += x[b + i]
        y = acc * inv_m
        row[j] = y
        sy += y
    tm = 0.5 * (n_dec - 1)
    ym = sy / n_dec
    stt = 0.0
    for j in range(n_dec):
        t = j - tm
        st += t * (row[j] - ym)
        stt += t * t
    slope = st / stt if stt > 0.0 else 0.0
    lo = np.inf
    hi = -np.inf
    for j in range(n_dec):
        y = row[j] - ym - slope * (j - tm)
        if y < lo:
            lo = y
        if y > hi:
            hi = y
        row[j] = y * (0.5 - 0.5 * math.cos(2.0 * math.pi * (j + 0.5) / n_dec))
    for j in range(n_dec, row.shape[0]):
        row[j] = 0.0
    return hi - lo


@njit(cache=True, error_model="numpy")
def _simulate_block(st, code, k0, k1, lp, gains, h0, delays, nsteps, dt,
                    q0, v0, r_init, r1, r0, n_dec, m_dec, flat_tol,
                    xbuf, rbuf, max_defl, amp, a_first, a_prev, lost, stable, flat, spec):
    for c in range(gains.shape[0]):
        n = nsteps[c]
        d = delays[c]
        lost[c] = _run_cut(st, code, k0, k1, lp, gains[c], h0, d, n, dt,
                           q0[c, 0], q0[c, 1], v0[c, 0], v0[c, 1], r_init[c], xbuf, rbuf)
        if not math.isfinite(xbuf[n]):
            max_defl[c] = np.nan
            amp[c] = np.nan
            a_first[c] = np.nan
            a_prev[c] = np.nan
            stable[c] = False
            flat[c] = True
            for j in range(spec.shape[1]):
                spec[c, j] = 0.0
            continue
        mx = 0.0
        for i in range(n + 1):
            v = abs(xbuf[i])
            if v > mx:
                mx = v
        if not math.isfinite(mx):
            mx = np.nan
        w1 = int(round(d))
        w5 = int(round(5.0 * d))
        af = _half_p2p(xbuf, 0, w1 + 1)
        ae = _half_p2p(xbuf, n - w5, n + 1)
        ap = _half_p2p(xbuf, n - 2 * w5, n - w5 + 1)
        max_defl[c] = mx
        amp[c] = ae
        a_first[c] = af
        a_prev[c] = ap
        # amplitudes at the round-off level of x_P count as zero (a run resting
        # exactly at equilibrium is stable, not "growing" round-off)
        floor = _ROUNDOFF * mx
        af = af if af > floor else 0.0
        ae = ae if ae > floor else 0.0
        ap = ap if ap > floor else 0.0
        unstable = (ae > r1 * af) or ((ae > ap) and (ae > r0 * af))
        stable[c] = not unstable and math.isfinite(mx)
        p2p = _spectrum_row(xbuf, n + 1, n_dec[c], m_dec, spec[c])
        flat[c] = not (p2p > flat_tol * mx)


# ---------------------------------------------------------------------------
# Python-level helpers
# ---------------------------------------------------------------------------
def _structure_tuple(structure) -> tuple:
    a = np.asarray(structure.joint_matrix, dtype=float)
    p = np.asarray(structure.tool_vector, dtype=float)
    mm = np.asarray(structure.mass_matrix, dtype=float)
    b = np.asarray(structure.damping, dtype=float)
    if a.shape != (2, 2) or p.shape != (2,) or mm.shape != (2, 2) or b.shape != (2,):
        raise ValueError("structure: the compiled kernel handles 2 DOFs and 2 joints "
                         f"(got joint_matrix {a.shape}, tool_vector {p.shape}, "
                         f"mass_matrix {mm.shape}, damping {b.shape})")
    mi = np.linalg.inv(mm)
    vals = (mi[0, 0], mi[0, 1], mi[1, 0], mi[1, 1], a[0, 0], a[0, 1], a[1, 0], a[1, 1],
            p[0], p[1], b[0], b[1])
    if not all(math.isfinite(v) for v in vals):
        raise ValueError("structure: non-finite mass, geometry or damping")
    return tuple(float(v) for v in vals)


def _law_args(law):
    code, params = law.kernel
    code = int(code)
    if code not in (KERNEL_LINEAR, KERNEL_HERTZ, KERNEL_PPOLY):
        raise ValueError(f"law: unknown kernel code {code}")
    lp = np.ascontiguousarray(params, dtype=np.float64)
    if lp.size == 0 or not np.all(np.isfinite(lp)):
        raise ValueError("law: kernel parameters must be finite and non-empty")
    k0 = float(lp[0])
    k1 = float(lp[1]) if lp.size > 1 else 0.0
    return code, k0, k1, lp


def _positive(name, value):
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name}={value!r}: must be a positive finite number")
    return v


def static_state(structure, law, tool_force) -> np.ndarray:
    """Static equilibrium q (shape (..., 2)) of the structure under tool X-forces
    (N), from the general static solver of the linearizations
    (``static.solve_static``); where a load has several stable equilibria, the
    one on the branch of the unloaded structure (the lowest branch number)."""
    from .static import solve_static

    f = np.asarray(tool_force, dtype=float)
    loads, inverse = np.unique(f.ravel(), return_inverse=True)
    if np.any(loads < 0):
        raise ValueError("tool_force: the static start needs loads >= 0 N")
    sol = solve_static(structure, law, loads)
    first = np.argmax(~np.isnan(sol.q[..., 0]), axis=0)  # lowest branch present at each load
    q = sol.q[first, np.arange(loads.size)]
    return q[inverse].reshape(f.shape + (2,))


# ---------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------
def simulate_cuts(structure, law, *, ks, direction, feed, speeds_rpm, chip_widths, dt,
                  groove_depth, r1=1.0, r0=1e-6, start="step", kick=1e-7, q_static=None,
                  spectrum_revs=20, spectrum_rate=5000.0, flat_tol=1e-12, block=32):
    """Simulate a flat list of grooving cuts (SPEC 6).

    Parameters (SI): ``ks`` specific cutting force N/m^2; ``direction`` the
    direction factor u (tool X-force = u ks b h); ``feed`` h0 m/rev;
    ``speeds_rpm`` and ``chip_widths`` (m) same-length 1-D arrays, one entry per
    cut; ``dt`` step s; ``groove_depth`` m (n_rev = groove_depth / feed
    revolutions); ``r1``, ``r0`` the stability criterion ratios; ``start``
    "step" or "static"; ``kick`` tool displacement (m) added to the static start;
    ``q_static`` (n_cuts, 2) static states overriding the closed-form ones;
    ``spectrum_revs`` revolutions at the end used for the chatter frequency;
    ``spectrum_rate`` Hz, sampling rate the spectral window is averaged down to;
    ``flat_tol`` relative flatness threshold of the spectral window;
    ``block`` cuts per compiled call.

    Returns a dict of arrays of shape (n_cuts,): ``max_deflection`` m,
    ``amplitude`` m, ``chatter_frequency`` Hz (NaN if flat), ``lost_contact``
    bool, ``stable`` bool, ``a_first`` m, ``a_prev`` m, ``n_steps`` int
    (see ``CUT_OUTPUTS``).
    """
    st = _structure_tuple(structure)
    code, k0, k1, lp = _law_args(law)
    ks = _positive("ks", ks)
    u = float(direction)
    if not math.isfinite(u):
        raise ValueError(f"direction={direction!r}: must be finite")
    h0 = _positive("feed", feed)
    dt = _positive("dt", dt)
    depth = _positive("groove_depth", groove_depth)
    r1 = float(r1)
    r0 = float(r0)
    if not (math.isfinite(r1) and r1 > 0 and math.isfinite(r0) and r0 >= 0):
        raise ValueError(f"r1={r1!r}, r0={r0!r}: need r1 > 0 and r0 >= 0")
    speeds = np.atleast_1d(np.asarray(speeds_rpm, dtype=float))
    widths = np.atleast_1d(np.asarray(chip_widths, dtype=float))
    if speeds.ndim != 1 or speeds.size == 0:
        raise ValueError("speeds_rpm: need a non-empty 1-D array")
    if widths.ndim != 1 or widths.size == 0:
        raise ValueError("chip_widths: need a non-empty 1-D array")
    if speeds.shape != widths.shape:
        raise ValueError(f"speeds_rpm {speeds.shape} and chip_widths {widths.shape}: "
                         "need the same length (one entry per cut)")
    if not np.all(np.isfinite(speeds) & (speeds > 0)):
        raise ValueError("speeds_rpm: must be positive and finite")
    if not np.all(np.isfinite(widths) & (widths >= 0)):
        raise ValueError("chip_widths: must be non-negative and finite")
    delays = 60.0 / speeds / dt
    if delays.min() < _MIN_STEPS_PER_REV:
        raise ValueError(
            f"dt={dt!r}: gives {delays.min():.1f} steps per revolution at {speeds.max():g} rpm, "
            f"need at least {_MIN_STEPS_PER_REV}")
    n_rev = depth / h0
    if n_rev < _MIN_REVS:
        raise ValueError(f"groove_depth={groove_depth!r} / feed={feed!r}: {n_rev:.3g} revolutions, "
                         f"the stability criterion needs at least {_MIN_REVS}")
    if start not in ("step", "static"):
        raise ValueError(f"start={start!r}: allowed are 'step', 'static'")
    spectrum_revs = float(spectrum_revs)
    if not spectrum_revs > 0:
        raise ValueError(f"spectrum_revs={spectrum_revs!r}: must be positive")
    spectrum_rate = _positive("spectrum_rate", spectrum_rate)
    block = int(block)
    if block < 1:
        raise ValueError(f"block={block!r}: must be >= 1")

    n_cuts = speeds.size
    nsteps = np.rint(n_rev * delays).astype(np.int64)
    gains = u * ks * widths
    q0 = np.zeros((n_cuts, 2))
    v0 = np.zeros((n_cuts, 2))
    r_init = np.zeros(n_cuts)
    if start == "static":
        if q_static is None:
            qs = static_state(structure, law, gains * h0)
        else:
            qs = np.asarray(q_static, dtype=float)
            if qs.shape != (n_cuts, 2) or not np.all(np.isfinite(qs)):
                raise ValueError(f"q_static: need a finite ({n_cuts}, 2) array, got {qs.shape}")
        p = np.asarray(structure.tool_vector, dtype=float)
        r_init = -(qs @ p)  # rest: h = h0 - x_P0 - r = h0
        q0 = qs + float(kick) * p / (p @ p)
    q0 = np.ascontiguousarray(q0)

    # spectral windows: whole revolutions, block-averaged by m_dec samples
    m_dec = max(1, int(math.floor(1.0 / (dt * spectrum_rate))))
    revs = np.minimum(spectrum_revs, 0.5 * n_rev)
    n_dec = np.maximum(np.rint(revs * delays / m_dec).astype(np.int64), 8)
    n_dec = np.minimum(n_dec, nsteps // m_dec)
    # each cut is zero-padded to its own length, so that its chatter frequency does not
    # depend on which other cuts share the call
    nfft_cut = 1 << np.ceil(np.log2(2 * n_dec)).astype(np.int64)
    nfft = int(nfft_cut.max())
    fs = 1.0 / (m_dec * dt)

    xbuf = np.empty(int(nsteps.max()) + 1)
    rbuf = np.empty(int(nsteps.max()) + int(math.ceil(delays.max())) + 8)
    out = {
        "max_deflection": np.empty(n_cuts),
        "amplitude": np.empty(n_cuts),
        "chatter_frequency": np.full(n_cuts, np.nan),
        "lost_contact": np.zeros(n_cuts, dtype=np.bool_),
        "stable": np.zeros(n_cuts, dtype=np.bool_),
        "a_first": np.empty(n_cuts),
        "a_prev": np.empty(n_cuts),
        "n_steps": nsteps.copy(),
    }
    flat = np.zeros(n_cuts, dtype=np.bool_)
    spec = np.empty((min(block, n_cuts), nfft))
    for s0 in range(0, n_cuts, block):
        sl = slice(s0, min(s0 + block, n_cuts))
        nb = sl.stop - sl.start
        _simulate_block(st, code, k0, k1, lp, gains[sl], h0, delays[sl], nsteps[sl], dt,
                        q0[sl], v0[sl], r_init[sl], r1, r0, n_dec[sl], m_dec, float(flat_tol),
                        xbuf, rbuf, out["max_deflection"][sl], out["amplitude"][sl],
                        out["a_first"][sl], out["a_prev"][sl], out["lost_contact"][sl],
                        out["stable"][sl], flat[sl], spec[:nb])
        for n_f in np.unique(nfft_cut[sl]):
            rows = np.flatnonzero(nfft_cut[sl] == n_f)
            out["chatter_frequency"][s0 + rows] = _peak_frequency(spec[rows, :n_f], fs, flat[s0 + rows])
    return out


def _peak_frequency(rows: np.ndarray, fs: float, flat: np.ndarray) -> np.ndarray:
    """Dominant peak (Hz) of each zero-padded, windowed row, refined by a
    parabola through the log magnitudes of the peak bin and its neighbours."""
    mag = np.abs(np.fft.rfft(rows, axis=1))
    mag[:, 0] = 0.0  # DC (already detrended)
    k = np.argmax(mag[:, 1:-1], axis=1) + 1
    idx = np.arange(rows.shape[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        lm = np.log(mag[idx, k - 1])
        l0 = np.log(mag[idx, k])
        lq = np.log(mag[idx, k + 1])
        den = lm - 2.0 * l0 + lq
        delta = np.where(np.isfinite(den) & (den < 0), 0.5 * (lm - lq) / den, 0.0)
    delta = np.clip(np.nan_to_num(delta), -0.5, 0.5)
    f = (k + delta) * fs / rows.shape[1]
    return np.where(flat, np.nan, f)


@njit(cache=True, error_model="numpy")
def _free_run(st, code, k0, k1, lp, q1, q2, v1, v2, dt, n_steps, force, q_out, v_out):
    q_out[0, 0] = q1
    q_out[0, 1] = q2
    v_out[0, 0] = v1
    v_out[0, 1] = v2
    nf = force.shape[0]
    for n in range(n_steps):
        fa = force[n] if n < nf else force[nf - 1]
        fc = force[n + 1] if n + 1 < nf else force[nf - 1]
        q1, q2, v1, v2 = _rk4_step(st, code, k0, k1, lp, q1, q2, v1, v2, dt,
                                   fa, 0.5 * (fa + fc), fc, 0.0, 0.0, 0.0, 0.0, 0.0)
        q_out[n + 1, 0] = q1
        q_out[n + 1, 1] = q2
        v_out[n + 1, 0] = v1
        v_out[n + 1, 1] = v2


def free_response(structure, law, *, q0, v0, dt, n_steps, force=None):
    """Integrate the nonlinear structure without cutting (same RK4 core).

    ``q0``, ``v0`` initial q = [x, theta] (m, rad) and q' (m/s, rad/s); ``dt`` s;
    ``n_steps`` steps; ``force`` optional tool X-force samples (N) at t_k = k dt,
    k = 0..n_steps-1 (or n_steps+1 samples), linearly interpolated within a
    step, the last sample held beyond the array.

    Returns a dict: ``time`` (n_steps+1,) s, ``x_p`` (n_steps+1,) m tool
    deflection, ``q`` (n_steps+1, 2), ``qdot`` (n_steps+1, 2).
    """
    st = _structure_tuple(structure)
    code, k0, k1, lp = _law_args(law)
    dt = _positive("dt", dt)
    if int(n_steps) != n_steps or n_steps < 1:
        raise ValueError(f"n_steps={n_steps!r}: must be a positive integer")
    n_steps = int(n_steps)
    q0 = np.asarray(q0, dtype=float)
    v0 = np.asarray(v0, dtype=float)
    if q0.shape != (2,) or not np.all(np.isfinite(q0)):
        raise ValueError(f"q0: need 2 finite values, got shape {q0.shape}")
    if v0.shape != (2,) or not np.all(np.isfinite(v0)):
        raise ValueError(f"v0: need 2 finite values, got shape {v0.shape}")
    if force is None:
        f = np.zeros(1)
    else:
        f = np.ascontiguousarray(force, dtype=np.float64)
        if f.ndim != 1 or f.size not in (n_steps, n_steps + 1):
            raise ValueError(f"force: need {n_steps} or {n_steps + 1} samples, got shape {f.shape}")
        if not np.all(np.isfinite(f)):
            raise ValueError("force: must be finite")
    q = np.empty((n_steps + 1, 2))
    v = np.empty((n_steps + 1, 2))
    _free_run(st, code, k0, k1, lp, q0[0], q0[1], v0[0], v0[1], dt, n_steps, f, q, v)
    p = np.asarray(structure.tool_vector, dtype=float)
    return {"time": np.arange(n_steps + 1) * dt, "x_p": q @ p, "q": q, "qdot": v}
