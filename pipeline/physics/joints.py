"""Joint laws: restoring force of one guideway as a function of its deflection.

Every law offers the same interface (SI units: deflection in m, force in N):

- ``force(d)``      restoring force F(d), vectorized;
- ``stiffness(d)``  tangent stiffness dF/dd in N/m, vectorized;
- ``deflections(f)`` every deflection d with F(d) = f (a list per force value);
- ``monotonic``     True when F is strictly increasing (one static solution);
- ``kernel``        ``(code, params)``: a flat float64 description that the
  compiled time-domain kernel evaluates (see ``evaluate_kernel_law``).

Laws: ``HertzJoint`` (preloaded Hertzian guideway, SPEC 1), ``LinearJoint`` and
``TabulatedJoint`` (a force-deflection curve, e.g. from a manufacturer's
catalogue, monotonic or not).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: kernel codes understood by ``evaluate_kernel_law`` and the simulator
KERNEL_LINEAR, KERNEL_HERTZ, KERNEL_PPOLY = 0, 1, 2


@dataclass(frozen=True)
class LinearJoint:
    """Linear spring ``F = k d`` (the degenerate case: SLOP == linear lobes)."""

    k: float  # N/m
    monotonic: bool = True

    def force(self, d):
        return self.k * np.asarray(d, dtype=float)

    def stiffness(self, d):
        return np.full_like(np.asarray(d, dtype=float), self.k)

    def deflections(self, f):
        return [np.array([fi / self.k]) for fi in np.atleast_1d(f)]

    @property
    def kernel(self):
        return KERNEL_LINEAR, np.array([self.k], dtype=float)


@dataclass(frozen=True)
class HertzJoint:
    """Two preloaded ball rows in opposition (paper eq. 4-6, SPEC 1).

    ``k`` is the Hertz coefficient in N/m^1.5, ``preload`` the preload force
    Fp in N; the preload deflection is ``x0 = (Fp/k)^(2/3)``.
    """

    k: float  # N/m^1.5
    preload: float  # N
    monotonic: bool = True

    @property
    def x0(self) -> float:
        """Preload deflection in m."""
        return (self.preload / self.k) ** (2.0 / 3.0)

    @property
    def preload_loss_force(self) -> float:
        """Force at which one ball row unloads, 2^1.5 Fp, in N."""
        return 2.0**1.5 * self.preload

    def force(self, d):
        d = np.asarray(d, dtype=float)
        x0 = self.x0
        up = np.clip(x0 + d, 0.0, None)
        down = np.clip(x0 - d, 0.0, None)
        return self.k * (up**1.5 - down**1.5)

    def stiffness(self, d):
        d = np.asarray(d, dtype=float)
        x0 = self.x0
        up = np.clip(x0 + d, 0.0, None)
        down = np.clip(x0 - d, 0.0, None)
        return 1.5 * self.k * (np.sqrt(up) + np.sqrt(down))

    def deflections(self, f):
        f = np.atleast_1d(np.asarray(f, dtype=float))
        return [np.array([d]) for d in _invert_monotonic(self, f)]

    @property
    def kernel(self):
        return KERNEL_HERTZ, np.array([self.k, self.x0], dtype=float)


@dataclass(frozen=True)
class TabulatedJoint:
    """Force-deflection curve through tabulated points (shape-preserving
    piecewise cubic, continuous with a continuous slope; linear beyond the
    table with the end slopes). Non-monotonic curves are allowed: their
    falling parts are statically unstable and the static solver finds every
    stable branch."""

    deflection: np.ndarray  # m, strictly increasing
    force_table: np.ndarray  # N
    source: str = ""
    _pp: object = field(init=False, repr=False, compare=False)  # scipy PchipInterpolator

    def __post_init__(self):
        d = np.asarray(self.deflection, dtype=float)
        f = np.asarray(self.force_table, dtype=float)
        if d.ndim != 1 or d.shape != f.shape or d.size < 3:
            raise ValueError(f"joint table {self.source}: needs at least 3 (deflection, force) rows")
        if np.any(np.diff(d) <= 0):
            raise ValueError(f"joint table {self.source}: deflection must be strictly increasing")
        if not (d[0] < 0 < d[-1]):
            raise ValueError(
                f"joint table {self.source}: deflection must span both sides of 0 "
                f"(got {d[0]:.3g} .. {d[-1]:.3g} m)")
        from scipy.interpolate import PchipInterpolator  # imported here: slow, and only this law needs it

        pp = PchipInterpolator(d, f, extrapolate=False)
        f0 = float(pp(0.0))
        if abs(f0) > 1e-6 * np.max(np.abs(f)):
            raise ValueError(
                f"joint table {self.source}: force at zero deflection is {f0:.4g} N; the table is "
                "measured from the preloaded equilibrium, so F(0) must be 0")
        object.__setattr__(self, "_pp", pp)

    @classmethod
    def from_csv(cls, path: str | Path) -> "TabulatedJoint":
        """Read a CSV with a header naming the units: ``deflection_um`` or
        ``deflection_m``, and ``force_N`` or ``force_kN``."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"joint table not found: {path}")
        with path.open() as fh:
            header = [h.strip() for h in fh.readline().split(",")]
        scales = {"deflection_um": 1e-6, "deflection_m": 1.0, "force_N": 1.0, "force_kN": 1e3}
        if len(header) != 2 or header[0] not in scales or header[1] not in scales:
            raise ValueError(
                f"joint table {path}: header must be 'deflection_um|deflection_m,force_N|force_kN', "
                f"got {','.join(header)!r}")
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        return cls(data[:, 0] * scales[header[0]], data[:, 1] * scales[header[1]], source=str(path))

    @property
    def monotonic(self) -> bool:
        """Strictly increasing data: the shape-preserving cubic is then increasing too."""
        return bool(np.all(np.diff(self.force_table) > 0))

    def _ends(self):
        d = np.asarray(self.deflection, dtype=float)
        f = np.asarray(self.force_table, dtype=float)
        slope = self._pp.derivative()
        return d[0], f[0], float(slope(d[0])), d[-1], f[-1], float(slope(d[-1]))

    def force(self, d):
        d = np.asarray(d, dtype=float)
        d_lo, f_lo, s_lo, d_hi, f_hi, s_hi = self._ends()
        inside = self._pp(np.clip(d, d_lo, d_hi))
        return np.where(d < d_lo, f_lo + s_lo * (d - d_lo), np.where(d > d_hi, f_hi + s_hi * (d - d_hi), inside))

    def stiffness(self, d):
        d = np.asarray(d, dtype=float)
        d_lo, _, s_lo, d_hi, _, s_hi = self._ends()
        inside = self._pp.derivative()(np.clip(d, d_lo, d_hi))
        return np.where(d < d_lo, s_lo, np.where(d > d_hi, s_hi, inside))

    def deflections(self, f):
        d_lo, f_lo, s_lo, d_hi, f_hi, s_hi = self._ends()
        out = []
        for fi in np.atleast_1d(np.asarray(f, dtype=float)):
            roots = list(self._pp.solve(fi, discontinuity=False, extrapolate=False))
            if s_lo > 0 and fi < f_lo:
                roots.append(d_lo + (fi - f_lo) / s_lo)
            if s_hi > 0 and fi > f_hi:
                roots.append(d_hi + (fi - f_hi) / s_hi)
            out.append(np.unique(np.round(np.asarray(roots, dtype=float), 15)))
        return out

    @property
    def kernel(self):
        """Piecewise cubic in local coordinates: params = [n, breaks(n+1), c(4*n)]
        plus linear extrapolation data taken from the end pieces."""
        pp = self._pp
        n = pp.c.shape[1]
        return KERNEL_PPOLY, np.concatenate([[n], pp.x, pp.c.T.ravel()]).astype(float)


def evaluate_kernel_law(code: int, params: np.ndarray, d: float) -> tuple[float, float]:
    """Force and tangent stiffness from a kernel description (reference
    implementation in plain Python; the simulator compiles the same formulas)."""
    if code == KERNEL_LINEAR:
        return params[0] * d, params[0]
    if code == KERNEL_HERTZ:
        k, x0 = params
        up, down = max(x0 + d, 0.0), max(x0 - d, 0.0)
        return k * (up**1.5 - down**1.5), 1.5 * k * (up**0.5 + down**0.5)
    n = int(params[0])
    x = params[1:n + 2]
    c = params[n + 2:].reshape(n, 4)
    if d <= x[0]:
        f, s = c[0, 3], c[0, 2]
        return f + s * (d - x[0]), s
    if d >= x[-1]:
        i, t = n - 1, x[-1] - x[-2]
        a, b, cc, e = c[i]
        f = ((a * t + b) * t + cc) * t + e
        s = (3 * a * t + 2 * b) * t + cc
        return f + s * (d - x[-1]), s
    i = int(np.searchsorted(x, d, side="right") - 1)
    t = d - x[i]
    a, b, cc, e = c[i]
    return ((a * t + b) * t + cc) * t + e, (3 * a * t + 2 * b) * t + cc


def _invert_monotonic(law, f: np.ndarray) -> np.ndarray:
    """Deflections of a strictly increasing law for an array of forces
    (vectorized bracketed Newton)."""
    lo = np.full_like(f, -1e-6)
    hi = np.full_like(f, 1e-6)
    for _ in range(200):  # expand the brackets
        bad_lo = law.force(lo) > f
        bad_hi = law.force(hi) < f
        if not (bad_lo.any() or bad_hi.any()):
            break
        lo = np.where(bad_lo, 2 * lo, lo)
        hi = np.where(bad_hi, 2 * hi, hi)
    d = 0.5 * (lo + hi)
    for _ in range(100):
        r = law.force(d) - f
        lo = np.where(r < 0, d, lo)
        hi = np.where(r > 0, d, hi)
        step = d - r / law.stiffness(d)
        d_new = np.where((step > lo) & (step < hi), step, 0.5 * (lo + hi))
        if np.all(np.abs(d_new - d) <= 1e-15 + 1e-12 * np.abs(d)):
            return d_new
        d = d_new
    return d


def make_joint(cfg) -> HertzJoint | LinearJoint | TabulatedJoint:
    """Build the joint law named by ``cfg.law`` ("hertz", "linear", "tabulated")."""
    law = getattr(cfg.law, "value", str(cfg.law))  # an Enum from the typed config, or a str
    if law == "hertz":
        return HertzJoint(k=float(cfg.k), preload=float(cfg.preload))
    if law == "linear":
        return LinearJoint(k=float(cfg.stiffness))
    if law == "tabulated":
        return TabulatedJoint.from_csv(cfg.table)
    raise ValueError(f"joint.law={law!r}: allowed are 'hertz', 'linear', 'tabulated'")
