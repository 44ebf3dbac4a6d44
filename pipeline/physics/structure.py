"""Structures: what a machine structure must say about itself, and the rigid
slide on two guideways (paper eq. 7-14).

A structure (``Structure`` protocol) has ``n_dof`` generalized coordinates q,
joints with deflections ``d = A q`` (``joint_matrix`` A, one row per joint,
labelled by ``joint_labels``), a tool deflection ``x_P = p . q``
(``tool_vector`` p), a ``mass_matrix`` M and viscous joint dampers
``damping`` b. Everything else follows from these: the tangent stiffness
matrix ``A^T diag(k) A``, the damping matrix, the tool-point receptance and
the modes, for any number of DOFs and joints. The static solver needs only A,
p and the joint law, so a statically indeterminate structure plugs in.

What is still 2-DOF-only: the compiled time-domain integrators (unrolled for
two DOFs and two joints); ``integrable`` says whether a structure fits them.

All functions broadcast over leading axes of the joint stiffness array
``k`` (shape ``(..., n_joints)``), so a whole load grid is handled at once.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from . import ParameterError
from .jit import njit

#: DOFs and joints of the compiled time-domain integrators
INTEGRATOR_DOFS, INTEGRATOR_JOINTS = 2, 2


@runtime_checkable
class Structure(Protocol):
    n_dof: int
    joint_labels: tuple[str, ...]

    @property
    def joint_matrix(self) -> np.ndarray: ...

    @property
    def tool_vector(self) -> np.ndarray: ...

    @property
    def mass_matrix(self) -> np.ndarray: ...

    @property
    def damping(self) -> np.ndarray: ...


def assemble(structure, joint_values) -> np.ndarray:
    """``A^T diag(c) A`` for joint coefficients c (stiffness or damping),
    shape (..., J) -> (..., n, n)."""
    a = np.asarray(structure.joint_matrix, dtype=float)
    c = np.asarray(joint_values, dtype=float)
    return np.einsum("ji,...j,jk->...ik", a, c, a)


def integrable(structure) -> str | None:
    """None if the compiled integrators handle ``structure``, else why not."""
    a = np.asarray(structure.joint_matrix)
    if a.shape != (INTEGRATOR_JOINTS, INTEGRATOR_DOFS):
        return (f"the compiled time-domain integrators handle {INTEGRATOR_DOFS} DOFs and "
                f"{INTEGRATOR_JOINTS} joints; this structure has {a.shape[1]} DOFs and {a.shape[0]} joints")
    return None


@dataclass(frozen=True)
class Slide:
    """Rigid slide on two guideways: q = [x, theta] (m, rad), guideway 1 at
    -l1, guideway 2 at +l2, the tool at +l3 from the centre of gravity."""

    mass: float  # kg
    inertia: float  # kg m^2
    l1: float  # m, guideway 1 at -l1
    l2: float  # m, guideway 2 at +l2
    l3: float  # m, tool tip at +l3
    b1: float  # N s/m
    b2: float  # N s/m

    n_dof = 2
    joint_labels = ("guideway 1 at -l1", "guideway 2 at +l2")

    def __post_init__(self):
        for key, value, unit, hi in (("mass", self.mass, "kg", 1e6), ("inertia", self.inertia, "kg m^2", 1e6),
                                     ("l1", self.l1, "m", 100.0), ("l2", self.l2, "m", 100.0),
                                     ("l3", self.l3, "m", 100.0)):
            if not (np.isfinite(value) and 0 < value <= hi):
                raise ParameterError(key, f"{value!r} {unit}: must be > 0 and at most {hi:g} {unit}")
        for key, value in (("b1", self.b1), ("b2", self.b2)):
            if not (np.isfinite(value) and 0 <= value <= 1e9):
                raise ParameterError(key, f"{value!r} N s/m: must be between 0 and 1e9 N s/m")

    @property
    def joint_matrix(self) -> np.ndarray:
        """``A``: joint deflections d = A q."""
        return np.array([[1.0, -self.l1], [1.0, self.l2]])

    @property
    def tool_vector(self) -> np.ndarray:
        """``p``: tool deflection x_P = p . q, and generalized force of a tool X-force."""
        return np.array([1.0, self.l3])

    @property
    def mass_matrix(self) -> np.ndarray:
        return np.diag([self.mass, self.inertia])

    @property
    def damping(self) -> np.ndarray:
        """Joint damping coefficients (N s/m)."""
        return np.array([self.b1, self.b2])

    @property
    def n_joints(self) -> int:
        return len(self.joint_labels)

    def assemble(self, joint_values: np.ndarray) -> np.ndarray:
        return assemble(self, joint_values)

    def stiffness_matrix(self, k: np.ndarray) -> np.ndarray:
        return assemble(self, k)

    @property
    def damping_matrix(self) -> np.ndarray:
        return assemble(self, self.damping)

    def load_split(self, tool_force) -> np.ndarray:
        """Closed-form joint forces of the statically determinate slide,
        shape (..., 2): F1 = F (l2 - l3)/(l1 + l2), F2 = F (l1 + l3)/(l1 + l2)."""
        f = np.asarray(tool_force, dtype=float)[..., None]
        s = self.l1 + self.l2
        return f * np.array([(self.l2 - self.l3) / s, (self.l1 + self.l3) / s])


def receptance(structure, k: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Tool-point receptance G_xx(w) = p^T (K - w^2 M + i w B)^-1 p in m/N.

    ``k`` has shape (..., J); ``omega`` (rad/s) shape (n,); the result has
    shape (..., n). Two DOFs: the 2x2 inverse written out in a compiled loop
    (the fast path); more DOFs: a batched linear solve.
    """
    k = np.asarray(k, dtype=float)
    omega = np.asarray(omega, dtype=float).ravel()
    kk = assemble(structure, k.reshape(-1, k.shape[-1]))
    m = np.asarray(structure.mass_matrix, dtype=float)
    bb = assemble(structure, structure.damping)
    p = np.asarray(structure.tool_vector, dtype=float)
    if p.size == 2:
        out = np.empty((kk.shape[0], omega.size), dtype=np.complex128)
        _receptance_kernel(kk, m, bb, p, omega, out)
    else:
        dyn = (kk[:, None] - (omega**2)[None, :, None, None] * m + 1j * omega[None, :, None, None] * bb)
        rhs = np.broadcast_to(p.astype(complex), dyn.shape[:-1])[..., None]
        out = (np.linalg.solve(dyn, rhs)[..., 0] @ p)
    return out.reshape(k.shape[:-1] + (omega.size,))


@njit(cache=True)
def _receptance_kernel(kk, m, bb, p, omega, out):
    """p^T D^-1 p with D = K - w^2 M + i w B, the 2x2 inverse written out (one pass)."""
    p0, p1 = p[0], p[1]
    for r in range(kk.shape[0]):
        for i in range(omega.size):
            w = omega[i]
            a = complex(kk[r, 0, 0] - w * w * m[0, 0], w * bb[0, 0])
            b = complex(kk[r, 0, 1] - w * w * m[0, 1], w * bb[0, 1])
            c = complex(kk[r, 1, 0] - w * w * m[1, 0], w * bb[1, 0])
            d = complex(kk[r, 1, 1] - w * w * m[1, 1], w * bb[1, 1])
            out[r, i] = (p0 * p0 * d - p0 * p1 * (b + c) + p1 * p1 * a) / (a * d - b * c)


def modes(structure, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undamped natural frequencies (Hz) and damping ratios (1) of the
    linearization with joint stiffnesses ``k`` (..., J), sorted by frequency,
    from the state-space eigenproblem.

    A mode is a pair of eigenvalues (la, lb) of the state matrix, with
    la lb = wn^2 and la + lb = -2 zeta wn: a conjugate pair for an
    underdamped mode (wn = |la|), two real ones for an overdamped mode (wn =
    sqrt(la lb), zeta > 1). Real eigenvalues are paired by their mode shapes
    (the configuration part of the eigenvectors, most nearly parallel first:
    under proportional damping the two eigenvalues of a mode share its shape
    exactly); taking one of them alone gave an overdamped mode zeta = 1 and
    wn = |la|, which could be far below the band the lobes check. Whatever
    the pairing, the product of the wn^2 is det(M^-1 K) and the sum of the
    2 zeta wn is trace(M^-1 B)."""
    k = np.asarray(k, dtype=float)
    kk = assemble(structure, k)
    m_inv = np.linalg.inv(np.asarray(structure.mass_matrix, dtype=float))
    bb = assemble(structure, structure.damping)
    n = kk.shape[-1]
    shape = kk.shape[:-2]
    state = np.zeros(shape + (2 * n, 2 * n))
    state[..., :n, n:] = np.eye(n)
    state[..., n:, :n] = -m_inv @ kk
    state[..., n:, n:] = -m_inv @ bb
    state = state.reshape((-1, 2 * n, 2 * n))
    lam = np.linalg.eigvals(state)
    real = np.flatnonzero((lam.imag == 0.0).any(axis=-1))  # an overdamped mode: those rows one by one (rare)
    lam = np.where(lam.imag >= 0, lam, np.conj(lam))
    lam = np.sort_complex(lam)[..., ::2]  # each conjugate pair once
    wn = np.abs(lam)
    zeta = -lam.real / wn
    if real.size:
        lam_r, vec = np.linalg.eig(state[real])
        for r, row in enumerate(real):
            wn[row], zeta[row] = _paired(lam_r[r], vec[r, :n])
    order = np.argsort(wn, axis=-1)
    wn = np.take_along_axis(wn, order, -1).reshape(shape + (n,))
    zeta = np.take_along_axis(zeta, order, -1).reshape(shape + (n,))
    return wn / (2 * np.pi), zeta


def _paired(lam: np.ndarray, shapes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wn rad/s, zeta) of the modes of one state matrix's eigenvalues ``lam``
    (2n,) with the configuration parts ``shapes`` (n, 2n) of its eigenvectors:
    each conjugate pair once (wn = |la|, as for the rows without real
    eigenvalues), the real eigenvalues paired by their shapes."""
    real = np.flatnonzero(lam.imag == 0.0)
    upper = np.flatnonzero(lam.imag > 0.0)
    wn = [abs(lam[i]) for i in upper]
    zeta = [-lam[i].real / abs(lam[i]) for i in upper]
    if real.size:
        v = shapes[:, real].real
        v = v / np.linalg.norm(v, axis=0)
        left = list(range(real.size))
        cos = np.abs(v.T @ v)
        while len(left) >= 2:  # the most nearly parallel shapes of the eigenvalues left
            sub = cos[np.ix_(left, left)] - 2.0 * np.eye(len(left))
            a, b = np.unravel_index(np.argmax(sub), sub.shape)
            ia, ib = left[a], left[b]
            la, lb = lam[real[ia]].real, lam[real[ib]].real
            wn.append(np.sqrt(la * lb))
            zeta.append(-(la + lb) / (2.0 * wn[-1]))
            left = [i for i in left if i not in (ia, ib)]
    return np.array(wn), np.array(zeta)
