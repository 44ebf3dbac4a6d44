"""Static nonlinear analysis: equilibria of the structure under a tool X-force.

Equilibrium: ``R(q, F) = A^T f(A q) - p F = 0`` (joint forces f from the joint
law, ``A`` the joint matrix, ``p`` the tool vector). The solver is general (it
uses only ``A``, ``p`` and the law, never the closed-form split, so a
statically indeterminate structure plugs in the same way):

1. pseudo-arclength continuation of the equilibrium path from the unloaded
   state ``q = 0, F = 0`` up to the largest requested load; arclength rather
   than plain load stepping follows a non-monotonic law (tabulated curve)
   through its folds, where the load turns back;
2. every crossing of the path with a requested load is polished by Newton's
   method at that fixed load (vectorized over all crossings);
3. a solution is statically stable when its tangent stiffness matrix
   ``A^T diag(k) A`` is positive definite; unstable ones are dropped;
4. each stable stretch of the path is a *branch*, numbered in path order from
   the unloaded state (0 is the branch of the unloaded slide); the numbers do
   not depend on which loads are asked for, so solutions computed for
   different load ranges line up; a load that the path crosses on several
   stable stretches has several stable solutions, one per branch.

Limitation (documented): equilibria not connected to the unloaded state by the
path (isolated loops) are not found; for the slide on two guideways every
equilibrium lies on the path as long as at most one guideway's law folds within
the load range.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import SolverError
from .structure import assemble


@dataclass
class StaticSolution:
    """Stable equilibria per branch and load; NaN where a branch has no
    solution at that load. Shapes: (branch, load, dof|joint)."""

    load: np.ndarray  # (L,) N
    q: np.ndarray  # (B, L, n_dof) generalized displacements (m, rad)
    deflection: np.ndarray  # (B, L, J) m
    joint_force: np.ndarray  # (B, L, J) N
    stiffness: np.ndarray  # (B, L, J) N/m, tangent
    branch: np.ndarray  # (B,) id of each branch: its stable stretch's number along the path from the origin

    @property
    def n_branch(self) -> int:
        return self.q.shape[0]


def _residual(structure, law, q, force):
    a, p = structure.joint_matrix, structure.tool_vector
    d = q @ a.T
    return law.force(d) @ a - np.multiply.outer(force, p)


def _tangent(structure, law, q):
    return assemble(structure, law.stiffness(q @ structure.joint_matrix.T))


#: a path point whose residual (of the scaled load) Newton no longer halves is converged
#: when it is below this: the floor of the law's arithmetic, above _trace_path's tol only
#: where the law's terms dwarf the load
_RESID_FLOOR = 1e-8


def _trace_path(structure, law, f_max, *, ds_max=0.02, max_steps=20000, tol=1e-12):
    """Equilibrium path points (q, F) from the origin to F > f_max."""
    a, p = structure.joint_matrix, structure.tool_vector
    n = a.shape[1]
    k0 = _tangent(structure, law, np.zeros(n))
    # the linear response at f_max, each DOF at least 1e-3 of the most it can be (Cauchy-Schwarz:
    # |q_i| <= f_max sqrt(K0^-1_ii p^T K0^-1 p)): a DOF the tool force leaves at rest (the tool at
    # the centre of stiffness for x) gave a scale of 1e-30, a singular Jacobian and a path that
    # never got anywhere ('did not reach the load')
    k0_inv = np.linalg.inv(k0)
    bound = f_max * np.sqrt(np.abs(np.diag(k0_inv)) * abs(p @ k0_inv @ p))
    q_scale = np.maximum(np.abs(np.linalg.solve(k0, p * f_max)), 1e-3 * bound)
    scale = np.append(q_scale, f_max)  # y = (q, F) / scale

    def resid(y):
        q, f = y[:n] * q_scale, y[n] * f_max
        return (law.force(a @ q) @ a - p * f) / f_max

    def jac(y):
        q = y[:n] * q_scale
        kt = assemble(structure, law.stiffness(a @ q))
        return np.hstack([kt * q_scale / f_max, -p[:, None]])

    y = np.zeros(n + 1)
    t = np.append(np.zeros(n), 1.0)
    ds = ds_max / 4
    points = [y.copy()]
    for _ in range(max_steps):
        j = jac(y)
        t_new = np.linalg.solve(np.vstack([j, t]), np.append(np.zeros(n), 1.0))
        t = t_new / np.linalg.norm(t_new)
        for _attempt in range(30):
            y_pred = y + ds * t
            z = y_pred.copy()
            ok = False
            r_prev = np.inf
            for it in range(12):
                r = np.append(resid(z), t @ (z - y_pred))
                r_max = np.max(np.abs(r))
                # converged: below tol, or stalled at the residual's own floor (Newton no longer
                # halves it) when that is small: eps times the law's terms, a table's value at its
                # interval origin (3e7 N for an interval of 0.5 m), can lie above tol when those
                # dwarf the load
                if r_max < tol or (r_max < _RESID_FLOOR and r_max > 0.5 * r_prev):
                    ok = True
                    break
                r_prev = r_max
                z = z - np.linalg.solve(np.vstack([jac(z), t]), r)
            if ok:
                break
            ds /= 2
        else:
            raise SolverError("static continuation failed: the step size fell below any useful value")
        y = z
        points.append(y.copy())
        ds = min(ds * (1.5 if it <= 3 else 1.0), ds_max)
        if y[n] > 1.0 + 2 * ds_max:
            break
    else:
        raise SolverError(f"static continuation did not reach the load {f_max:g} N in {max_steps} steps")
    pts = np.array(points) * scale
    return pts[:, :n], pts[:, n]


def _newton_fixed_load(structure, law, q, force, iters=50):
    for _ in range(iters):
        r = _residual(structure, law, q, force)
        kt = _tangent(structure, law, q)
        dq = np.linalg.solve(kt, r[..., None])[..., 0]
        q = q - dq
        if np.all(np.abs(dq) <= 1e-16 + 1e-13 * np.abs(q)):
            break
    return q


def _within_the_law(law, structure, loads, d) -> None:
    """Refuse a stable equilibrium whose joint deflection lies beyond where the law is given
    (``law.defined_span()``: a table's first and last deflection): its stiffness, the
    linearization SLOP rests on, would be the law's continuation, a guess (a table sampled
    from the Hertz law over +-5 um moved the SLOP boundary by up to 1.3 mm at 9.3 um)."""
    span = law.defined_span()
    if span is None:
        return
    lo, hi = span
    with np.errstate(invalid="ignore"):
        beyond = (d < lo) | (d > hi)  # (branch, load, joint); NaN (no solution) is not beyond
    if not beyond.any():
        return
    b, li, j = (int(i[0]) for i in np.nonzero(beyond))
    need = []
    if np.nanmin(d) < lo:
        need.append(f"down to {np.nanmin(d) * 1e6:.3g} um")
    if np.nanmax(d) > hi:
        need.append(f"up to {np.nanmax(d) * 1e6:.3g} um")
    raise SolverError(
        f"the static equilibrium at a tool X-force of {loads[li]:g} N deflects joint {j + 1} "
        f"({structure.joint_labels[j]}) by {d[b, li, j] * 1e6:.3g} um, beyond the {law.describe()}, "
        f"which is given from {lo * 1e6:.3g} to {hi * 1e6:.3g} um; beyond its table the law is only "
        "continued linearly with its end slopes, a guess the results would rest on: extend "
        f"the table {' and '.join(need)} (the joints' range up to {np.max(loads):g} N), or lower "
        "the loads (chip widths, feeds)")


def solve_static(structure, law, loads) -> StaticSolution:
    """Every stable equilibrium of ``structure`` with joint law ``law`` at each
    tool X-force in ``loads`` (N, non-negative)."""
    loads = np.asarray(loads, dtype=float)
    if loads.ndim != 1 or loads.size == 0:
        raise ValueError("loads must be a non-empty 1-D array")
    if np.any(loads < 0):
        raise ValueError("loads must be >= 0 N")
    a = structure.joint_matrix
    n = a.shape[1]
    f_max = max(float(loads.max()), 1.0)
    # a law that folds needs a fine path near its folds, where a stable solution exists
    # only up to the fold load: 0.2 % of the load range per step instead of 2 %
    q_path, f_path = _trace_path(structure, law, f_max, ds_max=0.02 if law.monotonic else 0.002)

    # stability along the path, and stable stretches numbered in path order
    kt_path = _tangent(structure, law, q_path)
    stable_path = np.all(np.linalg.eigvalsh(kt_path) > 0, axis=-1)
    stretch = np.cumsum(np.r_[stable_path[0], stable_path[1:] & ~stable_path[:-1]]) - 1

    # crossings of the path with each requested load
    f0, f1 = f_path[:-1, None], f_path[1:, None]
    lo, hi = np.minimum(f0, f1), np.maximum(f0, f1)
    seg, li = np.nonzero((lo <= loads) & (loads <= hi) & (hi > lo))
    # a load hit exactly at a path point is crossed by two segments: keep one
    exact_end = (loads[li] == f_path[seg + 1]) & (seg + 1 < len(f_path) - 1)
    seg, li = seg[~exact_end], li[~exact_end]
    t = (loads[li] - f_path[seg]) / (f_path[seg + 1] - f_path[seg])
    q_guess = q_path[seg] + t[:, None] * (q_path[seg + 1] - q_path[seg])
    q_sol = _newton_fixed_load(structure, law, q_guess, loads[li])
    ok = np.all(np.linalg.eigvalsh(_tangent(structure, law, q_sol)) > 0, axis=-1)
    ok &= np.all(np.abs(_residual(structure, law, q_sol, loads[li])) <= 1e-8 * np.maximum(loads[li], 1.0)[:, None], axis=-1)
    # branch of a crossing: the stable stretch it lies on
    br_of = np.where(stable_path[seg], stretch[seg], stretch[seg + 1])
    seg, li, q_sol, br_of = seg[ok], li[ok], q_sol[ok], br_of[ok]
    branches = np.unique(br_of)
    b_index = np.searchsorted(branches, br_of)

    n_b, n_l = max(len(branches), 1), loads.size
    q = np.full((n_b, n_l, n), np.nan)
    q[b_index, li] = q_sol
    d = q @ a.T
    with np.errstate(invalid="ignore"):
        f = law.force(d)
        k = law.stiffness(d)
    nan = np.isnan(d)
    f[nan], k[nan] = np.nan, np.nan
    missing = np.all(np.isnan(q[..., 0]), axis=0)
    if missing.any():
        raise SolverError(f"no stable static solution at loads {loads[missing][:5]} N")
    _within_the_law(law, structure, loads, d)
    ids = branches if len(branches) else np.array([0])
    return StaticSolution(load=loads, q=q, deflection=d, joint_force=f, stiffness=k, branch=ids.astype(np.int64))
