"""One grooving cut in the time domain: the problem, the outputs and their
criterion, and the two engines that integrate it (docs/model.md, section 7
"Nonlinear time-domain model"). Pure functions, SI units.

Model
-----
The structure is any 2-DOF, 2-joint structure (``integrator``). Cutting force
on the structure at the tool, in +X::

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
``start="step"`` (the paper's): q = q' = 0, smooth surface (r = 0 on [-T, 0)),
full nominal chip at t = 0; the step load is the perturbation.
``start="static"``: the static equilibrium of the nominal load ``F0 = u Ks b
h0`` (the general static solver, the unloaded slide's branch, or ``q_static``
passed in), history r = -x_P0 (so h = h0 at rest), plus a tool displacement
kick of ``kick`` m (q += kick p / |p|^2).

Per-cut outputs
---------------
- ``max_deflection``: max |x_P| over the run (m).
- ``amplitude``: half peak-to-peak of x_P over the last 5 revolutions (m) (= A_end).
- ``chatter_frequency``: dominant spectral peak (Hz) of x_P over the last
  ``spectrum_revs`` (default 20, at most half the run) whole revolutions,
  block-averaged down to about ``spectrum_rate`` (default 5 kHz), linearly
  detrended, Hann-windowed, zero-padded to at least twice its length (each cut
  to its own length), peak refined by parabolic interpolation of the log
  magnitude. NaN when the detrended window is flat (peak-to-peak <=
  ``flat_tol`` * max_deflection).
- ``lost_contact``: h <= 0 at any step.
- ``stable``: A = half peak-to-peak of x_P over a window, A_first over the
  first revolution, A_end over the last 5 revolutions, A_prev over the 5
  before: unstable when A_end > r1 A_first, or when A_end > A_prev and A_end >
  r0 A_first. Window amplitudes below 1e-13 max_deflection (round-off of x_P)
  count as zero for the verdict, so a run resting exactly at equilibrium is
  stable. A run that produced a non-finite value is unstable with NaN outputs.

Engines
-------
``simulate_cuts(..., engine="lanes")`` (the default) integrates the cuts in
SIMD lockstep (``lanes``); ``engine="scalar"`` one cut at a time (below): the
reference the lane engine is bit-identical to, kept for the tests and the
benchmarks' ratios. Both take the same ``CutProblem`` (``prepare``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .integrator import lagrange4, positive, rk4_step, static_state, structure_tuple
from .jit import njit
from .kernel_laws import law_args
from .peaks import bin_offset
from .simd import always_inline

#: names, units and meaning of the arrays ``simulate_cuts`` returns
CUT_OUTPUTS = {
    "max_deflection": ("m", "max |x_P| over the run"),
    "amplitude": ("m", "half peak-to-peak of x_P over the last 5 revolutions"),
    "chatter_frequency": ("Hz", "dominant spectral peak of x_P at the end of the run"),
    "lost_contact": ("1", "chip thickness <= 0 at some step"),
    "stable": ("1", "stable verdict of the criterion (docs/model.md section 7)"),
    "a_first": ("m", "half peak-to-peak of x_P over the first revolution"),
    "a_prev": ("m", "half peak-to-peak of x_P over revolutions -10..-5"),
    "n_steps": ("1", "integration steps of the run"),
}

_MIN_STEPS_PER_REV = 20
_MIN_REVS = 11  # first revolution + the two 5-revolution windows
#: amplitudes below this fraction of max |x_P| are round-off for the verdict
_ROUNDOFF = 1e-13



@njit(cache=True, error_model="numpy")
def criterion(mx, af, ae, ap, r1, r0):
    """The stability verdict of a cut from max |x_P| and the half peak-to-peak
    amplitudes of its first revolution (af), its last 5 (ae) and the 5 before
    (ap): unstable when ae > r1 af, or ae > ap and ae > r0 af. Amplitudes at
    the round-off level of x_P count as zero (a run resting exactly at
    equilibrium is stable, not "growing" round-off); a non-finite run is
    unstable. Both engines judge with it."""
    always_inline()
    floor = _ROUNDOFF * mx
    af = af if af > floor else 0.0
    ae = ae if ae > floor else 0.0
    ap = ap if ap > floor else 0.0
    unstable = (ae > r1 * af) or ((ae > ap) and (ae > r0 * af))
    return not unstable and math.isfinite(mx)


# ---------------------------------------------------------------------------
# the scalar engine (the reference)
# ---------------------------------------------------------------------------
@njit(cache=True, error_model="numpy")
def _run_cut(st, code, k0, k1, lp, gain, h0, delay, n_steps, dt,
             q1, q2, v1, v2, r_init, xbuf, rbuf):
    """Integrate one cut; x_P samples into xbuf[0 : n_steps + 1]. ``delay`` = T/dt
    (> 3). rbuf holds r at index n + nh for step n; below nh the history
    ``r_init`` (column 0: r(-T); the others, if any, r at the steps -n_hist..-1
    before t = 0, else r(-T) throughout). Returns lost_contact."""
    nh = int(math.ceil(delay)) + 3
    # stencil of the delayed time at stage c: node offsets j-1..j+2 from step n
    jb = int(math.floor(0.5 - delay))
    fb = (0.5 - delay) - jb
    jc = int(math.floor(1.0 - delay))
    fc = (1.0 - delay) - jc
    wb0, wb1, wb2, wb3 = lagrange4(fb)
    wc0, wc1, wc2, wc3 = lagrange4(fc)
    n_hist = r_init.shape[0] - 1
    for i in range(nh):
        rbuf[i] = r_init[0] if n_hist == 0 else r_init[1 + n_hist - nh + i]
    p0 = st[8]
    p1 = st[9]
    xp = p0 * q1 + p1 * q2
    xbuf[0] = xp
    rd = r_init[0]  # r(0 - T)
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
        q1, q2, v1, v2 = rk4_step(st, code, k0, k1, lp, q1, q2, v1, v2, dt,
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
        stable[c] = criterion(mx, af, ae, ap, r1, r0)
        p2p = _spectrum_row(xbuf, n + 1, n_dec[c], m_dec, spec[c])
        flat[c] = not (p2p > flat_tol * mx)



# ---------------------------------------------------------------------------
# the problem and the public API
# ---------------------------------------------------------------------------
@dataclass
class CutProblem:
    """A list of cuts ready to integrate: everything both engines share (SI)."""

    st: tuple  # the structure (integrator.structure_tuple)
    code: int  # the joint law (kernel_laws) ...
    k0: float
    k1: float
    lp: np.ndarray
    h0: float  # feed, m/rev
    dt: float
    r1: float
    r0: float
    flat_tol: float
    delays: np.ndarray  # T / dt per cut
    nsteps: np.ndarray  # integration steps per cut
    gains: np.ndarray  # u Ks b per cut, N/m
    q0: np.ndarray  # (n_cuts, 2) start
    r_init: np.ndarray  # (n_cuts, 1 + n_hist): r(-T), then the surface before t = 0 (n_hist >= 0)
    m_dec: int  # spectral block-averaging
    n_dec: np.ndarray  # spectral window length per cut
    nfft_cut: np.ndarray  # FFT length per cut
    fs: float  # sampling rate of the spectral window, Hz

    @property
    def n_cuts(self) -> int:
        return int(self.nsteps.size)


def prepare(structure, law, *, ks, direction, feed, speeds_rpm, chip_widths, dt, groove_depth, r1=1.0,
            r0=1e-6, start="step", kick=1e-7, q_static=None, spectrum_revs=20, spectrum_rate=5000.0,
            flat_tol=1e-12, surface=None) -> CutProblem:
    """Check the arguments of ``simulate_cuts`` and derive the per-cut arrays."""
    st = structure_tuple(structure)
    code, k0, k1, lp = law_args(law)
    ks = positive("ks", ks)
    u = float(direction)
    if not math.isfinite(u):
        raise ValueError(f"direction={direction!r}: must be finite")
    h0 = positive("feed", feed)
    dt = positive("dt", dt)
    depth = positive("groove_depth", groove_depth)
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
    spectrum_rate = positive("spectrum_rate", spectrum_rate)

    n_cuts = speeds.size
    nsteps = np.rint(n_rev * delays).astype(np.int64)
    gains = u * ks * widths
    q0 = np.zeros((n_cuts, 2))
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
    r_init = r_init[:, None]
    if surface is not None:  # the surface the previous revolution left, r(t) for t < 0
        if start != "static":
            raise ValueError("surface: a surface history goes with start='static' (the tool at rest on it)")
        hist = np.asarray(surface, dtype=float)
        n_need = int(math.ceil(delays.max())) + 3
        if hist.ndim != 2 or hist.shape[0] != n_cuts or hist.shape[1] < n_need or not np.all(np.isfinite(hist)):
            raise ValueError(f"surface: need a finite ({n_cuts}, >= {n_need}) array of r at the steps before "
                             f"t = 0, got {hist.shape}")
        r_init = np.ascontiguousarray(np.concatenate([delayed(hist, delays), hist], axis=1))

    # spectral windows: whole revolutions, block-averaged by m_dec samples
    m_dec = max(1, int(math.floor(1.0 / (dt * spectrum_rate))))
    revs = np.minimum(spectrum_revs, 0.5 * n_rev)
    n_dec = np.maximum(np.rint(revs * delays / m_dec).astype(np.int64), 8)
    n_dec = np.minimum(n_dec, nsteps // m_dec)
    # each cut is zero-padded to its own length, so that its chatter frequency does not
    # depend on which other cuts share the call
    nfft_cut = 1 << np.ceil(np.log2(2 * n_dec)).astype(np.int64)
    return CutProblem(st=st, code=code, k0=k0, k1=k1, lp=lp, h0=h0, dt=dt, r1=r1, r0=r0,
                      flat_tol=float(flat_tol), delays=delays, nsteps=nsteps, gains=gains, q0=q0,
                      r_init=r_init, m_dec=m_dec, n_dec=n_dec, nfft_cut=nfft_cut, fs=1.0 / (m_dec * dt))


def delayed(hist: np.ndarray, delays: np.ndarray) -> np.ndarray:
    """r(-T) per cut from the samples of r before t = 0 (the last column at
    t = -dt), by the cubic Lagrange stencil the integrators use: (n_cuts, 1)."""
    n_hist = hist.shape[1]
    j = np.floor(-delays).astype(np.int64)  # r(-T) lies between the steps j and j + 1
    f = -delays - j
    w = np.stack([-f * (f - 1.0) * (f - 2.0) / 6.0, (f + 1.0) * (f - 1.0) * (f - 2.0) / 2.0,
                  -(f + 1.0) * f * (f - 2.0) / 2.0, (f + 1.0) * f * (f - 1.0) / 6.0], axis=1)
    rows = np.arange(hist.shape[0])[:, None]
    cols = n_hist + j[:, None] + np.arange(-1, 3)[None, :]  # steps j-1..j+2 (all < 0: T >= 20 dt)
    return (w * hist[rows, cols]).sum(axis=1)[:, None]


def empty_outputs(prob: CutProblem) -> dict:
    n = prob.n_cuts
    return {"max_deflection": np.empty(n), "amplitude": np.empty(n), "chatter_frequency": np.full(n, np.nan),
            "lost_contact": np.zeros(n, dtype=np.bool_), "stable": np.zeros(n, dtype=np.bool_),
            "a_first": np.empty(n), "a_prev": np.empty(n), "n_steps": prob.nsteps.copy()}


def simulate_cuts(structure, law, *, ks, direction, feed, speeds_rpm, chip_widths, dt,
                  groove_depth, r1=1.0, r0=1e-6, start="step", kick=1e-7, q_static=None,
                  spectrum_revs=20, spectrum_rate=5000.0, flat_tol=1e-12, engine="lanes",
                  early_stop=False, block=32, surface=None, kernels=None, tally=None):
    """Simulate a flat list of grooving cuts.

    Parameters (SI): ``ks`` specific cutting force N/m^2; ``direction`` the
    direction factor u (tool X-force = u ks b h); ``feed`` h0 m/rev;
    ``speeds_rpm`` and ``chip_widths`` (m) same-length 1-D arrays, one entry per
    cut, in any order; ``dt`` step s; ``groove_depth`` m (n_rev = groove_depth /
    feed revolutions); ``r1``, ``r0`` the stability criterion ratios; ``start``
    "step" or "static"; ``kick`` tool displacement (m) added to the static
    start; ``q_static`` (n_cuts, 2) static states overriding the solver's;
    ``spectrum_revs`` revolutions at the end used for the chatter frequency;
    ``spectrum_rate`` Hz, sampling rate the spectral window is averaged down
    to; ``flat_tol`` relative flatness threshold of the spectral window;
    ``engine`` "lanes" (SIMD lockstep) or "scalar" (the reference, one cut at a
    time, ``block`` cuts per compiled call); ``early_stop`` (lanes only): end
    the cuts decided unstable early (``lanes``, "Early decisions");
    ``surface`` (n_cuts, n_hist) with start "static": the surface r left by the
    previous revolution at the steps ``k - n_hist``, k = 0..n_hist-1, before
    t = 0 (n_hist >= T/dt + 3), e.g. a waviness (``physics.robust.waviness``),
    instead of the smooth rest surface. ``kernels`` (lanes only): the lane
    kernels compiled ahead of time to use (``lanes.run_lanes``); ``tally``
    (lanes only): an int64 array to which the run adds its counts of fast,
    missed, window and redone steps of the tabulated law (``lanes.run_lanes``).

    Returns a dict of arrays of shape (n_cuts,): ``max_deflection`` m,
    ``amplitude`` m, ``chatter_frequency`` Hz (NaN if flat), ``lost_contact``
    bool, ``stable`` bool, ``a_first`` m, ``a_prev`` m, ``n_steps`` int
    (see ``CUT_OUTPUTS``); the two engines give the same bits.
    """
    if int(block) < 1:
        raise ValueError(f"block={block!r}: must be >= 1")
    if engine not in ("lanes", "scalar"):  # checked before the work of prepare (static equilibria)
        raise ValueError(f"engine={engine!r}: allowed are 'lanes', 'scalar'")
    if engine == "scalar" and early_stop:
        raise ValueError("early_stop: only the lane engine stops early")
    if engine == "scalar" and tally is not None:
        raise ValueError("tally: only the lane engine counts its steps (engine='lanes')")
    if tally is not None:
        from .lanes import check_tally

        check_tally(tally)
    prob = prepare(structure, law, ks=ks, direction=direction, feed=feed, speeds_rpm=speeds_rpm,
                   chip_widths=chip_widths, dt=dt, groove_depth=groove_depth, r1=r1, r0=r0, start=start,
                   kick=kick, q_static=q_static, spectrum_revs=spectrum_revs, spectrum_rate=spectrum_rate,
                   flat_tol=flat_tol, surface=surface)
    if engine == "lanes":
        from .lanes import run_lanes

        return run_lanes(prob, early_stop=bool(early_stop), kernels=kernels, tally=tally)
    return run_scalar(prob, int(block))


def run_scalar(prob: CutProblem, block: int = 32) -> dict:
    """The reference engine: one cut at a time, ``block`` cuts per compiled call."""
    if block < 1:
        raise ValueError(f"block={block!r}: must be >= 1")
    n_cuts = prob.n_cuts
    nsteps, delays = prob.nsteps, prob.delays
    nfft = int(prob.nfft_cut.max())
    xbuf = np.empty(int(nsteps.max()) + 1)
    rbuf = np.empty(int(nsteps.max()) + int(math.ceil(delays.max())) + 8)
    out = empty_outputs(prob)
    v0 = np.zeros((n_cuts, 2))
    flat = np.zeros(n_cuts, dtype=np.bool_)
    spec = np.empty((min(block, n_cuts), nfft))
    for s0 in range(0, n_cuts, block):
        sl = slice(s0, min(s0 + block, n_cuts))
        nb = sl.stop - sl.start
        _simulate_block(prob.st, prob.code, prob.k0, prob.k1, prob.lp, prob.gains[sl], prob.h0, delays[sl],
                        nsteps[sl], prob.dt, prob.q0[sl], v0[sl], prob.r_init[sl], prob.r1, prob.r0,
                        prob.n_dec[sl], prob.m_dec, prob.flat_tol, xbuf, rbuf, out["max_deflection"][sl],
                        out["amplitude"][sl], out["a_first"][sl], out["a_prev"][sl], out["lost_contact"][sl],
                        out["stable"][sl], flat[sl], spec[:nb])
        for n_f in np.unique(prob.nfft_cut[sl]):
            rows = np.flatnonzero(prob.nfft_cut[sl] == n_f)
            out["chatter_frequency"][s0 + rows] = peak_frequency(spec[rows, :n_f], prob.fs, flat[s0 + rows])
    return out


def peak_frequency(rows: np.ndarray, fs: float, flat: np.ndarray) -> np.ndarray:
    """Dominant peak (Hz) of each zero-padded, windowed row, refined by a
    parabola through the log magnitudes of the peak bin and its neighbours."""
    mag = np.abs(np.fft.rfft(rows, axis=1))
    mag[:, 0] = 0.0  # DC (already detrended)
    k = np.argmax(mag[:, 1:-1], axis=1) + 1
    idx = np.arange(rows.shape[0])
    delta = bin_offset(mag[idx, k - 1], mag[idx, k], mag[idx, k + 1])
    f = (k + delta) * fs / rows.shape[1]
    return np.where(flat, np.nan, f)

