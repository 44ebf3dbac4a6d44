"""Lane engine: the time-domain chatter simulation of ``cut.simulate_cuts``
with cuts integrated in SIMD lockstep, bit-identical to the scalar engine.

Same model, same arguments, same outputs bit for bit (see ``cut`` for the
model, the starts and the outputs). Entry point: ``run_lanes``.

Lanes
-----
A *group* of ``LANES`` (16) cuts is integrated together: one pass of the step
loop advances every lane by one RK4 step, and the loops over the lanes have a
compile-time trip count and no branches (the contact test ``h > 0``, the
clamps ``max(., 0)`` of the Hertz law, the window updates are selects), so
LLVM vectorizes them: 2 vectors of 8 doubles with AVX-512 (the kernels ask
for 512-bit vectors, see ``simd.vector_hints``), 4 of 4 with AVX2.

Cuts are grouped by spindle speed: ``run_lanes`` sorts them by
delay ``T/dt`` and cuts the sorted list into groups of ``LANES``, so a group
holds the cuts of one speed, or at a speed boundary the last cuts of one speed
and the first of the next (one delay per lane; the group runs to its largest
step count and each lane's outputs stop at its own). Only the last group is
padded with copies of a cut, whose results are discarded; no group is padded
per speed (91 chip widths per speed would waste 5 lanes of 96).

Layout
------
- ``S``: per-lane state and parameters, one row of ``LANES`` doubles per
  quantity (q, q', gain, delayed surface, Lagrange weights, window bounds and
  running min / max, lost contact, max |x_P|, joint-law intervals), in one
  flat array indexed ``row * LANES + lane`` with compile-time row numbers, so
  the lane loops touch one base pointer at constant offsets.
- ``R``: the surface memory r, a ring buffer ``R[slot * LANES + lane]`` of a
  power-of-two number of slots > steps per revolution + 3 (L1/L2 resident).
  Lane l keeps r(step m) in slot ``m + OFF[l]`` with ``OFF[l] = 1 - jb_l``
  (``jb_l = floor(1/2 - T_l/dt)`` its stencil offset), so that at step n the
  4-point stencils of *every* lane are the same slots n..n+3 (t + dt/2) and
  n..n+4 (t + dt, one slot later where ``floor(1 - T/dt) = jb + 1``): whole
  vector loads, no gathers. The new r of a step goes to one slot per lane (one
  vector store when the group has one speed, 16 scalar stores otherwise).
- ``X``: x_P of every lane over the union of the lanes' last spectral
  windows; max |x_P| and the half peak-to-peak of the three criterion windows
  are updated on the fly with per-lane bounds.

Bit-identity
------------
Each lane evaluates exactly the scalar expressions of ``cut._run_cut``,
``_rk4_step``, ``_accel``, ``_cut_force`` and ``_law_force`` in their order
(including ``0.0 + force``, the products with zero entries of the inverse
mass matrix, the left-to-right Lagrange sums, the ``d <= x_first`` /
``d >= x_last`` tests of the tabulated law); the weights and window bounds are
computed by the same compiled expressions. Numba compiles without
``fastmath``, so LLVM neither reassociates nor contracts a*b + c into an FMA
(there is no ``vfmadd`` in the kernels); IEEE add, sub, mul, div and sqrt are
correctly rounded in vector and scalar form alike, and a select yields what
the scalar branch yields. The running window extrema use the comparisons of
``cut._half_p2p`` in the same sample order. The spectral window repeats
``cut._spectrum_row`` per lane (sums in the scalar order, vectorized over
the lanes that share a window; the Hann window is precomputed by the same
expression and libm ``cos``); the verdict repeats ``cut._simulate_block``
and the peak is ``cut.peak_frequency``, each cut zero-padded to its own
length.

The tabulated (piecewise-cubic) law needs the interval of each deflection;
the scalar code bisects. A lane keeps, per joint, the interval of its previous
evaluation, its bounds and its 4 coefficients. Each half of a group (a
*block* of ``BLOCK`` = 8 lanes, one zmm) decides on its own. A block's step
is first tried on these intervals with the kept coefficients
(``PPOLY_STAY``: no table reads), checking the bracket
``x_i <= d < x_(i+1)`` at every stage; if every lane of the block passes,
that is the step (the interval that passes is unique, so it is the one
bisection finds, and its coefficients are the table's). Otherwise the
block's step is done again from the state kept before it (``PPOLY``), on a
*window* of three consecutive intervals per lane and joint: the kept one
and the next two in the direction the deflection moves at the start of the
step (shifted inwards at the ends of the table; the linear extensions
beyond the table are two more intervals). Each evaluation chooses its
interval among the three by two comparisons, and checks the bracket. That
window step is ``window.window_step``, written as vector code: where, per
joint, the 8 lanes' windows lie among 16 (or 32) consecutive table rows
(88 % of the window steps on bench_kernel's slice from the step start) it
steps the block itself, each evaluation looking its interval's coefficients
up in registers (``vpermt2pd``); otherwise it writes each lane's window
(bounds and coefficients) to rows of ``S`` and the block is stepped by the
lane loops, which choose among the three by selects. And the block's next
try of the fast step waits 1, 2, 4, ... up to ``_STAY_WAIT`` steps (a chattering block leaves its intervals at most
steps). A lane whose deflection left its window within the step (moved by
three intervals or more ahead, violent chatter, or, in under 0.1 % of
these, by one against the direction it started in; 0.84 % of the
lane-steps on bench_kernel's slice of the paper grid with a 1 um table from
the step start at feed 0.04 mm/rev, 1.2 % at 0.16, 0.40 % from the static
start at 0.04) fails that check too, and its step is redone in scalar form
with the scalar law from the state kept before the step. On that slice the fast step is taken in
56 % of the block steps from the step start and in 78 % from the static
start.

The window depends on the interval and the direction at the start of the
step only, so its reads are not on the chain of dependent operations from
stage to stage. The form before it (until 2026-12-21) read at every stage
the row its previous stage's interval pointed to, so each of the 8
evaluations of a step waited for an index extraction and a load; and it
decided for the whole group of 16. Window and blocks together made the
tabulated law's kernel 1.2x faster from the step start and 1.08x from the
static start, in one process alternating with the old kernel
(``benchmarks/bench_ab.py``; docs/speed.md); a window of four intervals
(fewer scalar redos) was slower, its registers spill. The window is
three consecutive table rows, one index per lane and joint (a second
change of 2026-12-21): the form before it read the two rows ahead by
direction and put them and the kept interval in increasing order by
selects; this one is simpler and 1.00-1.07x as fast. Since the ninth
session (docs/speed.md) the window step is ``window.window_step``'s vector
code: 1.10-1.12x as fast from the step start. The blocks' step is written
out in the kernel, not a function: numba increfs a function's array
arguments at every call.

Machine code
------------
On AVX-512 the step loop is vectorized 8 doubles wide (zmm): 16 ``vsqrtpd``
per 8 lanes for the Hertz law (2 joints x 2 rows x 4 stages), no ``vfmadd``
(checked with ``dispatcher.inspect_asm``). A tabulated-law step with table
reads looks each evaluation's 5 values (a, b, c, e, origin) up with
``vpermt2pd`` from the 16 or 32 table rows that hold the block's windows
(``window.window_step``), a fast step reads none. A window that the lane
loops step is 32 table entries per lane (per joint the window's 4 bounds
and 12 coefficients), looked up by permutes in a table of up to 64 rows;
in longer tables, or without AVX-512, they are scalar loads inserted into
the vectors rather than ``vgatherqpd``, which are microcoded and slower
(the kernels are compiled with LLVM's ``prefer-no-gather``,
``simd.vector_hints``). The Hertz
kernel is bound by the divider: 16 square roots per step at about 0.9 ns per
zmm element on the development machine, i.e. about 14.4 ns per step; the
kernel runs within a few per cent of that.

Compiling
---------
One kernel per joint law and ``early_stop`` (``kernel_of``), each compiled
the first time it is used (a first run compiles the one it runs). They come
from one source, the closure ``_kernel(code, early)``: ``code`` and ``early``
are its constants, so numba prunes the other laws' branches and early_stop's
bookkeeping before typing anything (an argument's literal value is not
pruned). Each kernel has its own name (``_groups_hertz``,
``_groups_hertz_early``, ...), a module attribute, and so its own index
file in numba's cache: numba saves an index without a lock, and two
processes saving two kernels to one file at once could file one's machine
code under the other's key. The
functions a kernel calls are typed once per law code: a variable numba first
sees as a literal (``n = 0`` before a loop makes it int64) would type its
callee a second time. Numba's ``inline="always"`` is not used: it
deep-copies the callee's IR, and LLVM inlines the helpers anyway
(``simd.always_inline``). The inner functions have no Python or C entry
points (``_INNER``). A cold JIT build of the Hertz kernel, old and new
code alternating: 14.3-15.7 s before these changes, 8.7-8.8 s after them
(docs/speed.md).

Early decisions
---------------
``early_stop=True`` ends a group before its last revolution once every lane
in it is *decided unstable* (or through its own run). Stated bound: a lane is
decided after 5 consecutive revolutions (of round(T/dt) steps, after the
first one) in each of which the tool lost contact and the half peak-to-peak
of x_P exceeded 2 r1 A_first; the engine assumes such a chatter vibration
keeps an amplitude above r1 A_first to the end of the run, i.e. that the
scalar criterion would say unstable (A_end > r1 A_first). This is an
empirical bound, not a proof; on the paper grids (feeds 0.04 and 0.16 mm/rev,
step and static starts) it changes no verdict. Stable verdicts are never
decided early. For cuts ended early: ``stable`` False and ``lost_contact``
True (as the full run), ``a_first`` identical, ``n_steps`` the steps
integrated, ``max_deflection`` the max up to then, ``amplitude`` the half
peak-to-peak over the qualifying revolutions, ``a_prev`` and
``chatter_frequency`` NaN. Every other cut keeps all outputs bit for bit.
"""
from __future__ import annotations

import math

import numpy as np

from .cut import CutProblem, criterion, empty_outputs, peak_frequency
from .integrator import lagrange4
from .jit import njit
from .kernel_laws import CODES, LANE_IDX as _IDX, NO_WINDOW, PPOLY, PPOLY_BISECT, PPOLY_STAY, lane_force, lane_table
from .simd import always_inline, vector_hints
from .window import columns as window_columns, window_step

__all__ = ["run_lanes", "LANES", "BLOCK", "TALLY"]

#: cuts integrated in lockstep (a compile-time constant of the kernels)
LANES = 16
_L = LANES
_C = 1  # ring slot of r(step 0 + jb) (see the module docstring)

_JIT = dict(cache=True, nogil=True, error_model="numpy", boundscheck=False)
#: the functions the kernels call (never called from Python): without numba's
#: Python and C entry points, which each compile would build and cache in vain
_INNER = dict(_JIT, no_cpython_wrapper=True, no_cfunc_wrapper=True)


# rows of the lane state S (each LANES doubles)
_Q1, _Q2, _V1, _V2 = 0, 1, 2, 3              # state
_N1, _N2, _N3, _N4 = 4, 5, 6, 7              # state after the step (tabulated law)
_GAIN, _RD, _RDB, _RDC, _RNEW = 8, 9, 10, 11, 12  # gain, delayed surface, new r
_LO1, _XL1, _XH1, _LO2, _XL2, _XH2, _OK = 13, 14, 15, 16, 17, 18, 19  # law intervals
_LOST, _MX, _XP, _XF = 20, 21, 22, 23        # lost contact, max |x_P|, x_P now, at the end
_AFL, _AFH, _APL, _APH, _AEL, _AEH = 24, 25, 26, 27, 28, 29  # window min / max
_WB0, _WB1, _WB2, _WB3, _WC0, _WC1, _WC2, _WC3, _SH = 30, 31, 32, 33, 34, 35, 36, 37, 38
_NL, _W1, _IAP, _IAE = 39, 40, 41, 42        # per-lane sample bounds (as doubles)
_ACC, _SY, _YM, _ST, _P2P, _DONE = 43, 44, 45, 46, 47, 48  # spectral windows
_CUT, _PH, _RLO, _RHI, _RLOST, _NG, _THR, _QLO, _QHI, _DEC = 49, 50, 51, 52, 53, 54, 55, 56, 57, 58  # early stop
_CF1, _CF2 = 59, 64                          # coefficients of the law intervals (5 rows each)
_WF = 69                                     # first interval of each joint's window (2 rows)
_WIN = 71                                    # each joint's window (window.window_step: 16 rows each)
_NROWS = 103
#: early stop: a lane is decided unstable after this many consecutive revolutions
#: with lost contact and half peak-to-peak > _EARLY_GAIN * r1 * A_first
_EARLY_REVS = 5
_EARLY_GAIN = 2.0
#: tabulated law: after a fast step in which a lane left its interval, the block's
#: next try waits 1, 2, 4, ... up to this many steps (a block that chatters tries rarely)
_STAY_WAIT = 16
#: tabulated law: lanes that try the fast step together, the two halves of a group
#: (one zmm of 8 doubles each; they decide apart, and 8 lanes at a time keep the
#: windows in registers)
BLOCK = LANES // 2
#: the kernels' ``tally`` (tabulated law; zeros for the others): block steps
#: taken as fast steps, fast steps tried and missed (then taken as window
#: steps), block steps taken as window steps, lane steps redone by bisection,
#: window steps done as vector code (window.window_step); the kernels'
#: indices into it follow from these names
TALLY = ("fast", "missed", "window", "redone", "vector")
_T_FAST, _T_MISS, _T_WINDOW, _T_REDO, _T_VECTOR = range(len(TALLY))
#: groups per compiled call of run_lanes (their spectral rows go to one FFT)
_PER_CALL = 32
#: the ``win`` of lane_force for the laws and forms that have none (two joints)
_NO_WINDOW = (NO_WINDOW, NO_WINDOW)


# ---------------------------------------------------------------------------
# per-lane arithmetic: the scalar engine's expressions (cut, integrator, kernel_laws), in their order
# ---------------------------------------------------------------------------
@njit(**_INNER)
def _accel(st, code, k0, k1, tab, pc, q1, q2, v1, v2, force, j1, win):
    always_inline()
    lo1, xl1, xh1, lo2, xl2, xh2, ok, cf1, cf2 = j1
    d1 = st[4] * q1 + st[5] * q2
    d2 = st[6] * q1 + st[7] * q2
    F1, lo1, xl1, xh1, ok1, cf1 = lane_force(code, k0, k1, tab, pc, d1, lo1, xl1, xh1, cf1, win[0])
    F2, lo2, xl2, xh2, ok2, cf2 = lane_force(code, k0, k1, tab, pc, d2, lo2, xl2, xh2, cf2, win[1])
    f1 = F1 + st[10] * (st[4] * v1 + st[5] * v2)
    f2 = F2 + st[11] * (st[6] * v1 + st[7] * v2)
    g1 = st[8] * force - (st[4] * f1 + st[6] * f2)
    g2 = st[9] * force - (st[5] * f1 + st[7] * f2)
    return (st[0] * g1 + st[1] * g2, st[2] * g1 + st[3] * g2,
            (lo1, xl1, xh1, lo2, xl2, xh2, ok & ok1 & ok2, cf1, cf2))


@njit(**_INNER)
def _cut_force(st, gain, h0, q1, q2, rdel):
    always_inline()
    h = h0 - (st[8] * q1 + st[9] * q2) - rdel
    f = gain * h
    if not h > 0.0:
        f = 0.0
    return f


@njit(**_INNER)
def _step(st, code, k0, k1, tab, pc, q1, q2, v1, v2, dt, gain, h0, ra, rb, rc, j, win):
    """One RK4 step of one lane (integrator.rk4_step without external force);
    j = the law intervals (lo1, xl1, xh1, lo2, xl2, xh2, verified, their
    coefficients cf1, cf2)."""
    always_inline()
    hdt = 0.5 * dt
    a1, a2, j = _accel(st, code, k0, k1, tab, pc, q1, q2, v1, v2,
                       0.0 + _cut_force(st, gain, h0, q1, q2, ra), j, win)
    q1b = q1 + hdt * v1
    q2b = q2 + hdt * v2
    v1b = v1 + hdt * a1
    v2b = v2 + hdt * a2
    b1, b2, j = _accel(st, code, k0, k1, tab, pc, q1b, q2b, v1b, v2b,
                       0.0 + _cut_force(st, gain, h0, q1b, q2b, rb), j, win)
    q1c = q1 + hdt * v1b
    q2c = q2 + hdt * v2b
    v1c = v1 + hdt * b1
    v2c = v2 + hdt * b2
    c1, c2, j = _accel(st, code, k0, k1, tab, pc, q1c, q2c, v1c, v2c,
                       0.0 + _cut_force(st, gain, h0, q1c, q2c, rb), j, win)
    q1d = q1 + dt * v1c
    q2d = q2 + dt * v2c
    v1d = v1 + dt * c1
    v2d = v2 + dt * c2
    e1, e2, j = _accel(st, code, k0, k1, tab, pc, q1d, q2d, v1d, v2d,
                       0.0 + _cut_force(st, gain, h0, q1d, q2d, rc), j, win)
    s = dt / 6.0
    return (q1 + s * (v1 + 2.0 * (v1b + v1c) + v1d),
            q2 + s * (v2 + 2.0 * (v2b + v2c) + v2d),
            v1 + s * (a1 + 2.0 * (b1 + c1) + e1),
            v2 + s * (a2 + 2.0 * (b2 + c2) + e2), j)


@njit(**_INNER)
def _advance(st, code, k0, k1, tab, pc, h0, dt, S, R, l, s0, s1, s2, s3, s4, win):
    """One step of lane l from its state in S, the surface's stencil from the
    ring slots s0..s4 (see the module docstring): the new state, the delayed
    surface at t + dt/2 and t + dt, the law intervals."""
    always_inline()
    L = _L
    r0_ = R[s0 + l]
    r1_ = R[s1 + l]
    r2_ = R[s2 + l]
    r3_ = R[s3 + l]
    r4_ = R[s4 + l]
    rdb = (S[_WB0 * L + l] * r0_ + S[_WB1 * L + l] * r1_ + S[_WB2 * L + l] * r2_
           + S[_WB3 * L + l] * r3_)
    sh = S[_SH * L + l] != 0.0
    rdc = (S[_WC0 * L + l] * (r1_ if sh else r0_) + S[_WC1 * L + l] * (r2_ if sh else r1_)
           + S[_WC2 * L + l] * (r3_ if sh else r2_) + S[_WC3 * L + l] * (r4_ if sh else r3_))
    q1, q2, v1, v2, j = _step(st, code, k0, k1, tab, pc,
                              S[_Q1 * L + l], S[_Q2 * L + l], S[_V1 * L + l], S[_V2 * L + l],
                              dt, S[_GAIN * L + l], h0, S[_RD * L + l], rdb, rdc, _load_j(S, l), win)
    return q1, q2, v1, v2, rdb, rdc, j


@njit(**_INNER)
def _window_of(S, l, jt):
    """Joint jt's window of lane l (``kernel_laws.lane_force``'s ``win``, 17
    values), from the rows ``window.window_rows`` wrote."""
    always_inline()
    L = _L
    o = (_WIN + 16 * jt) * L + l
    return (S[o], S[o + L], S[o + 2 * L], S[o + 3 * L],
            S[o + 4 * L], S[o + 5 * L], S[o + 6 * L], S[o + 7 * L],
            S[o + 8 * L], S[o + 9 * L], S[o + 10 * L], S[o + 11 * L],
            S[o + 12 * L], S[o + 13 * L], S[o + 14 * L], S[o + 15 * L], S[(_WF + jt) * L + l])


@njit(**_INNER)
def _keep(S, l, q1, q2, v1, v2):
    """The state after the step of lane l, kept apart from its state before it
    until the step is verified (tabulated law)."""
    always_inline()
    L = _L
    S[_N1 * L + l] = q1
    S[_N2 * L + l] = q2
    S[_N3 * L + l] = v1
    S[_N4 * L + l] = v2


@njit(**_INNER)
def _load_j(S, l):
    always_inline()
    L = _L
    return (int(S[_LO1 * L + l]), S[_XL1 * L + l], S[_XH1 * L + l],
            int(S[_LO2 * L + l]), S[_XL2 * L + l], S[_XH2 * L + l], np.bool_(True),
            (S[_CF1 * L + l], S[(_CF1 + 1) * L + l], S[(_CF1 + 2) * L + l], S[(_CF1 + 3) * L + l],
             S[(_CF1 + 4) * L + l]),
            (S[_CF2 * L + l], S[(_CF2 + 1) * L + l], S[(_CF2 + 2) * L + l], S[(_CF2 + 3) * L + l],
             S[(_CF2 + 4) * L + l]))


@njit(**_INNER)
def _store_j(S, l, j):
    always_inline()
    L = _L
    lo1, xl1, xh1, lo2, xl2, xh2, ok, cf1, cf2 = j
    S[_LO1 * L + l] = lo1
    S[_XL1 * L + l] = xl1
    S[_XH1 * L + l] = xh1
    S[_LO2 * L + l] = lo2
    S[_XL2 * L + l] = xl2
    S[_XH2 * L + l] = xh2
    S[_OK * L + l] = 1.0 if ok else 0.0
    for k in range(5):
        S[(_CF1 + k) * L + l] = cf1[k]
        S[(_CF2 + k) * L + l] = cf2[k]


@njit(**_INNER)
def _finish(S, l, q1, q2, v1, v2, rdc, fi, h0, p0, p1):
    """After the step of lane l: new state, x_P, new surface r (to the RNEW
    row), lost contact, max |x_P| (both up to the lane's own last step)."""
    always_inline()
    L = _L
    S[_Q1 * L + l] = q1
    S[_Q2 * L + l] = q2
    S[_V1 * L + l] = v1
    S[_V2 * L + l] = v2
    xp = p0 * q1 + p1 * q2
    cut = h0 - xp - rdc > 0.0
    S[_RNEW * L + l] = -xp if cut else rdc - h0
    S[_CUT * L + l] = 1.0 if cut else 0.0
    S[_RD * L + l] = rdc
    act = fi <= S[_NL * L + l]
    lost = S[_LOST * L + l]
    if act & (not cut):
        lost = 1.0
    S[_LOST * L + l] = lost
    v = abs(xp)
    mx = S[_MX * L + l]
    if act & (v > mx):
        mx = v
    S[_MX * L + l] = mx
    S[_XP * L + l] = xp
    xf = S[_XF * L + l]
    if act:
        xf = xp
    S[_XF * L + l] = xf


# ---------------------------------------------------------------------------
# one group of LANES cuts
# ---------------------------------------------------------------------------
@njit(**_INNER)
def _setup(st, h0, delays, nsteps, gains, q0, r_init, S, R, OFF):
    """Per-lane parameters (Lagrange weights and stencil shift, ring offsets,
    window bounds as in cut._run_cut / _simulate_block), the start (q' =
    0), the surface history r_init (column 0: r(-T); the others, if any, r at the
    steps before t = 0, else r(-T) throughout) and the quantities of sample 0. Returns
    (last sample of the first-revolution window, first sample of the
    previous-5-revolutions window) over the lanes."""
    L = _L
    pm = (R.shape[0] // L - 1) & _IDX
    af_end = 0
    ap_start = 1 << 62
    for l in range(L):
        d = delays[l]
        n = nsteps[l]
        jb = int(math.floor(0.5 - d))
        fb = (0.5 - d) - jb
        jc = int(math.floor(1.0 - d))
        fc = (1.0 - d) - jc
        wb0, wb1, wb2, wb3 = lagrange4(fb)
        wc0, wc1, wc2, wc3 = lagrange4(fc)
        S[_WB0 * L + l] = wb0
        S[_WB1 * L + l] = wb1
        S[_WB2 * L + l] = wb2
        S[_WB3 * L + l] = wb3
        S[_WC0 * L + l] = wc0
        S[_WC1 * L + l] = wc1
        S[_WC2 * L + l] = wc2
        S[_WC3 * L + l] = wc3
        S[_SH * L + l] = jc - jb  # 0 or 1
        OFF[l] = _C - jb
        w1 = int(round(d))
        w5 = int(round(5.0 * d))
        S[_NL * L + l] = n
        S[_W1 * L + l] = w1
        S[_IAP * L + l] = n - 2 * w5
        S[_IAE * L + l] = n - w5
        af_end = max(af_end, w1)
        ap_start = min(ap_start, n - 2 * w5)
        q1 = q0[l, 0]
        q2 = q0[l, 1]
        S[_Q1 * L + l] = q1
        S[_Q2 * L + l] = q2
        S[_V1 * L + l] = 0.0
        S[_V2 * L + l] = 0.0
        S[_GAIN * L + l] = gains[l]
        rd = r_init[l, 0]  # r(-T); the columns after it: the surface before t = 0, if given
        S[_RD * L + l] = rd
        for s in range(pm + 1):
            R[s * L + l] = rd
        n_hist = r_init.shape[1] - 1
        for k in range(n_hist):  # r at the steps -n_hist .. -1 into their ring slots
            R[((k - n_hist + OFF[l]) & pm) * L + l] = r_init[l, 1 + k]
        p0 = st[8]
        p1 = st[9]
        xp = p0 * q1 + p1 * q2
        S[_LOST * L + l] = 1.0 if (h0 - xp - rd) <= 0.0 else 0.0
        r = -xp
        if rd - h0 > r:
            r = rd - h0
        R[((OFF[l]) & pm) * L + l] = r  # r(step 0)
        v = abs(xp)
        S[_MX * L + l] = v if v > 0.0 else 0.0
        S[_XP * L + l] = xp
        S[_XF * L + l] = xp
        S[_AFL * L + l] = xp
        S[_AFH * L + l] = xp
        S[_CUT * L + l] = 1.0
        S[_PH * L + l] = 0.0
        S[_RLO * L + l] = xp
        S[_RHI * L + l] = xp
        S[_RLOST * L + l] = 0.0
        S[_NG * L + l] = 0.0
        S[_THR * L + l] = np.inf
        S[_QLO * L + l] = np.inf
        S[_QHI * L + l] = -np.inf
        S[_DEC * L + l] = 0.0
        cf = (0.0, 0.0, 0.0, 0.0, 0.0)
        _store_j(S, l, (0, 0.0, 0.0, 0, 0.0, 0.0, np.bool_(True), cf, cf))
    return af_end, ap_start


@njit(**_INNER)
def _start_intervals(st, k0, k1, tab, pc, S):
    """Tabulated law: each lane's intervals at its start, by bisection (after
    ``_setup``; its own function, so the other laws' kernels never type it)."""
    L = _L
    cf = (0.0, 0.0, 0.0, 0.0, 0.0)
    for l in range(L):
        q1 = S[_Q1 * L + l]
        q2 = S[_Q2 * L + l]
        _, lo1, xl1, xh1, _, cf1 = lane_force(PPOLY_BISECT, k0, k1, tab, pc, st[4] * q1 + st[5] * q2,
                                              0, 0.0, 0.0, cf, _NO_WINDOW[0])
        _, lo2, xl2, xh2, _, cf2 = lane_force(PPOLY_BISECT, k0, k1, tab, pc, st[6] * q1 + st[7] * q2,
                                              0, 0.0, 0.0, cf, _NO_WINDOW[1])
        _store_j(S, l, (lo1, xl1, xh1, lo2, xl2, xh2, np.bool_(True), cf1, cf2))


@njit(**_INNER)
def _early_lane(S, l, fi, r1):
    """Per-revolution bookkeeping of early_stop for lane l after the step to
    sample fi (revolutions of round(T/dt) steps, counted from the end of the
    first one): min / max of x_P and lost contact within the revolution; a
    revolution qualifies when the tool lost contact in it and its half
    peak-to-peak exceeds _EARLY_GAIN * r1 * A_first; a lane is decided after
    _EARLY_REVS consecutive qualifying revolutions (QLO, QHI: the extrema over
    them)."""
    always_inline()
    L = _L
    v = S[_XP * L + l]
    w1 = S[_W1 * L + l]
    act = fi <= S[_NL * L + l]
    thr = S[_THR * L + l]
    if fi == w1 + 1.0:  # the first revolution (samples 0..w1) is complete: A_first is known
        thr = _EARLY_GAIN * r1 * (0.5 * (S[_AFH * L + l] - S[_AFL * L + l]))
    S[_THR * L + l] = thr
    lo = S[_RLO * L + l]
    hi = S[_RHI * L + l]
    lo = v if v < lo else lo
    hi = v if v > hi else hi
    lostr = S[_RLOST * L + l]
    if S[_CUT * L + l] == 0.0:
        lostr = 1.0
    ph = S[_PH * L + l] + 1.0
    end = (ph >= w1) & (fi > w1 + 1.0)
    qual = end & act & (lostr != 0.0) & (0.5 * (hi - lo) > thr)
    ng = S[_NG * L + l]
    qlo = S[_QLO * L + l]
    qhi = S[_QHI * L + l]
    if end:
        ng = ng + 1.0 if qual else 0.0
        qlo = (lo if lo < qlo else qlo) if qual else np.inf
        qhi = (hi if hi > qhi else qhi) if qual else -np.inf
    if end | (fi <= w1 + 1.0):  # a new revolution
        lo = v
        hi = v
        lostr = 0.0
        ph = 0.0
    S[_RLO * L + l] = lo
    S[_RHI * L + l] = hi
    S[_RLOST * L + l] = lostr
    S[_PH * L + l] = ph
    S[_NG * L + l] = ng
    S[_QLO * L + l] = qlo
    S[_QHI * L + l] = qhi
    dec = S[_DEC * L + l]
    if ng >= _EARLY_REVS:
        dec = 1.0
    S[_DEC * L + l] = dec


@njit(**_JIT)
def _hann(n_dec, win):
    """The Hann window of cut._spectrum_row (same expression)."""
    for j in range(n_dec):
        win[j] = 0.5 - 0.5 * math.cos(2.0 * math.pi * (j + 0.5) / n_dec)


@njit(**_INNER)
def _spectra(lane, n_dec, m_dec, i_lo, done, S, X, Y, wins, win_of, row0, spec):
    """cut._spectrum_row of every real lane (peak-to-peak to the P2P row,
    windowed rows to spec[row0 + l]). Lanes with the same window (start and
    length; all lanes of a one-speed group) are block-averaged and detrended
    together, vectorized over the lanes with each lane's sums in the scalar
    order; the Hann window is precomputed (the same values)."""
    L = _L
    m = m_dec
    inv_m = 1.0 / m
    for l in range(L):  # padding and early-stopped lanes have no spectral window
        S[_DONE * L + l] = 0.0 if lane[l] >= 0 and done >= S[_NL * L + l] else 1.0
    for l0 in range(L):
        if S[_DONE * L + l0] != 0.0:
            continue
        nd = n_dec[lane[l0]]
        j0 = int(S[_NL * L + l0]) + 1 - nd * m - i_lo  # X row of the window start
        for l in range(L):
            S[_SY * L + l] = 0.0
        for j in range(nd):
            b = ((j0 + j * m) & _IDX) * L
            for l in range(L):
                S[_ACC * L + l] = 0.0
            for i in range(m):
                for l in range(L):
                    S[_ACC * L + l] += X[b + i * L + l]
            o = (j & _IDX) * L
            for l in range(L):
                y = S[_ACC * L + l] * inv_m
                Y[o + l] = y
                S[_SY * L + l] += y
        tm = 0.5 * (nd - 1)
        for l in range(L):
            S[_YM * L + l] = S[_SY * L + l] / nd
            S[_ST * L + l] = 0.0
        stt = 0.0
        for j in range(nd):
            t = j - tm
            o = (j & _IDX) * L
            for l in range(L):
                S[_ST * L + l] += t * (Y[o + l] - S[_YM * L + l])
            stt += t * t
        for l in range(l0, L):
            if S[_DONE * L + l] != 0.0:
                continue
            c = lane[l]
            if n_dec[c] != nd or int(S[_NL * L + l]) + 1 - nd * m - i_lo != j0:
                continue
            S[_DONE * L + l] = 1.0
            win = wins[win_of[c]:win_of[c] + nd]
            row = spec[row0 + l]
            st = S[_ST * L + l]
            ym = S[_YM * L + l]
            slope = st / stt if stt > 0.0 else 0.0
            lo = np.inf
            hi = -np.inf
            for j in range(nd):
                y = Y[j * L + l] - ym - slope * (j - tm)
                if y < lo:
                    lo = y
                if y > hi:
                    hi = y
                row[j] = y * win[j]
            for j in range(nd, row.shape[0]):
                row[j] = 0.0
            S[_P2P * L + l] = hi - lo


@njit(**_INNER)
def _verdicts(lane, n_dec, m_dec, i_lo, done, r1, r0, flat_tol, S, X, Y, wins, win_of, row0,
              max_defl, amp, a_first, a_prev, lost, stable, flat, spec, n_out):
    """Outputs of the real lanes (lane[l] >= 0: cut index) from the lane state,
    as cut._simulate_block; spectral rows to spec[row0 + l]. A lane whose
    run was ended early (done < its steps) is decided unstable (early_stop)."""
    L = _L
    _spectra(lane, n_dec, m_dec, i_lo, done, S, X, Y, wins, win_of, row0, spec)
    for l in range(L):
        c = lane[l]
        if c < 0:
            continue
        if done < S[_NL * L + l]:  # early stop (see run_lanes)
            n_out[c] = done
            lost[c] = S[_LOST * L + l] != 0.0
            max_defl[c] = S[_MX * L + l]
            amp[c] = 0.5 * (S[_QHI * L + l] - S[_QLO * L + l])
            a_first[c] = 0.5 * (S[_AFH * L + l] - S[_AFL * L + l])
            a_prev[c] = np.nan
            stable[c] = False
            flat[c] = True
            row = spec[row0 + l]
            for j in range(row.shape[0]):
                row[j] = 0.0
            continue
        lost[c] = S[_LOST * L + l] != 0.0
        if not math.isfinite(S[_XF * L + l]):
            max_defl[c] = np.nan
            amp[c] = np.nan
            a_first[c] = np.nan
            a_prev[c] = np.nan
            stable[c] = False
            flat[c] = True
            row = spec[row0 + l]
            for j in range(row.shape[0]):
                row[j] = 0.0
            continue
        mx = S[_MX * L + l]
        if not math.isfinite(mx):
            mx = np.nan
        af = 0.5 * (S[_AFH * L + l] - S[_AFL * L + l])
        ae = 0.5 * (S[_AEH * L + l] - S[_AEL * L + l])
        ap = 0.5 * (S[_APH * L + l] - S[_APL * L + l])
        max_defl[c] = mx
        amp[c] = ae
        a_first[c] = af
        a_prev[c] = ap
        stable[c] = criterion(mx, af, ae, ap, r1, r0)
        flat[c] = not (S[_P2P * L + l] > flat_tol * mx)


def _kernel(code, early):
    """The group kernel of the joint law ``code`` and ``early`` (early_stop):
    set up, integrate and judge the groups (rows of cut indices, -1 =
    padding); spectral rows of group g to spec[g * LANES:]. Returns the steps
    done. ``code`` and ``early`` are constants of the closure (module
    docstring, "Compiling"); the array arguments must be distinct buffers
    (noalias, ``simd.vector_hints``)."""
    def groups_kernel(st, k0, k1, tab, cols, pc, h0, dt, groups, delays, nsteps, gains, q0, r_init,
                      n_dec, m_dec, r1, r0, flat_tol, S, R, X, Y, OFF, wins, win_of,
                      d_l, n_l, g_l, q_l, r_l, max_defl, amp, a_first, a_prev, lost, stable, flat, spec, n_out, tally):
        vector_hints()
        L = _L
        pm = (R.shape[0] // L - 1) & _IDX
        p0 = st[8]
        p1 = st[9]
        last = float(pc[0]) - 2.0  # the last first interval of a window
        done = 0
        for g in range(groups.shape[0]):
            lane = groups[g]
            n_max = np.int64(0)  # typed int64 from the start (a literal 0 would type _verdicts once more)
            i_lo = np.int64(1 << 62)
            for l in range(L):
                c = lane[l] if lane[l] >= 0 else lane[0]
                d_l[l] = delays[c]
                n_l[l] = nsteps[c]
                g_l[l] = gains[c]
                q_l[l, 0] = q0[c, 0]
                q_l[l, 1] = q0[c, 1]
                for k in range(r_init.shape[1]):
                    r_l[l, k] = r_init[c, k]
                n_max = max(n_max, nsteps[c])
                i_lo = min(i_lo, nsteps[c] + 1 - n_dec[c] * m_dec)
            af_end, ap_start = _setup(st, h0, d_l, n_l, g_l, q_l, r_l, S, R, OFF)
            if code == PPOLY:
                _start_intervals(st, k0, k1, tab, pc, S)
            off0 = OFF[0]  # >= 0: every lane has ring offset off0
            for l in range(L):
                if OFF[l] != off0:
                    off0 = -1
            # integrate all lanes for n_max steps (fewer: early_stop)
            n_done = n_max
            retry0 = 0  # tabulated law: each block's step of its next try of the fast step, and its wait after a miss
            wait0 = 1
            retry1 = 0
            wait1 = 1
            for n in range(n_max):
                s0 = (n & pm) * L
                s1 = ((n + 1) & pm) * L
                s2 = ((n + 2) & pm) * L
                s3 = ((n + 3) & pm) * L
                s4 = ((n + 4) & pm) * L
                i = n + 1  # sample index of x_P after the step
                fi = float(i)
                if code != PPOLY:
                    for l in range(L):
                        q1, q2, v1, v2, rdb, rdc, j = _advance(st, code, k0, k1, tab, pc, h0, dt, S, R, l,
                                                               s0, s1, s2, s3, s4, _NO_WINDOW)
                        _finish(S, l, q1, q2, v1, v2, rdc, fi, h0, p0, p1)
                        if early:  # a constant of the closure: pruned in the other kernels
                            _early_lane(S, l, fi, r1)
                else:  # keep the old state until the intervals are verified; each half (block) on its own, in a
                    for h in range(2):  # loop written out here: a function would incref its arrays at every call
                        lh = h * BLOCK
                        retry = retry0 if h == 0 else retry1
                        wait = wait0 if h == 0 else wait1
                        stay = n >= retry
                        if stay:  # every lane on its intervals, with their coefficients kept (no table reads)
                            moved = 0
                            for l in range(lh, lh + BLOCK):
                                q1, q2, v1, v2, rdb, rdc, j = _advance(st, PPOLY_STAY, k0, k1, tab, pc, h0, dt, S, R,
                                                                       l, s0, s1, s2, s3, s4, _NO_WINDOW)
                                _keep(S, l, q1, q2, v1, v2)
                                S[_RDC * L + l] = rdc
                                moved += 0 if j[6] else 1
                            if moved == 0:
                                wait = 1
                                tally[_T_FAST] += 1
                            else:  # a lane left an interval: the step again with table reads, and a wait
                                stay = False
                                tally[_T_MISS] += 1
                                retry = n + wait
                                wait = min(2 * wait, _STAY_WAIT)
                        if not stay:  # each lane's window of three intervals read, then the step
                            tally[_T_WINDOW] += 1
                            if window_step(st, cols, S, R, h0, dt, last, (s0, s1, s2, s3, s4), L, lh):
                                tally[_T_VECTOR] += 1
                            else:
                                for l in range(lh, lh + BLOCK):  # the windows are in rows of S
                                    win = (_window_of(S, l, 0), _window_of(S, l, 1))
                                    q1, q2, v1, v2, rdb, rdc, j = _advance(st, PPOLY, k0, k1, tab, pc, h0, dt, S, R,
                                                                           l, s0, s1, s2, s3, s4, win)
                                    _keep(S, l, q1, q2, v1, v2)
                                    S[_RDB * L + l] = rdb
                                    S[_RDC * L + l] = rdc
                                    _store_j(S, l, j)
                            for l in range(lh, lh + BLOCK):  # a deflection left its window: redo by bisection
                                if S[_OK * L + l] == 0.0:
                                    tally[_T_REDO] += 1
                                    q1, q2, v1, v2, j = _step(st, PPOLY_BISECT, k0, k1, tab, pc,
                                                              S[_Q1 * L + l], S[_Q2 * L + l], S[_V1 * L + l],
                                                              S[_V2 * L + l], dt, S[_GAIN * L + l], h0, S[_RD * L + l],
                                                              S[_RDB * L + l], S[_RDC * L + l], _load_j(S, l),
                                                              _NO_WINDOW)
                                    _keep(S, l, q1, q2, v1, v2)
                                    _store_j(S, l, j)
                        if h == 0:
                            retry0 = retry
                            wait0 = wait
                        else:
                            retry1 = retry
                            wait1 = wait
                    for l in range(L):
                        _finish(S, l, S[_N1 * L + l], S[_N2 * L + l], S[_N3 * L + l], S[_N4 * L + l],
                                S[_RDC * L + l], fi, h0, p0, p1)
                        if early:
                            _early_lane(S, l, fi, r1)
                # r of this step into each lane's ring slot
                if off0 >= 0:
                    w = ((i + off0) & pm) * L
                    for l in range(L):
                        R[w + l] = S[_RNEW * L + l]
                else:
                    for l in range(L):
                        R[((i + OFF[l]) & pm) * L + l] = S[_RNEW * L + l]
                # criterion windows (per-lane bounds; skipped where no lane has one)
                if i <= af_end:
                    for l in range(L):
                        v = S[_XP * L + l]
                        m = fi <= S[_W1 * L + l]
                        lo = S[_AFL * L + l]
                        hi = S[_AFH * L + l]
                        S[_AFL * L + l] = v if m & (v < lo) else lo
                        S[_AFH * L + l] = v if m & (v > hi) else hi
                if i >= ap_start:
                    for l in range(L):
                        v = S[_XP * L + l]
                        iap = S[_IAP * L + l]
                        iae = S[_IAE * L + l]
                        lo = S[_APL * L + l]
                        hi = S[_APH * L + l]
                        first = fi == iap
                        m = (fi > iap) & (fi <= iae)
                        S[_APL * L + l] = v if first | (m & (v < lo)) else lo
                        S[_APH * L + l] = v if first | (m & (v > hi)) else hi
                        lo = S[_AEL * L + l]
                        hi = S[_AEH * L + l]
                        first = fi == iae
                        m = (fi > iae) & (fi <= S[_NL * L + l])
                        S[_AEL * L + l] = v if first | (m & (v < lo)) else lo
                        S[_AEH * L + l] = v if first | (m & (v > hi)) else hi
                if i >= i_lo:
                    k = ((i - i_lo) & _IDX) * L
                    for l in range(L):
                        X[k + l] = S[_XP * L + l]
                if early:
                    if (i & 63) == 0:  # every lane decided (or through its own run): stop the group
                        settled = True
                        for l in range(L):
                            if S[_DEC * L + l] == 0.0 and fi < S[_NL * L + l]:
                                settled = False
                        if settled:
                            n_done = i
                            break
            done += n_done
            _verdicts(lane, n_dec, m_dec, i_lo, n_done, r1, r0, flat_tol, S, X, Y, wins, win_of, g * L,
                      max_defl, amp, a_first, a_prev, lost, stable, flat, spec, n_out)
        return done
    # each kernel under its own name (_groups_hertz, _groups_hertz_early, ...): numba's cache keeps one
    # index file per name, and two processes saving two kernels of one name at once could file one's
    # machine code under the other's key (its save does not lock the index); a module attribute of
    # that name, so that the kernel is pickled and copied by name (jit.Lazy) like numba's dispatchers
    groups_kernel.__name__ = groups_kernel.__qualname__ = _kernel_name(code, early)
    return njit(**_JIT)(groups_kernel)


def _kernel_name(code: int, early: bool) -> str:
    law = {c: name for name, c in CODES.items()}[code]
    return f"_groups_{law}_early" if early else f"_groups_{law}"


def _make_kernels() -> dict:
    """The six kernels as attributes of this module; their names by (code, early)."""
    names = {}
    for code in CODES.values():
        for early in (False, True):
            names[code, early] = _kernel_name(code, early)
            globals()[names[code, early]] = _kernel(code, early)
    return names


_KERNELS = _make_kernels()


def kernel_of(code: int, early_stop: bool):
    """The compiled group kernel of a joint law code and ``early_stop``
    (compiled when first called)."""
    try:
        return globals()[_KERNELS[int(code), bool(early_stop)]]  # numba's dispatcher once materialized
    except KeyError:
        raise ValueError(f"law code {code!r}: the lane engine has kernels for the codes "
                         f"{sorted(set(CODES.values()))}") from None


# ---------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------
def check_tally(tally) -> None:
    """Refuse a ``tally`` for ``run_lanes`` that is not None or a writeable int64
    array of ``len(TALLY)`` (before the run, not after it)."""
    if tally is None:
        return
    if not isinstance(tally, np.ndarray):
        given = type(tally).__name__
    elif tally.dtype != np.int64 or tally.shape != (len(TALLY),) or not tally.flags.writeable:
        given = f"ndarray {tally.dtype} {tally.shape}" + ("" if tally.flags.writeable else " read-only")
    else:
        return
    raise ValueError(f"tally: a writeable int64 array of shape ({len(TALLY)},) ({', '.join(TALLY)}), not {given}")


def run_lanes(prob: CutProblem, *, early_stop: bool = False, kernels=None, tally=None) -> dict:
    """Integrate the cuts of ``prob`` in lanes (module docstring); the outputs of
    ``cut.simulate_cuts``, bit for bit the scalar engine's. ``early_stop``: end
    a group of cuts once all of them are decided unstable (module docstring,
    "Early decisions": the bound used and the outputs that then differ).
    ``kernels(code, early_stop)``: optional, the compiled ``(groups, hann)`` to
    use, the same functions as ``kernel_of(code, early_stop)`` and ``_hann``
    compiled ahead of time (``pipeline.compile``), or None for numba's.
    ``tally``: optional, an int64 array of ``len(TALLY)`` to which the run adds
    its counts of the tabulated law's steps, in the order of ``TALLY``: block
    steps (8 lanes) taken as fast steps, fast steps tried and missed (then
    done again as window steps), block steps taken as window steps (missed
    ones included), lane steps redone by bisection, window steps that
    ``window.window_step`` did as vector code (the others were stepped by
    the lane loops; zeros for the other laws). Every block step is a fast
    or a window step: fast + window = 2 per step each group ran (to the step count of its longest cut, or fewer
    with ``early_stop``); the lane steps counted include padding lanes and
    lanes past their own last step."""
    check_tally(tally)
    counts = np.zeros(len(TALLY), dtype=np.int64)
    n_cuts = prob.n_cuts
    delays, nsteps, n_dec, nfft_cut = prob.delays, prob.nsteps, prob.n_dec, prob.nfft_cut
    if nsteps.max() + delays.max() >= _IDX // 64:
        raise ValueError(f"dt={prob.dt!r}: {int(nsteps.max())} steps per cut, too many for the lane engine's indices")
    m_dec = prob.m_dec
    tab, pc = lane_table(prob.code, prob.lp)
    cols = window_columns(tab)
    out = empty_outputs(prob)
    L = _L
    ahead = kernels(prob.code, bool(early_stop)) if kernels is not None else None
    kernel, hann = ahead if ahead is not None else (kernel_of(prob.code, early_stop), _hann)
    S = np.zeros(_NROWS * L)
    OFF = np.zeros(L, dtype=np.int64)
    slots = 1 << int(math.ceil(math.log2(math.ceil(delays.max()) + 8)))
    R = np.empty(slots * L)
    i_spec = nsteps + 1 - n_dec * m_dec
    X = np.empty((int((nsteps - i_spec).max()) + 2 + int(nsteps.max() - nsteps.min())) * L)
    Y = np.empty(int(n_dec.max()) * L)
    # Hann windows, one per window length, end to end; win_of[c]: start of cut c's
    nd_values, inverse = np.unique(n_dec, return_inverse=True)
    starts = np.concatenate([[0], np.cumsum(nd_values)])
    wins = np.zeros(int(starts[-1]))
    for k, nd in enumerate(nd_values):
        hann(int(nd), wins[starts[k]:starts[k + 1]])
    win_of = np.ascontiguousarray(starts[:-1][inverse.ravel()], dtype=np.int64)
    d_l, n_l, g_l, q_l, r_l = (np.empty(L), np.empty(L, dtype=np.int64), np.empty(L), np.empty((L, 2)),
                               np.empty((L, prob.r_init.shape[1])))
    flat = np.zeros(n_cuts, dtype=np.bool_)
    # groups: LANES consecutive cuts in the order of their delay (one speed, or
    # two neighbouring speeds at a boundary); the last group padded (-1)
    n_groups = -(-n_cuts // L)
    groups = np.full(n_groups * L, -1, dtype=np.int64)
    groups[:n_cuts] = np.argsort(delays, kind="stable")
    groups = groups.reshape(n_groups, L)
    per_call = _PER_CALL
    spec = np.zeros((per_call * L, int(nfft_cut.max())))
    args = (prob.st, prob.k0, prob.k1, tab, cols, pc, prob.h0, prob.dt)
    gains, q0, r_init, r1, r0 = prob.gains, prob.q0, prob.r_init, prob.r1, prob.r0
    for g0 in range(0, n_groups, per_call):
        gs = np.ascontiguousarray(groups[g0:g0 + per_call])
        kernel(*args, gs, delays, nsteps, gains, q0, r_init, n_dec, m_dec, r1, r0, prob.flat_tol,
               S, R, X, Y, OFF, wins, win_of, d_l, n_l, g_l, q_l, r_l,
               out["max_deflection"], out["amplitude"], out["a_first"], out["a_prev"],
               out["lost_contact"], out["stable"], flat, spec, out["n_steps"], counts)
        cuts = gs.ravel()
        real = np.flatnonzero(cuts >= 0)
        nfr = nfft_cut[cuts[real]]
        for nf in np.unique(nfr):
            rows = real[nfr == nf]
            if rows[-1] - rows[0] + 1 == rows.size:  # contiguous (the usual case): a view, no copy
                rows = slice(rows[0], rows[-1] + 1)
            c = cuts[rows]
            out["chatter_frequency"][c] = peak_frequency(spec[rows, :nf], prob.fs, flat[c])
    if tally is not None:
        tally += counts
    return out
