"""Joint laws: restoring force of one guideway as a function of its deflection.

Every law is one class deriving from ``JointLaw`` (SI units: deflection in m,
force in N) and registers itself by its ``name``. A law carries:

- ``Config``: the schema of its configuration group (``conf/joint/<name>.yaml``
  names it in its defaults list); only the keys this law uses, each numeric one
  with its units and its domain as field metadata (``{"units": "N", "domain":
  "(0, inf)"}``: an interval, read by pipeline.config and a study's check);
- ``from_config(values)``: the law from its configuration values (a plain dict,
  SI already), checking its own parameters (``ParameterError`` names the key);
- ``identity(values)``: what a cache key is made of (the table's content, not
  its path, for a tabulated law);
- the numpy form: ``force(d)``, ``stiffness(d)`` (tangent dF/dd, N/m),
  ``deflections(f)`` (every d with F(d) = f), ``monotonic``;
- ``kernel``: ``(code, params)``, its compiled twin for the time-domain
  integrator: one of the named codes of ``kernel_laws`` with a flat float64
  parameter vector (a new law maps onto a code there, often exactly onto the
  piecewise cubic, or adds one to that file);
- figure hints: ``describe()`` (one line with units), ``plot_half_span(d)``,
  ``landmarks()`` (deflections worth marking), ``landmark_forces()``
  (joint forces worth marking), ``table_points()``.

Laws here: ``HertzJoint`` (preloaded Hertzian guideway, paper eq. 4-6),
``LinearJoint`` (the degenerate case: SLOP == linear lobes) and
``TabulatedJoint`` (a force-deflection curve, e.g. a manufacturer's
catalogue, monotonic or not).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from . import ParameterError
from .kernel_laws import HERTZ, LINEAR, PPOLY

#: every registered law by name (filled by ``JointLaw.__init_subclass__``)
LAWS: dict[str, type["JointLaw"]] = {}

_MISSING = "???"  # OmegaConf's marker of a mandatory value


class JointLaw:
    """Base of the joint laws; see the module docstring for the interface."""

    name: ClassVar[str] = ""
    Config: ClassVar[type]
    monotonic: bool = True

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.__dict__.get("name"):
            LAWS[cls.name] = cls

    # -- configuration -------------------------------------------------------
    @classmethod
    def from_config(cls, values: dict) -> "JointLaw":
        return cls(**{k: v for k, v in values.items() if k != "law"})

    @classmethod
    def identity(cls, values: dict) -> dict:
        return {k: (float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v)
                for k, v in values.items()}

    # -- numpy form ------------------------------------------------------------
    def force(self, d):
        raise NotImplementedError

    def stiffness(self, d):
        raise NotImplementedError

    def deflections(self, f):
        """Every deflection d with F(d) = f, a 1-D array per force value (a
        strictly increasing law: one each, by bracketed Newton)."""
        f = np.atleast_1d(np.asarray(f, dtype=float))
        return [np.array([d]) for d in _invert_monotonic(self, f)]

    @property
    def kernel(self) -> tuple[int, np.ndarray]:
        raise NotImplementedError

    # -- figures ---------------------------------------------------------------
    def describe(self) -> str:
        return self.name

    def plot_half_span(self, d_op) -> float:
        """Half width (m) of the deflection range worth plotting around the
        operating deflections ``d_op``."""
        return max(1.5 * float(np.nanmax(np.abs(d_op))) if np.size(d_op) else 0.0, 1e-6)

    def landmarks(self) -> list[tuple[float, str]]:
        return []

    def landmark_forces(self) -> list[tuple[float, str]]:
        return []

    def table_points(self):
        return None

    def defined_span(self) -> tuple[float, float] | None:
        """(lowest, highest) deflection in m where the law is given, or None (everywhere).
        Beyond it the law is continued by a guess (a table: linearly with its end slopes);
        the static solver refuses an operating point there."""
        return None


def _positive(key, value, unit, lo=0.0, hi=np.inf):
    v = float(value)
    if not np.isfinite(v) or v <= lo:
        raise ParameterError(key, f"{value!r}: must be a finite number > {lo:g} {unit}")
    if v > hi:
        raise ParameterError(key, f"{value!r}: implausible, at most {hi:g} {unit}")
    return v


@dataclass(frozen=True)
class LinearJoint(JointLaw):
    """Linear spring ``F = k d``."""

    name: ClassVar[str] = "linear"

    @dataclass
    class Config:
        law: str = "linear"
        stiffness: float = field(default=5.995083e7, metadata={"units": "N/m", "domain": "(0, inf)"})

    k: float  # N/m
    monotonic: bool = True

    def __post_init__(self):
        _positive("stiffness", self.k, "N/m", hi=1e13)

    @classmethod
    def from_config(cls, values):
        return cls(k=float(values["stiffness"]))

    def force(self, d):
        return self.k * np.asarray(d, dtype=float)

    def stiffness(self, d):
        return np.full_like(np.asarray(d, dtype=float), self.k)

    def deflections(self, f):
        return [np.array([fi / self.k]) for fi in np.atleast_1d(f)]

    @property
    def kernel(self):
        return LINEAR, np.array([self.k], dtype=float)

    def describe(self):
        return f"linear joint: k = {self.k / 1e6:.4g} N/µm"


@dataclass(frozen=True)
class HertzJoint(JointLaw):
    """Two preloaded ball rows in opposition (paper eq. 4-6).

    ``k`` is the Hertz coefficient in N/m^1.5, ``preload`` the preload force
    Fp in N; the preload deflection is ``x0 = (Fp/k)^(2/3)``.
    """

    name: ClassVar[str] = "hertz"

    @dataclass
    class Config:
        law: str = "hertz"
        k: float = field(default=7.55e9, metadata={"units": "N/m^1.5", "domain": "(0, inf)"})
        preload: float = field(default=140.0, metadata={"units": "N", "domain": "(0, inf)"})

    k: float  # N/m^1.5
    preload: float  # N
    monotonic: bool = True

    def __post_init__(self):
        _positive("k", self.k, "N/m^1.5")
        _positive("preload", self.preload, "N")
        x0 = self.x0
        if not 1e-9 <= x0 <= 1e-3:
            raise ParameterError(
                "preload", f"{self.preload:g} N with k = {self.k:g} N/m^1.5 (the keys preload and k) gives a "
                f"preload deflection x0 = (Fp/k)^(2/3) = {x0:.3g} m; a ball guideway's lies between 1 nm and 1 mm")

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

    @property
    def kernel(self):
        return HERTZ, np.array([self.k, self.x0], dtype=float)

    def describe(self):
        return (f"Hertz guideway: k = {self.k:.3g} N/m^1.5, preload Fp = {self.preload:g} N, "
                f"x0 = {self.x0 * 1e6:.2f} µm")

    def plot_half_span(self, d_op):
        return max(3.0 * self.x0, 1.3 * float(np.nanmax(np.abs(d_op))) if np.size(d_op) else 0.0)

    def landmarks(self):
        return [(-self.x0, ""), (self.x0, f"d = ±x0 = ±{self.x0 * 1e6:.2f} µm: preload lost (one ball row unloaded)")]

    def landmark_forces(self):
        return [(self.preload_loss_force, "loses preload")]


@dataclass(frozen=True)
class TabulatedJoint(JointLaw):
    """Force-deflection curve through tabulated points (shape-preserving
    piecewise cubic, continuous with a continuous slope; linear beyond the
    table with the end slopes). Non-monotonic curves are allowed: their
    falling parts are statically unstable and the static solver finds every
    stable branch."""

    name: ClassVar[str] = "tabulated"

    @dataclass
    class Config:
        law: str = "tabulated"
        table: str = _MISSING  # CSV path
        mirror: bool = False  # a one-sided (compression) curve: F(-d) = -F(d)

    deflection: np.ndarray  # m, strictly increasing
    force_table: np.ndarray  # N
    source: str = ""
    _pp: object = field(init=False, repr=False, compare=False)  # scipy PchipInterpolator

    def __post_init__(self):
        d = np.asarray(self.deflection, dtype=float)
        f = np.asarray(self.force_table, dtype=float)
        if d.ndim != 1 or d.shape != f.shape or d.size < 3:
            raise ParameterError("table", f"{self.source}: needs at least 3 (deflection, force) rows")
        if np.any(np.diff(d) <= 0):
            raise ParameterError("table", f"{self.source}: deflection must be strictly increasing")
        if not (d[0] < 0 < d[-1]):
            raise ParameterError("table", f"{self.source}: deflection must span both sides of 0 "
                                          f"(got {d[0]:.3g} .. {d[-1]:.3g} m)")
        from scipy.interpolate import PchipInterpolator  # imported here: slow, and only this law needs it

        pp = PchipInterpolator(d, f, extrapolate=False)
        f0 = float(pp(0.0))
        if abs(f0) > 1e-6 * np.max(np.abs(f)):
            raise ParameterError("table", f"{self.source}: force at zero deflection is {f0:.4g} N; the table is "
                                          "measured from the preloaded equilibrium, so F(0) must be 0")
        object.__setattr__(self, "_pp", pp)
        slope0 = float(pp.derivative()(0.0))
        if slope0 <= 0:
            raise ParameterError("table", f"{self.source}: the force falls at zero deflection (slope "
                                          f"{slope0:.3g} N/m): the unloaded slide would be statically unstable")

    @classmethod
    def from_csv(cls, path: str | Path, *, mirror: bool = False) -> "TabulatedJoint":
        """Read the curve from a CSV (see ``pipeline.joint_table``)."""
        from pipeline.joint_table import read_joint_table

        d, f = read_joint_table(path, mirror=mirror)
        return cls(d, f, source=str(path))

    @classmethod
    def from_config(cls, values):
        return cls.from_csv(values["table"], mirror=bool(values.get("mirror", False)))

    @classmethod
    def identity(cls, values):
        path = Path(str(values["table"]))
        return {"law": cls.name, "mirror": bool(values.get("mirror", False)),
                "table_sha256": hashlib.sha256(path.read_bytes()).hexdigest()}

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
        """Piecewise cubic in local coordinates: params = [n, breaks(n+1), c(4*n)],
        linear beyond the breaks with the end slopes."""
        pp = self._pp
        n = pp.c.shape[1]
        return PPOLY, np.concatenate([[n], pp.x, pp.c.T.ravel()]).astype(float)

    def describe(self):
        return f"tabulated joint law ({Path(self.source).name or 'table'}, {len(self.deflection)} points)"

    def plot_half_span(self, d_op):
        return max(abs(float(self.deflection[0])), abs(float(self.deflection[-1])))

    def table_points(self):
        return np.asarray(self.deflection), np.asarray(self.force_table)

    def defined_span(self):
        return float(self.deflection[0]), float(self.deflection[-1])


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
