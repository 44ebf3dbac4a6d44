"""The time integration of the nonlinear slide: equations of motion, one RK4
step with the delayed surface, the cubic Lagrange weights of the delay, and
the free response to a force (the impact test). Pure functions, SI units.

Equations of motion of a 2-DOF, 2-joint structure (``joint_matrix`` A,
``tool_vector`` p, ``mass_matrix`` M, joint dampers b)::

    M q'' = -A^T (f(A q) + b * (A q')) + p F_tool

with ``f`` the full nonlinear joint law (its compiled twin,
``kernel_laws.law_force``) at each joint. The structure enters the compiled
code as the tuple ``st`` = (M^-1 row-major, A row-major, p, b)
(``structure_tuple``, which checks the 2-DOF limit).

Numerics: classical RK4 with a fixed step ``dt``. The delayed surface at the
stage times ``t_n + c dt - T`` (c = 0, 1/2, 1) is interpolated from the
stored samples of r by 4-point (cubic) Lagrange interpolation. Because T and
dt are fixed, the fractional delay, the stencil offsets and the weights are
the same at every step, so they are computed once per cut. Cubic rather than
linear interpolation keeps the error of the delayed term O(dt^4), like RK4
itself, in smooth parts of the motion: linear interpolation attenuates the
delayed oscillation by about f(1-f)(w dt)^2/2 (f the fractional delay), up
to 1e-4 at 80 Hz and 6e-4 at 200 Hz for dt = 5e-5 s, an O(dt^2) error that
would dominate the RK4 error. At the kinks of r (tool leaving / re-entering
the cut) every scheme drops to low order locally; the halving-dt test bounds
the effect.
"""
from __future__ import annotations

import math

import numpy as np

from .jit import njit
from .kernel_laws import law_args, law_force
from .simd import always_inline

@njit(cache=True, error_model="numpy")
def accel(st, code, k0, k1, lp, q1, q2, v1, v2, force):
    always_inline()
    d1 = st[4] * q1 + st[5] * q2
    d2 = st[6] * q1 + st[7] * q2
    f1 = law_force(code, k0, k1, lp, d1) + st[10] * (st[4] * v1 + st[5] * v2)
    f2 = law_force(code, k0, k1, lp, d2) + st[11] * (st[6] * v1 + st[7] * v2)
    g1 = st[8] * force - (st[4] * f1 + st[6] * f2)
    g2 = st[9] * force - (st[5] * f1 + st[7] * f2)
    return st[0] * g1 + st[1] * g2, st[2] * g1 + st[3] * g2


@njit(cache=True, error_model="numpy")
def cut_force(st, gain, h0, q1, q2, rdel):
    always_inline()
    h = h0 - (st[8] * q1 + st[9] * q2) - rdel
    if h > 0.0:
        return gain * h
    return 0.0


@njit(cache=True, error_model="numpy")
def rk4_step(st, code, k0, k1, lp, q1, q2, v1, v2, dt, fa, fb, fc, gain, h0, ra, rb, rc):
    """One RK4 step. Tool force at the stage times: external fa, fb, fc (t, t+dt/2,
    t+dt) plus the cutting force gain*max(h0 - x_P - r_del, 0) with the delayed
    surface ra, rb, rc at the same stage times (gain = 0: no cutting)."""
    always_inline()
    hdt = 0.5 * dt
    a1, a2 = accel(st, code, k0, k1, lp, q1, q2, v1, v2,
                    fa + cut_force(st, gain, h0, q1, q2, ra))
    q1b = q1 + hdt * v1
    q2b = q2 + hdt * v2
    v1b = v1 + hdt * a1
    v2b = v2 + hdt * a2
    b1, b2 = accel(st, code, k0, k1, lp, q1b, q2b, v1b, v2b,
                    fb + cut_force(st, gain, h0, q1b, q2b, rb))
    q1c = q1 + hdt * v1b
    q2c = q2 + hdt * v2b
    v1c = v1 + hdt * b1
    v2c = v2 + hdt * b2
    c1, c2 = accel(st, code, k0, k1, lp, q1c, q2c, v1c, v2c,
                    fb + cut_force(st, gain, h0, q1c, q2c, rb))
    q1d = q1 + dt * v1c
    q2d = q2 + dt * v2c
    v1d = v1 + dt * c1
    v2d = v2 + dt * c2
    e1, e2 = accel(st, code, k0, k1, lp, q1d, q2d, v1d, v2d,
                    fc + cut_force(st, gain, h0, q1d, q2d, rc))
    s = dt / 6.0
    return (q1 + s * (v1 + 2.0 * (v1b + v1c) + v1d),
            q2 + s * (v2 + 2.0 * (v2b + v2c) + v2d),
            v1 + s * (a1 + 2.0 * (b1 + c1) + e1),
            v2 + s * (a2 + 2.0 * (b2 + c2) + e2))


@njit(cache=True, error_model="numpy")
def lagrange4(f):
    """Weights of the nodes -1, 0, 1, 2 for cubic interpolation at 0 <= f < 1."""
    always_inline()
    return (-f * (f - 1.0) * (f - 2.0) / 6.0,
            (f + 1.0) * (f - 1.0) * (f - 2.0) / 2.0,
            -(f + 1.0) * f * (f - 2.0) / 2.0,
            (f + 1.0) * f * (f - 1.0) / 6.0)



def structure_tuple(structure) -> tuple:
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


def positive(name, value):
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
        q1, q2, v1, v2 = rk4_step(st, code, k0, k1, lp, q1, q2, v1, v2, dt,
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
    st = structure_tuple(structure)
    code, k0, k1, lp = law_args(law)
    dt = positive("dt", dt)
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
