"""Configuration schema, validation and cache keys.

The schema (dataclasses registered with Hydra's ConfigStore as
``config_schema``) gives every key its type, so Hydra itself rejects an
unknown key (``fed=0.16``) or a value of the wrong type (``feed=abc``) before
anything runs. The values themselves live in the YAML files under ``conf/``.
``validate`` then checks ranges and files and raises ``ConfigError`` naming
the key and what is allowed.
"""
from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, Optional

from omegaconf import MISSING, DictConfig, OmegaConf

STAGES = ("linearize", "lobes", "slop", "figures", "timedomain", "compare", "impact")


class Stage(Enum):
    all = "all"
    linearize = "linearize"
    lobes = "lobes"
    slop = "slop"
    figures = "figures"
    timedomain = "timedomain"
    compare = "compare"
    impact = "impact"


class JointLawName(Enum):
    hertz = "hertz"
    linear = "linear"
    tabulated = "tabulated"


@dataclass
class StructureConf:
    mass: float = MISSING  # kg
    inertia: float = MISSING  # kg m^2
    l1: float = MISSING  # mm
    l2: float = MISSING  # mm
    l3: float = MISSING  # mm
    b1: float = MISSING  # N s/m
    b2: float = MISSING  # N s/m


@dataclass
class JointConf:
    law: JointLawName = MISSING
    k: float = MISSING  # N/m^1.5 (hertz)
    preload: float = MISSING  # N (hertz)
    stiffness: float = MISSING  # N/m (linear)
    table: Optional[str] = None  # CSV path (tabulated)


@dataclass
class CuttingConf:
    ks: float = MISSING  # MPa
    angle: float = MISSING  # deg


@dataclass
class RangeConf:
    start: float = MISSING
    stop: float = MISSING
    step: float = MISSING


@dataclass
class GridConf:
    spindle_speed: RangeConf = field(default_factory=RangeConf)  # rpm
    chip_width: RangeConf = field(default_factory=RangeConf)  # mm


@dataclass
class LobesConf:
    f_min: float = MISSING  # Hz
    f_max: float = MISSING  # Hz
    df: float = MISSING  # Hz
    load_step: float = MISSING  # N


@dataclass
class SlopConf:
    baseline_load: float = MISSING  # N


@dataclass
class FiguresConf:
    feeds: list[float] = field(default_factory=list)  # mm/rev, Fig. 17
    fig5_load: float = MISSING  # N
    fig10_chip_widths: list[float] = field(default_factory=list)  # mm
    wide_speed: RangeConf = field(default_factory=RangeConf)  # rpm, Fig. 18
    dpi: int = MISSING


@dataclass
class TimeDomainConf:
    dt: float = MISSING  # s
    groove_depth: float = MISSING  # mm
    spindle_speed: RangeConf = field(default_factory=RangeConf)  # rpm
    chip_width: RangeConf = field(default_factory=RangeConf)  # mm
    chunk: int = MISSING  # cuts per task along chip_width x spindle_speed block edge
    r1: float = MISSING
    r0: float = MISSING
    start: str = MISSING


@dataclass
class ImpactConf:
    peak_forces: list[float] = field(default_factory=list)  # N, one per pulse
    durations: list[float] = field(default_factory=list)  # ms, one per pulse
    dt: float = MISSING  # s
    length: float = MISSING  # s, record length (the response must decay within it)
    f_max: float = MISSING  # Hz, highest frequency stored


@dataclass
class ClusterConf:
    n_workers: int = MISSING
    address: Optional[str] = None
    connect_timeout: float = 5.0  # s, to reach cluster.address before giving up


@dataclass
class StoreConf:
    root: str = MISSING


@dataclass
class Config:
    feed: float = MISSING  # mm/rev
    stage: Stage = Stage.all
    store: StoreConf = field(default_factory=StoreConf)
    structure: StructureConf = field(default_factory=StructureConf)
    joint: JointConf = field(default_factory=JointConf)
    cutting: CuttingConf = field(default_factory=CuttingConf)
    grid: GridConf = field(default_factory=GridConf)
    lobes: LobesConf = field(default_factory=LobesConf)
    slop: SlopConf = field(default_factory=SlopConf)
    figures: FiguresConf = field(default_factory=FiguresConf)
    timedomain: TimeDomainConf = field(default_factory=TimeDomainConf)
    impact: ImpactConf = field(default_factory=ImpactConf)
    cluster: ClusterConf = field(default_factory=ClusterConf)


def register() -> None:
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="config_schema", node=Config)


class ConfigError(ValueError):
    """A configuration value outside what is allowed (names the key)."""


def _num(cfg: DictConfig, key: str) -> float:
    value = OmegaConf.select(cfg, key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{key}={value!r}: must be a finite number")
    return float(value)


def _positive(cfg, key, what):
    if _num(cfg, key) <= 0:
        raise ConfigError(f"{key}={OmegaConf.select(cfg, key)!r}: must be > 0 ({what})")


def _range(cfg, key, unit, minimum=0.0):
    start, stop, step = (_num(cfg, f"{key}.{p}") for p in ("start", "stop", "step"))
    if step <= 0:
        raise ConfigError(f"{key}.step={step:g}: must be > 0 {unit}")
    if stop <= start:
        raise ConfigError(f"{key}: stop={stop:g} is not above start={start:g}; the range must "
                          f"have start < stop ({unit})")
    if start <= minimum:
        raise ConfigError(f"{key}.start={start:g}: must be > {minimum:g} {unit}")


def validate(cfg: DictConfig) -> None:
    """Check every value before any computation; raise ConfigError naming the key."""
    _positive(cfg, "feed", "feed per revolution in mm/rev")
    for key, what in [("structure.mass", "kg"), ("structure.inertia", "kg m^2"),
                      ("structure.l1", "mm"), ("structure.l2", "mm"), ("structure.l3", "mm"),
                      ("cutting.ks", "specific cutting force in MPa"),
                      ("lobes.f_min", "Hz"), ("lobes.f_max", "Hz"), ("lobes.df", "Hz"),
                      ("lobes.load_step", "N")]:
        _positive(cfg, key, what)
    for key in ("structure.b1", "structure.b2"):
        if _num(cfg, key) < 0:
            raise ConfigError(f"{key}={_num(cfg, key):g}: must be >= 0 N s/m")
    angle = _num(cfg, "cutting.angle")
    if not 0 < angle < 90:
        raise ConfigError(f"cutting.angle={angle:g}: must be between 0 and 90 deg (exclusive)")
    if _num(cfg, "lobes.f_max") <= _num(cfg, "lobes.f_min"):
        raise ConfigError("lobes.f_max must be above lobes.f_min (Hz)")
    law = cfg.joint.law.value if isinstance(cfg.joint.law, Enum) else str(cfg.joint.law)
    if law == "hertz":
        _positive(cfg, "joint.preload", "preload force in N")
        _positive(cfg, "joint.k", "Hertz coefficient in N/m^1.5")
    elif law == "linear":
        _positive(cfg, "joint.stiffness", "linear joint stiffness in N/m")
    elif law == "tabulated":
        if not cfg.joint.table:
            raise ConfigError("joint.table: a CSV file is required for joint.law=tabulated")
        if not Path(cfg.joint.table).is_file():
            raise ConfigError(f"joint.table={cfg.joint.table!r}: file not found")
    _range(cfg, "grid.spindle_speed", "rpm")
    _range(cfg, "grid.chip_width", "mm")
    _range(cfg, "figures.wide_speed", "rpm")
    for i, h in enumerate(cfg.figures.feeds):
        if not isinstance(h, (int, float)) or h <= 0:
            raise ConfigError(f"figures.feeds[{i}]={h!r}: must be > 0 mm/rev")
    for i, b in enumerate(cfg.figures.fig10_chip_widths):
        if not isinstance(b, (int, float)) or b <= 0:
            raise ConfigError(f"figures.fig10_chip_widths[{i}]={b!r}: must be > 0 mm")
    if _num(cfg, "slop.baseline_load") < 0:
        raise ConfigError("slop.baseline_load: must be >= 0 N")
    if cfg.cluster.n_workers < 1:
        raise ConfigError(f"cluster.n_workers={cfg.cluster.n_workers}: must be >= 1")
    _positive(cfg, "cluster.connect_timeout", "seconds to reach cluster.address")
    if cfg.cluster.address is not None and not re.fullmatch(
            r"([a-z]+://)?(\[[0-9a-fA-F:.]+\]|[^\s/:\[\]]+):\d+", str(cfg.cluster.address)):
        raise ConfigError(f"cluster.address={cfg.cluster.address!r}: must be tcp://HOST:PORT of a "
                          "dask scheduler, or null for a local cluster")
    # time-domain sweep (SPEC 6)
    _range(cfg, "timedomain.spindle_speed", "rpm")
    _range(cfg, "timedomain.chip_width", "mm")
    _positive(cfg, "timedomain.dt", "integration step in s")
    n_max = float(grid_values(cfg.timedomain.spindle_speed).max())
    if 60.0 / n_max / _num(cfg, "timedomain.dt") < 20:
        raise ConfigError(f"timedomain.dt={_num(cfg, 'timedomain.dt'):g}: gives "
                          f"{60.0 / n_max / _num(cfg, 'timedomain.dt'):.1f} steps per revolution at "
                          f"{n_max:g} rpm, need at least 20 (dt <= {3.0 / n_max:.3g} s)")
    _positive(cfg, "timedomain.groove_depth", "groove depth in mm")
    from .run import plan  # the feed matters to the groove only when the sweep runs

    stage = cfg.stage.value if isinstance(cfg.stage, Enum) else str(cfg.stage)
    if "timedomain" in plan(stage) and _num(cfg, "timedomain.groove_depth") / _num(cfg, "feed") < 11:
        raise ConfigError(f"timedomain.groove_depth={_num(cfg, 'timedomain.groove_depth'):g} mm at feed="
                          f"{_num(cfg, 'feed'):g} mm/rev gives fewer than the 11 revolutions the "
                          "stability criterion needs")
    if not isinstance(cfg.timedomain.chunk, int) or cfg.timedomain.chunk < 1:
        raise ConfigError(f"timedomain.chunk={cfg.timedomain.chunk!r}: must be >= 1 (cuts per block edge)")
    _positive(cfg, "timedomain.r1", "ratio A_end / A_first of the stability criterion")
    if _num(cfg, "timedomain.r0") < 0:
        raise ConfigError(f"timedomain.r0={_num(cfg, 'timedomain.r0'):g}: must be >= 0")
    if cfg.timedomain.start not in ("step", "static"):
        raise ConfigError(f"timedomain.start={cfg.timedomain.start!r}: allowed are 'step', 'static'")
    if not str(cfg.store.root):
        raise ConfigError("store.root: must be a directory path")
    # impact (hammer) pulses (SPEC 7)
    peaks, durations = list(cfg.impact.peak_forces), list(cfg.impact.durations)
    if not peaks or len(peaks) != len(durations):
        raise ConfigError(f"impact.peak_forces ({len(peaks)}) and impact.durations ({len(durations)}): "
                          "need one duration per peak force, at least one pulse")
    for name, values, unit in (("peak_forces", peaks, "N"), ("durations", durations, "ms")):
        for i, x in enumerate(values):
            if not isinstance(x, (int, float)) or x <= 0:
                raise ConfigError(f"impact.{name}[{i}]={x!r}: must be > 0 {unit}")
    for key, what in (("impact.dt", "s"), ("impact.length", "s"), ("impact.f_max", "Hz")):
        _positive(cfg, key, what)
    if _num(cfg, "impact.length") <= max(durations) * 1e-3:
        raise ConfigError("impact.length: the record must be longer than the longest pulse (s)")
    dt_max = min(min(durations) * 1e-3 / 20, 1.0 / (20 * _num(cfg, "impact.f_max")))
    if _num(cfg, "impact.dt") > dt_max:
        raise ConfigError(f"impact.dt={_num(cfg, 'impact.dt'):g}: must be <= {dt_max:.3g} s (20 steps per "
                          "shortest pulse and per period of impact.f_max)")
    # figures
    if _num(cfg, "figures.fig5_load") < 0:
        raise ConfigError(f"figures.fig5_load={_num(cfg, 'figures.fig5_load'):g}: must be >= 0 N")
    if not isinstance(cfg.figures.dpi, int) or not 20 <= cfg.figures.dpi <= 1200:
        raise ConfigError(f"figures.dpi={cfg.figures.dpi!r}: must be an integer from 20 to 1200")
    # frequency grid: enough points for the lobes to mean anything
    n_freq = (_num(cfg, "lobes.f_max") - _num(cfg, "lobes.f_min")) / _num(cfg, "lobes.df")
    if n_freq < 100:
        raise ConfigError(f"lobes.df={_num(cfg, 'lobes.df'):g}: gives {n_freq:.0f} frequency steps between "
                          "lobes.f_min and lobes.f_max; need at least 100 (df <= "
                          f"{(_num(cfg, 'lobes.f_max') - _num(cfg, 'lobes.f_min')) / 100:g} Hz)")
    # sizes: refuse grids that would run for hours or exhaust memory
    _size(cfg, "grid.spindle_speed", "grid.chip_width", 2_000_000)
    _size(cfg, "timedomain.spindle_speed", "timedomain.chip_width", 200_000)
    b_max = max(float(grid_values(cfg.grid.chip_width).max()), float(grid_values(cfg.timedomain.chip_width).max()))
    f_max = b_max * _num(cfg, "feed") * _num(cfg, "cutting.ks") * math.sin(math.radians(angle))
    n_loads = max(f_max, _num(cfg, "slop.baseline_load")) / _num(cfg, "lobes.load_step")
    if n_loads > 100_000:
        raise ConfigError(f"lobes.load_step={_num(cfg, 'lobes.load_step'):g}: the largest cut load "
                          f"{f_max:.4g} N needs {n_loads:.3g} cached loads; at most 100000 (raise "
                          "lobes.load_step or lower grid.chip_width.stop / feed)")
    # a tabulated law must be readable before anything runs
    if law == "tabulated":
        from .physics.joints import TabulatedJoint

        try:
            TabulatedJoint.from_csv(cfg.joint.table)
        except (ValueError, OSError) as exc:
            raise ConfigError(f"joint.table={cfg.joint.table!r}: {exc}") from None


def _size(cfg, speed_key: str, width_key: str, limit: int) -> None:
    n = grid_values(OmegaConf.select(cfg, speed_key)).size * grid_values(OmegaConf.select(cfg, width_key)).size
    if n > limit:
        raise ConfigError(f"{speed_key} x {width_key}: {n} cuts, at most {limit} (coarser steps or a smaller range)")


def grid_values(rng) -> "Any":
    """Points of a start/stop/step range, stop included when on the grid."""
    import numpy as np

    n = int(math.floor((float(rng.stop) - float(rng.start)) / float(rng.step) + 1e-9)) + 1
    return np.round(float(rng.start) + float(rng.step) * np.arange(n), 10)


def _joint_identity(cfg: DictConfig) -> dict:
    law = cfg.joint.law.value if isinstance(cfg.joint.law, Enum) else str(cfg.joint.law)
    if law == "hertz":
        return {"law": law, "k": float(cfg.joint.k), "preload": float(cfg.joint.preload)}
    if law == "linear":
        return {"law": law, "stiffness": float(cfg.joint.stiffness)}
    return {"law": law, "table_sha256": hashlib.sha256(Path(cfg.joint.table).read_bytes()).hexdigest()}


def digest(obj) -> str:
    """Short stable hash of a JSON-able object (cache and input keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def linearization_key(cfg: DictConfig) -> str:
    """Hash of what the static linearizations depend on: structure, joint law,
    load grid step (never the feed)."""
    return digest({"structure": OmegaConf.to_container(cfg.structure), "joint": _joint_identity(cfg),
                    "load_step": float(cfg.lobes.load_step)})


def lobes_key(cfg: DictConfig) -> str:
    """Hash of what the lobe surface depends on: the linearizations plus the
    cutting coefficients, frequency grid and speed grid."""
    return digest({"linearization": linearization_key(cfg),
                    "cutting": OmegaConf.to_container(cfg.cutting),
                    "frequency": [float(cfg.lobes.f_min), float(cfg.lobes.f_max), float(cfg.lobes.df)],
                    "spindle_speed": OmegaConf.to_container(cfg.grid.spindle_speed)})


def feed_label(feed: float) -> str:
    """Directory label of a feed: ``feed-0.04`` (shortest repr of the value)."""
    return f"feed-{float(feed)!r}"


def to_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)
