"""SI at one door: the physical model and the settings of each computation,
built from the configuration.

This is the only place that converts the units users type (mm, MPa, ms, um,
degrees, mm/rev) into SI, and the only place where configuration objects meet
physics: everything under ``pipeline.physics`` receives the plain SI objects
and numbers made here. Grids stay in the units of their coordinates (chip
width mm, spindle speed rpm, load N) because that is how they are stored; the
physics gets them through ``mm`` (m) where it needs lengths.

Each parameter object checks itself (``ParameterError``); here the error gets
its configuration group, so the user reads ``structure.mass: ...``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from omegaconf import OmegaConf

from .config import ConfigError
from .physics import ParameterError
from .physics.cutting import Cutting
from .physics.joints import LAWS, JointLaw
from .physics.lobes import band_problems
from .physics.structure import Slide, integrable, modes


class ModelError(ValueError):
    """The model has no answer where one is asked (names the loads)."""


@dataclass(frozen=True)
class Model:
    """The slide, its joint law and the cutting process, in SI."""

    structure: Slide
    law: JointLaw
    cutting: Cutting


def _group_error(group: str, exc: ParameterError) -> ConfigError:
    return ConfigError(f"{group}.{exc}")


def structure(cfg) -> Slide:
    s = cfg.structure
    try:
        return Slide(mass=float(s.mass), inertia=float(s.inertia), l1=float(s.l1) * 1e-3,
                     l2=float(s.l2) * 1e-3, l3=float(s.l3) * 1e-3, b1=float(s.b1), b2=float(s.b2))
    except ParameterError as exc:
        message = exc.message
        if exc.key in ("l1", "l2", "l3"):  # in the unit the user typed
            message = f"{float(s[exc.key]):g} mm: must be > 0 and at most 100000 mm"
        raise ConfigError(f"structure.{exc.key}: {message}") from None


def joint_values(cfg) -> dict:
    """The joint group as a plain dict (the law's own keys)."""
    return OmegaConf.to_container(cfg.joint, resolve=True)


def law_class(cfg) -> type[JointLaw]:
    name = str(cfg.joint.law)
    if name not in LAWS:
        raise ConfigError(f"joint.law={name!r}: allowed are {', '.join(sorted(LAWS))}")
    return LAWS[name]


def law(cfg) -> JointLaw:
    cls = law_class(cfg)
    try:
        return cls.from_config(joint_values(cfg))
    except ParameterError as exc:
        raise _group_error("joint", exc) from None
    except FileNotFoundError as exc:
        raise ConfigError(f"joint.table: file not found ({exc.filename or exc})") from None
    except (ValueError, OSError) as exc:
        raise ConfigError(f"joint.table: {exc}") from None


def law_identity(cfg) -> dict:
    """What the joint law contributes to a key (the table's content for a table)."""
    try:
        return law_class(cfg).identity(joint_values(cfg))
    except OSError as exc:
        raise ConfigError(f"joint.table: cannot be read ({exc})") from None


def direction(cfg) -> float:
    """u = sin(beta) from cutting.angle (deg)."""
    return float(np.sin(np.deg2rad(float(cfg.cutting.angle))))


def cutting(cfg) -> Cutting:
    try:
        return Cutting(ks=float(cfg.cutting.ks) * 1e6, direction=direction(cfg))
    except ParameterError as exc:
        raise _group_error("cutting", exc) from None


def frequency_band_error(problems, where) -> str:
    """The message of ``physics.lobes.band_problems``'s problems, naming the
    keys; ``where(index)``: where the mode of that flat index is (its load)."""
    parts = []
    for key, given, limit, f, z, i in problems:
        mode = f"the mode at {f:.4g} Hz (damping ratio {z:.3g}) {where(i)}"
        if key == "f_min":
            parts.append(f"lobes.f_min={given:g} Hz: must be <= {limit:.4g} Hz to reach {mode} (a band "
                         "without a mode's resonance misses its lobes: a map that is wrongly stable)")
        elif key == "f_max":
            parts.append(f"lobes.f_max={given:g} Hz: must be >= {limit:.4g} Hz to reach past {mode} (a band "
                         "without a mode's resonance misses its lobes: a map that is wrongly stable)")
        else:
            parts.append(f"structure.b1, structure.b2: {mode} is undamped (damping ratio below {limit:g}); "
                         "the lobes of an undamped mode are singular, not the limit of a small damping: "
                         "give the guideways' dampers (N s/m)")
    return "; ".join(parts) + " (docs/model.md section 5)"


def build(cfg, *, integrator: bool = False, lobes: bool = False) -> Model:
    """The model of ``cfg``; ``integrator``: it will be integrated in time (the
    compiled integrators' limits are checked now, not in a worker); ``lobes``:
    lobes will be computed (the chatter-frequency band must hold the
    unloaded slide's modes; ``surface.lobe_diagrams`` checks every load)."""
    model = Model(structure=structure(cfg), law=law(cfg), cutting=cutting(cfg))
    k0 = model.law.stiffness(np.zeros(len(model.structure.joint_labels)))
    fn, zeta = modes(model.structure, k0)
    if not (np.all(np.isfinite(fn)) and np.all(np.isfinite(zeta)) and fn.min() >= 0.1 and fn.max() <= 1e6):
        raise ConfigError(
            f"structure and joint: the unloaded slide has natural frequencies {np.round(fn, 6).tolist()} Hz and "
            f"damping ratios {np.round(zeta, 6).tolist()}; a machine slide's lie between 0.1 Hz and 1 MHz "
            "(check structure.mass, structure.inertia, the dampers and the joint law)")
    if lobes:
        problems = band_problems(fn, zeta, float(cfg.lobes.f_min), float(cfg.lobes.f_max))
        if problems:
            hint = ""
            if model.law.table_points() is not None:  # the modes scale as sqrt(stiffness): units are the usual cause
                hint = (f"; the modes follow from the joint table {cfg.joint.get('table')}: check its units "
                        "first (forces in kN under an N header put every mode sqrt(1000) = 31.6x lower, "
                        "forces in N under a kN header 31.6x higher; deflections likewise)")
            raise ConfigError(frequency_band_error(problems, lambda i: "of the unloaded slide") + hint)
    if integrator:
        why = integrable(model.structure)
        if why:
            raise ConfigError(f"structure: {why}")
    return model


# ---------------------------------------------------------------------------
# numbers of the computations, in SI
# ---------------------------------------------------------------------------
def mm(values) -> np.ndarray:
    """Lengths typed in mm (grids, chip widths) in m."""
    return np.asarray(values, dtype=float) * 1e-3


def to_mm(values_m) -> np.ndarray:
    """Lengths in m as the stores keep chip widths and b_lim: mm."""
    return np.asarray(values_m, dtype=float) * 1e3


def to_um(value_m):
    """Lengths in m, in um (deflections and perturbations as figures and texts show them)."""
    return np.asarray(value_m, dtype=float) * 1e6


def to_cm3_per_min(rate_m3_s):
    """Material removal rates in m^3/s, in cm^3/min (as the stores and tables keep them)."""
    return np.asarray(rate_m3_s, dtype=float) * 6e7


def load_per_chip_width(model: Model, feed_m: float) -> float:
    """Static tool X-force (N) per mm of chip width at feed ``feed_m`` (the cut load is linear in b)."""
    return float(cut_loads(model, 1.0, feed_m))


def durations(cfg) -> np.ndarray:
    """Hammer pulse durations (s), typed in ms."""
    return np.asarray(cfg.impact.durations, dtype=float) * 1e-3


def feed(cfg, h_mm: float | None = None) -> float:
    """Feed per revolution in m/rev (``cfg.feed`` or ``h_mm`` mm/rev)."""
    return float(cfg.feed if h_mm is None else h_mm) * 1e-3


def cut_loads(model: Model, chip_width_mm, feed_m: float) -> np.ndarray:
    """Static tool X-forces (N) of the cuts of a chip-width grid (mm)."""
    return model.cutting.load(mm(chip_width_mm), feed_m)


def within_the_law(cfg, model: Model, stages) -> None:
    """Refuse, before any work, a run whose static operating points lie beyond
    where its joint law is given (``JointLaw.defined_span``: a table's first
    and last deflection; ``physics.static.solve_static`` refuses them), naming
    the key that sets the largest load: the run's ``feed`` with the larger of
    the SLOP and time-domain chip-width grids, or, when the figures are drawn,
    ``figures.feeds`` on the SLOP grid (``surface.max_load``). The static
    deflections grow with the load, so the path up to the largest load holds
    every operating point of the run; a statically determinate structure
    (``load_split``) needs no solve when the joint forces at that load lie
    within the table's end forces (beyond its end the law only grows, so no
    equilibrium lies there). Found by the stages themselves, this
    came after the linearization, the lobes and the map were computed (the
    figures' feeds) or, in a study, halfway through it."""
    if model.law.defined_span() is None:
        return
    from .config import grid_values
    from .physics import SolverError
    from .physics.static import solve_static

    b_grid = float(grid_values(cfg.grid.chip_width).max())
    b_run = max(b_grid, float(grid_values(cfg.timedomain.chip_width).max()))
    cases = [(float(cut_loads(model, b_run, feed(cfg))), f"feed={float(cfg.feed):g} mm/rev", b_run)]
    if "figures" in stages:
        cases += [(float(cut_loads(model, b_grid, feed(cfg, h))), f"figures.feeds (its {float(h):g} mm/rev)", b_grid)
                  for h in cfg.figures.feeds]
    top, by, b = max(cases, key=lambda c: c[0])
    top = max(top, float(cfg.slop.baseline_load))
    split = getattr(model.structure, "load_split", None)
    if split is not None:  # statically determinate: the joint forces grow in proportion to the load
        span = np.asarray(model.law.defined_span(), dtype=float)
        f_lo, f_hi = model.law.force(span)
        f = np.asarray(split(top), dtype=float)
        if np.all((f >= f_lo) & (f <= f_hi)):  # every equilibrium up to top lies in the table (no solve)
            return
    try:
        solve_static(model.structure, model.law, np.linspace(0.0, top, 16))
    except SolverError as exc:
        raise ConfigError(f"joint.table={OmegaConf.select(cfg, 'joint.table')}: the largest load of this run, "
                          f"{top:g} N (set by {by} at the chip width {b:g} mm), is refused: {exc}") from None


def frequencies(cfg) -> np.ndarray:
    """Chatter-frequency grid of the lobes (Hz)."""
    f0, f1, df = float(cfg.lobes.f_min), float(cfg.lobes.f_max), float(cfg.lobes.df)
    return f0 + df * np.arange(int(np.floor((f1 - f0) / df + 1e-9)) + 1)


def sweep(cfg, h_mm: float | None = None) -> dict:
    """Keyword arguments (SI) of the time-domain simulation shared by every cut
    of a sweep at the configured feed (or ``h_mm``)."""
    td = cfg.timedomain
    c = cutting(cfg)
    return {"ks": c.ks, "direction": c.direction, "feed": feed(cfg, h_mm), "dt": float(td.dt),
            "groove_depth": float(td.groove_depth) * 1e-3, "r1": float(td.r1), "r0": float(td.r0),
            "start": str(td.start), "kick": float(td.kick) * 1e-6, "early_stop": bool(td.early_stop)}


def pulses(cfg) -> tuple[np.ndarray, np.ndarray]:
    """Hammer pulses: peak forces (N) and durations (s)."""
    return np.asarray(cfg.impact.peak_forces, dtype=float), durations(cfg)


def cutting_speed(cfg, spindle_speed_rpm) -> np.ndarray:
    """Cutting speed v_c = pi D n (m/s) on the workpiece diameter cutting.workpiece_diameter (mm)."""
    return math.pi * float(cfg.cutting.workpiece_diameter) * 1e-3 * np.asarray(spindle_speed_rpm) / 60.0
