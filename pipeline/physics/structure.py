"""Rigid slide on two guideways (SPEC 2, paper eq. 7-14).

Generalized coordinates ``q = [x, theta]`` (m, rad). Joint deflections are
``d = A q`` with one row of ``A`` per joint; the tool deflection is
``x_P = p . q``. Every matrix below follows from ``A``, ``p`` and the joint
stiffnesses/damping, so a structure with other joints only needs its own
``A``, ``p`` and ``M``.

All functions broadcast over leading axes of the joint stiffness array
``k`` (shape ``(..., n_joints)``), so a whole load grid is handled at once.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True)
class Slide:
    mass: float  # kg
    inertia: float  # kg m^2
    l1: float  # m, guideway 1 at -l1
    l2: float  # m, guideway 2 at +l2
    l3: float  # m, tool tip at +l3
    b1: float  # N s/m
    b2: float  # N s/m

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
        return 2

    def assemble(self, joint_values: np.ndarray) -> np.ndarray:
        """``A^T diag(c) A`` for joint coefficients c (stiffness or damping),
        shape (..., 2) -> (..., 2, 2)."""
        a = self.joint_matrix
        c = np.asarray(joint_values, dtype=float)
        return np.einsum("ji,...j,jk->...ik", a, c, a)

    def stiffness_matrix(self, k: np.ndarray) -> np.ndarray:
        return self.assemble(k)

    @property
    def damping_matrix(self) -> np.ndarray:
        return self.assemble(self.damping)

    def load_split(self, tool_force) -> np.ndarray:
        """Closed-form joint forces of the statically determinate slide,
        shape (..., 2): F1 = F (l2 - l3)/(l1 + l2), F2 = F (l1 + l3)/(l1 + l2)."""
        f = np.asarray(tool_force, dtype=float)[..., None]
        s = self.l1 + self.l2
        return f * np.array([(self.l2 - self.l3) / s, (self.l1 + self.l3) / s])


def make_structure(cfg) -> Slide:
    """Build the slide from the ``structure`` config group (lengths in mm there)."""
    return Slide(mass=float(cfg.mass), inertia=float(cfg.inertia), l1=float(cfg.l1) * 1e-3,
                 l2=float(cfg.l2) * 1e-3, l3=float(cfg.l3) * 1e-3, b1=float(cfg.b1), b2=float(cfg.b2))


def receptance(structure: Slide, k: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Tool-point receptance G_xx(w) = p^T (K - w^2 M + i w B)^-1 p in m/N.

    ``k`` has shape (..., 2); ``omega`` (rad/s) shape (n,); the result has
    shape (..., n). The 2x2 inverse is written out (vectorized over the grid).
    """
    k = np.asarray(k, dtype=float)
    kk = structure.stiffness_matrix(k.reshape(-1, k.shape[-1]))
    out = np.empty((kk.shape[0], np.size(omega)), dtype=np.complex128)
    _receptance_kernel(kk, structure.mass_matrix, structure.damping_matrix, structure.tool_vector,
                       np.asarray(omega, dtype=float).ravel(), out)
    return out.reshape(k.shape[:-1] + (np.size(omega),))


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


def modes(structure: Slide, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undamped natural frequencies |lambda|/2pi (Hz) and damping ratios (1) of the
    linearization with joint stiffnesses ``k`` (..., 2), sorted by frequency,
    from the state-space eigenproblem."""
    k = np.asarray(k, dtype=float)
    kk = structure.stiffness_matrix(k)
    m_inv = np.linalg.inv(structure.mass_matrix)
    bb = structure.damping_matrix
    n = kk.shape[-1]
    shape = kk.shape[:-2]
    state = np.zeros(shape + (2 * n, 2 * n))
    state[..., :n, n:] = np.eye(n)
    state[..., n:, :n] = -m_inv @ kk
    state[..., n:, n:] = -m_inv @ bb
    lam = np.linalg.eigvals(state)
    lam = np.where(lam.imag >= 0, lam, np.conj(lam))
    lam = np.sort_complex(lam)[..., ::2]  # each conjugate pair once
    wn = np.abs(lam)
    zeta = -lam.real / wn
    order = np.argsort(wn, axis=-1)
    wn = np.take_along_axis(wn, order, -1)
    zeta = np.take_along_axis(zeta, order, -1)
    return wn / (2 * np.pi), zeta
