"""The compiled twins of the joint laws: the force (and tangent stiffness) the
time-domain integrators evaluate at every stage of every step.

A law describes itself to the kernels as ``(code, params)`` (``JointLaw.kernel``):

=========  =====  ====================================================  =========================
name       code   params                                                force F(d)
=========  =====  ====================================================  =========================
LINEAR     0      [k]                                                   k d
HERTZ      1      [k, x0]                                               k ((x0+d)+^1.5 - (x0-d)+^1.5)
PPOLY      2      [n, breaks x_0..x_n, 4 coefficients per piece]        piecewise cubic, linear beyond
=========  =====  ====================================================  =========================

PPOLY's piece i is ``((a t + b) t + c) t + e`` with ``t = d - x_i`` (scipy's
``PPoly`` layout); beyond the breaks it continues linearly with the end
slopes. A new law maps onto one of these codes (a polynomial spring is one
PPOLY piece over a wide range) or adds its code here, in this one file:
the njit functions, the Python reference ``evaluate_kernel_law`` and the
integrators' dispatch all read the named codes below.

Everything here is compiled with ``cache=True``; the scalar helpers are
marked ``alwaysinline`` for LLVM (``simd.always_inline``), so the
integrators get the law inlined into their loops without numba's IR-level
inlining, which made the first compile of the impact integrator 4x slower.
"""
from __future__ import annotations

import math

import numpy as np

from .jit import njit
from .simd import always_inline

LINEAR, HERTZ, PPOLY = 0, 1, 2
CODES = {"linear": LINEAR, "hertz": HERTZ, "ppoly": PPOLY}


# ---------------------------------------------------------------------------
# compiled
# ---------------------------------------------------------------------------
@njit(cache=True, error_model="numpy")
def _cubic(lp, o, t):
    """Value and slope of the cubic whose coefficients start at lp[o], at t."""
    always_inline()
    a, b, c, e = lp[o], lp[o + 1], lp[o + 2], lp[o + 3]
    return ((a * t + b) * t + c) * t + e, (3.0 * a * t + 2.0 * b) * t + c


@njit(cache=True, error_model="numpy")
def ppoly_eval(lp, d):
    always_inline()
    n = int(lp[0])
    cb = n + 2  # offset of the coefficients
    x_first = lp[1]
    x_last = lp[n + 1]
    if d <= x_first:
        s = lp[cb + 2]
        return lp[cb + 3] + s * (d - x_first), s
    if d >= x_last:
        f, s = _cubic(lp, cb + 4 * (n - 1), x_last - lp[n])
        return f + s * (d - x_last), s
    lo = 0
    hi = n  # x[lo] <= d < x[hi]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if lp[1 + mid] <= d:
            lo = mid
        else:
            hi = mid
    return _cubic(lp, cb + 4 * lo, d - lp[1 + lo])


@njit(cache=True, error_model="numpy")
def hertz_compressions(k1, d):
    """The Hertz law's two contacts at joint deflection d: the preload deflection
    k1 plus and minus d, each 0 where its side lifts off (NaN stays NaN)."""
    always_inline()
    up = k1 + d
    if up < 0.0:
        up = 0.0
    dn = k1 - d
    if dn < 0.0:
        dn = 0.0
    return up, dn


@njit(cache=True, error_model="numpy")
def law_eval(code, k0, k1, lp, d):
    """(force, stiffness) of the law ``code``; k0, k1 = params[0], params[1]
    pre-extracted (the integrators keep them in registers)."""
    always_inline()
    if code == HERTZ:
        up, dn = hertz_compressions(k1, d)
        su = math.sqrt(up)
        sd = math.sqrt(dn)
        return k0 * (up * su - dn * sd), 1.5 * k0 * (su + sd)
    if code == LINEAR:
        return k0 * d, k0
    return ppoly_eval(lp, d)


@njit(cache=True, error_model="numpy")
def law_force(code, k0, k1, lp, d):
    """Force only (what the equations of motion need)."""
    always_inline()
    if code == HERTZ:
        up, dn = hertz_compressions(k1, d)
        return k0 * (up * math.sqrt(up) - dn * math.sqrt(dn))
    if code == LINEAR:
        return k0 * d
    return ppoly_eval(lp, d)[0]


@njit(cache=True)
def _kernel_law_eval(code, params, d):
    k0 = params[0]
    k1 = params[1] if params.shape[0] > 1 else 0.0
    return law_eval(code, k0, k1, params, d)


def kernel_law_eval(code: int, params: np.ndarray, d: float) -> tuple[float, float]:
    """The compiled twin called from Python: (force N, stiffness N/m)."""
    if code not in CODES.values():
        raise ValueError(f"code={code!r}: unknown joint kernel code (known: {CODES})")
    return _kernel_law_eval(int(code), np.ascontiguousarray(params, dtype=np.float64), float(d))


def law_args(law) -> tuple[int, float, float, np.ndarray]:
    """``(code, k0, k1, params)`` of a law for the integrators, checked."""
    code, params = law.kernel
    code = int(code)
    if code not in CODES.values():
        raise ValueError(f"law: unknown kernel code {code}")
    lp = np.ascontiguousarray(params, dtype=np.float64)
    if lp.size == 0 or not np.all(np.isfinite(lp)):
        raise ValueError("law: kernel parameters must be finite and non-empty")
    if code == PPOLY:  # [n, x_0..x_n, 4 n coefficients]; the lane engine's window needs increasing breaks
        n = int(lp[0]) if lp[0] == int(lp[0]) else 0
        if n < 1 or lp.size != 5 * n + 2:
            raise ValueError(f"law: piecewise-cubic kernel parameters must be [n, n + 1 breaks, 4 n coefficients] "
                             f"with n >= 1 (got n = {lp[0]!r} and {lp.size} values)")
        if not np.all(np.diff(lp[1:n + 2]) > 0.0):
            raise ValueError("law: piecewise-cubic breaks must be strictly increasing")
    return code, float(lp[0]), float(lp[1]) if lp.size > 1 else 0.0, lp


# ---------------------------------------------------------------------------
# reference (plain Python): what the compiled twin must equal
# ---------------------------------------------------------------------------
def evaluate_kernel_law(code: int, params: np.ndarray, d: float) -> tuple[float, float]:
    """Force and tangent stiffness from a kernel description, in plain Python."""
    if code == LINEAR:
        return params[0] * d, params[0]
    if code == HERTZ:
        k, x0 = params
        up, down = max(x0 + d, 0.0), max(x0 - d, 0.0)
        return k * (up**1.5 - down**1.5), 1.5 * k * (up**0.5 + down**0.5)
    n = int(params[0])
    x = params[1:n + 2]
    c = params[n + 2:].reshape(n, 4)

    def cubic(i, t):
        a, b, cc, e = c[i]
        return ((a * t + b) * t + cc) * t + e, (3 * a * t + 2 * b) * t + cc

    if d <= x[0]:
        f, s = c[0, 3], c[0, 2]
        return f + s * (d - x[0]), s
    if d >= x[-1]:
        f, s = cubic(n - 1, x[-1] - x[-2])
        return f + s * (d - x[-1]), s
    i = int(np.searchsorted(x, d, side="right") - 1)
    return cubic(i, d - x[i])

# ---------------------------------------------------------------------------
# the lane engine's form of the same laws (pipeline/physics/lanes.py)
# ---------------------------------------------------------------------------
#: PPOLY evaluated by bisection (the lane engine's fallback when a deflection
#: left its window of three intervals within a step; window.window_step)
PPOLY_BISECT = 3
#: PPOLY on the interval of the previous evaluation, with its coefficients
#: kept by the lane (no table read; the lane engine's fast step)
PPOLY_STAY = 4
#: masks that keep the lane engine's indices provably >= 0 (no wraparound test)
LANE_IDX = 0x3FFFFFFF


@njit(cache=True, nogil=True, error_model="numpy", boundscheck=False, no_cpython_wrapper=True,
      no_cfunc_wrapper=True)  # called by the lane kernels only (lanes._INNER)
def lane_force(code, k0, k1, tab, pc, d, lo, xl, xh, cf, win):
    """Joint force of one lane: (force, interval, its bounds, verified, the
    interval's coefficients ``cf``).

    ``cf`` = (a, b, c, e, origin) of the interval ``lo`` (piecewise cubic;
    the other laws pass it through).

    HERTZ, LINEAR: the expressions of ``law_force``.

    Piecewise cubic: ``tab`` has rows of 8 (lb, ub, a, b, c, e, origin, 0); the
    interval i in -1..n is row i + 1 with bounds [lb, ub): i = -1 the linear
    extension left of the table ((-inf, x_first), origin x_first, a = b = 0,
    c, e its slope and value), 0..n-1 the table intervals (origin = lb = x_i),
    n the right extension ([x_last, inf), origin x_last).
    ((a t + b) t + c) t + e with t = d - origin is the scalar expression
    on every row (on the extensions ((0 t + 0) t + c) t + e = e + c t exactly
    for finite t; at d = x_first, interval 0 gives e, as the scalar left
    extension does).

    PPOLY: the interval of d among the three of the window ``win`` (the 4
    bounds in increasing order, (a, b, c, e) of each interval, the first
    interval; read by ``window.window_rows`` before the step; ``lo``,
    ``xl``, ``xh``, ``cf`` are not used): two comparisons with its inner
    bounds choose the row, with selects, and the bracket lb <= d < ub
    verifies it (a deflection outside
    the window, an infinite or a NaN one fails it: the caller redoes the step
    with PPOLY_BISECT). Since the window's bounds w0 < w1 < w2 < w3
    increase, that bracket holds exactly when w0 <= d < w3, the form
    computed (the chosen row's bounds and interval are then needed only
    for what the lane keeps after its last stage). The origin is the lower
    bound, the upper one for the left extension (i = -1, only as the
    window's first interval), as in the table's rows. The other codes ignore
    ``win`` (the kernels pass zeros of the same type).
    PPOLY_BISECT: ``ppoly_eval``, with a branchless bisection (the same
    interval: the bracket is unique).
    PPOLY_STAY: the interval ``lo`` and the coefficients ``cf``, verified by
    xl <= d < xh: when that holds it is PPOLY's result with i = lo, bit for
    bit (same test, same coefficients, same expression)."""
    always_inline()
    if code == HERTZ:
        up, dn = hertz_compressions(k1, d)
        return k0 * (up * math.sqrt(up) - dn * math.sqrt(dn)), lo, xl, xh, True, cf
    if code == LINEAR:
        return k0 * d, lo, xl, xh, True, cf
    if code == PPOLY_STAY:
        a, b, c, e, x0 = cf
        t = d - x0
        ok = (xl <= d) & (d < xh) & (d > -np.inf)
        return ((a * t + b) * t + c) * t + e, lo, xl, xh, ok, cf
    n, x_first, x_last, f_l, s_l, f_r, s_r, nit = pc
    if code == PPOLY:  # the row of d among the three of the window (window.window_rows)
        w0, w1, w2, w3, a0, b0, c0, e0, a1, b1, c1, e1, a2, b2, c2, e2, first = win
        up1 = d >= w1  # d in the second interval of the window or above
        up2 = d >= w2  # in the third
        a = a2 if up2 else (a1 if up1 else a0)
        b = b2 if up2 else (b1 if up1 else b0)
        c = c2 if up2 else (c1 if up1 else c0)
        e = e2 if up2 else (e1 if up1 else e0)
        # the origin: the lower bound, the upper one left of the table (i = -1, only the first interval)
        x0 = w2 if up2 else (w1 if up1 else (w1 if first == -1.0 else w0))
        # the chosen interval brackets d iff the window does (its bounds increase; NaN fails both)
        ok = (w0 <= d) & (d < w3) & (d > -np.inf)
        t = d - x0
        # the interval and its bounds: what the lane keeps after the step (dead at the stages before)
        i = first + 2.0 if up2 else (first + 1.0 if up1 else first)
        lb = w2 if up2 else (w1 if up1 else w0)
        ub = w3 if up2 else (w2 if up1 else w1)
        return ((a * t + b) * t + c) * t + e, int(i), lb, ub, ok, (a, b, c, e, x0)
    # PPOLY_BISECT: the scalar law's interval
    if d <= x_first:
        i = -1
        f = f_l + s_l * (d - x_first)
    elif d >= x_last:
        i = n
        f = f_r + s_r * (d - x_last)
    else:  # x_first < d < x_last or NaN: the interval with x_i <= d < x_(i+1) (NaN: 0)
        i = 0
        for k in range(nit):
            j = i + (1 << (nit - 1 - k))
            if j <= n - 1:
                if tab[(8 * (j + 1)) & LANE_IDX] <= d:
                    i = j
        o = (8 * (i + 1)) & LANE_IDX
        t = d - tab[o + 6]
        f = ((tab[o + 2] * t + tab[o + 3]) * t + tab[o + 4]) * t + tab[o + 5]
    o = (8 * (i + 1)) & LANE_IDX
    return f, i, tab[o], tab[o + 1], True, (tab[o + 2], tab[o + 3], tab[o + 4], tab[o + 5], tab[o + 6])


#: the size of a window (``lane_force``'s ``win``: 4 bounds, 12 coefficients,
#: the first interval; ``window.window_rows``): zeros for the other codes and forms
NO_WINDOW = (0.0,) * 17


def lane_table(code, lp):
    """The rows of 8 of a piecewise-cubic kernel law (see ``lane_force``) and its
    constants (n, x_first, x_last, f_left, s_left, f_right, s_right, bisection
    steps), computed as the scalar ``ppoly_eval`` computes them. ``lp`` as
    ``law_args`` returns it, which checked its size and increasing breaks."""
    if code != PPOLY:
        return np.zeros(8), (1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)
    n = int(lp[0])
    x = lp[1:n + 2]
    c = lp[n + 2:n + 2 + 4 * n].reshape(n, 4)
    t = float(x[n]) - float(x[n - 1])
    a, b, cc, e = (float(v) for v in c[n - 1])
    f_r = ((a * t + b) * t + cc) * t + e  # Python floats: IEEE double, no FMA
    s_r = (3.0 * a * t + 2.0 * b) * t + cc
    f_l, s_l = float(c[0, 3]), float(c[0, 2])
    tab = np.zeros((n + 2, 8))
    tab[0, :7] = [-np.inf, x[0], 0.0, 0.0, s_l, f_l, x[0]]
    tab[1:n + 1, 0] = x[:-1]
    tab[1:n + 1, 1] = x[1:]
    tab[1:n + 1, 2:6] = c
    tab[1:n + 1, 6] = x[:-1]
    tab[n + 1, :7] = [x[n], np.inf, 0.0, 0.0, s_r, f_r, x[n]]
    nit = max(1, int(n - 1).bit_length())  # steps of 2^k covering 0..n-1
    return tab.ravel(), (n, float(x[0]), float(x[n]), f_l, s_l, f_r, s_r, nit)
