"""Configuration schema and the checks of its values.

The schema (dataclasses registered with Hydra's ConfigStore) gives every key
its type; ``wrong_override_types`` refuses a command-line value of the wrong
type (``feed=abc``, every value of a multirun's sweep) before Hydra composes,
with OmegaConf's own check and a ``ConfigError`` naming the key, the value and
the type (Hydra's refusal would exit 1, with several lines); ``check_keys``
refuses keys outside the schema, also those
added with ``+key=value``. The values themselves live in the YAML files under
``conf/``. ``check_values`` checks ranges (every element of a list like a
scalar) and raises ``ConfigError`` naming the key and what is allowed.

The joint law's group (``joint``) has one schema per law: the ``Config`` of
each law class in ``pipeline.physics.joints``, so a law's file carries only the
keys that law uses. Physical plausibility (a mass that gives no vibration, a
preload that puts the balls metres deep) is checked where the model is built
(``pipeline.model``), the cost of a run in ``pipeline.cost``.

This module imports nothing else of the package but the joint-law registry.
"""
from __future__ import annotations

import functools
import math
import re
from dataclasses import MISSING as _NO_DEFAULT, dataclass, field, fields, is_dataclass, make_dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


class ConfigError(ValueError):
    """A configuration value outside what is allowed (names the key)."""


# ---------------------------------------------------------------------------
# the bounds of the keys (declared on the schema's fields below, as their domain)
# ---------------------------------------------------------------------------
#: feed per revolution, mm/rev: ``feed`` and every element of ``figures.feeds``. Below 1 um/rev the
#: chip is far thinner than any cutting edge's radius (5-50 um): the edge ploughs, no chip forms
#: and the cutting force is no longer Ks b h; above 2 mm/rev no grooving or turning insert cuts
#: (grooving 0.02-0.5, heavy roughing up to about 1.5 mm/rev)
FEED_RANGE = (1e-3, 2.0, "the orthogonal-cutting force Ks b h holds for chips from 1 um to 2 mm a revolution")
KS_RANGE = (10.0, 2e4, "specific cutting forces lie between some 10 MPa (wood, foams) and 20000 MPa (hardened "
                       "steel in thin chips); 3500 MPa is 3.5 GPa, 3.5e9 Pa")
#: hammer pulses. Peak force, N: the largest instrumented impact hammers (sledges for foundations and
#: bridges) measure some tens of kN; 1e5 N is above all of them. 0.1 N is below the resolution of a
#: hammer's force sensor (a light tap is about 10 N); the simulated response of a smaller one sinks
#: into round-off (1e-300 N gives a "resonance" at 0.1 Hz).
PEAK_FORCE_RANGE = (0.1, 1e5, "a modal-hammer blow: from below a force sensor's resolution to above the "
                              "largest impact hammer's range")
#: pulse duration, ms: from 10 us (10x shorter than a steel tip on steel, about 0.1 ms) up to what
#: excites every frequency stored: a half-sine of duration T has its force spectrum at 10 % (-20 dB)
#: of its static value at f T = 1.30 and a zero at f T = 1.5, where the compliance |X/F| divides by
#: nothing and its "peak" is that zero (a 10 ms pulse puts the resonance at 250 Hz), so
#: T <= 1.30 / impact.f_max (3.25 ms at 400 Hz)
PULSE_MIN_MS, PULSE_FT_MAX = 1e-2, 1.30
#: robust.precision, the bisection's relative precision of a*: coarser than 0.5 (a* known to within
#: a factor 1.5) measures nothing; finer than 1e-4 is far below what the verdicts resolve (halving
#: dt changes 0.2 % of the zones; the criterion's delta is 1 %) and only costs levels (17 at 1e-4,
#: 8 at the default 0.05, from a_max / 1000)
PRECISION_RANGE = (1e-4, 0.5)
#: robust.max_perturbation, in feeds: the largest seeded waviness. Above 10 feeds (0.4 mm at
#: 0.04 mm/rev, 1.6 mm at 0.16) it is no mark an earlier pass could leave (the chatter orbits
#: here are below one feed) and the tool is out of the cut for most of each wave; below 0.01 feed
#: the family is no larger than the local-stability kick and "robust" would mean nothing
PERTURBATION_RANGE = (1e-2, 10.0)
#: revolutions of a start (robust.revolutions, robust.refine_revolutions): the criterion's 11
#: (first revolution and two 5-revolution windows) up to 10000 (166x the paper's 60)
REVOLUTIONS_RANGE = (11.0, 10000.0)
#: timedomain.kick, um: a *small* disturbance of the static equilibrium (the local, linear
#: stability of the operating point, what SLOP predicts). At most a tenth of the feed h: the
#: chip thickness, hence the cutting force, varies by at most 10 % and the tool stays in the
#: cut (it leaves it at a kick of h); larger disturbances are the robust stage's
#: (robust.max_perturbation). At least 1e-6 um (1 pm): the criterion counts window amplitudes
#: below 1e-13 of max_deflection (round-off) as zero, and a kick of 0 leaves every cut at rest,
#: i.e. "stable"
KICK_MIN_UM, KICK_MAX_FEEDS = 1e-6, 0.1


@dataclass(frozen=True)
class Domain:
    """The values a numeric key may take (each element of a list key): from ``lo`` to ``hi``,
    each end included or excluded, and why. Declared once, on the key's schema field
    (``with_units(..., domain=...)``; a joint law's as ``field(metadata={"domain": "(0, inf)"})``,
    an interval in text), and read by ``check_values`` and by a study's check that its
    distribution stays inside (``key_domain``). A bound that depends on other keys (the kick's
    upper one on the feed) is checked by its own code, on top of it."""
    lo: float
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False
    why: str = ""
    unit: str = ""  # the word of the refusal where the units are "1" ("feeds", "revolutions")

    @classmethod
    def of(cls, spec) -> "Domain":
        """A Domain from a declaration: a Domain, or an interval ``"(0, inf)"``, ``"[1, 89]"``."""
        if isinstance(spec, Domain):
            return spec
        m = re.fullmatch(r"\s*([\[(])\s*([^,\s]+)\s*,\s*([^\])\s]+)\s*([\])])\s*", str(spec))
        if m is None:
            raise ValueError(f"{spec!r}: not an interval such as '(0, inf)' or '[1, 89]'")
        lo, hi = float(m[2]), float(m[3])  # an infinite end is no value: "(0, inf)" is (0, inf] of the checks
        return cls(lo, hi, m[1] == "(" and math.isfinite(lo), m[4] == ")" and math.isfinite(hi))

    def contains(self, x: float) -> bool:
        return (self.lo < x if self.lo_open else self.lo <= x) and (x < self.hi if self.hi_open else x <= self.hi)

    def text(self, units: str = "") -> str:
        """What is allowed, in words: ``> 0 kg``, ``>= 1``, ``from 1 to 89 deg``, ``in [0, 1)``."""
        u = f" {units}" if units not in ("", "1") else f" {self.unit}" if self.unit else ""
        if math.isinf(self.hi) and math.isinf(self.lo):
            return f"any finite number{u}"
        if math.isinf(self.hi):
            return f"{'>' if self.lo_open else '>='} {self.lo:g}{u}"
        if math.isinf(self.lo):
            return f"{'<' if self.hi_open else '<='} {self.hi:g}{u}"
        if not (self.lo_open or self.hi_open):
            return f"from {self.lo:g} to {self.hi:g}{u}"
        return f"in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}{u}"


POSITIVE, NONNEGATIVE = Domain(0.0, lo_open=True), Domain(0.0)
FEED = Domain(*FEED_RANGE[:2], why=FEED_RANGE[2])
ANGLE_WHY = "the cutting-force angle beta, in degrees"
KICK_WHY = ("a small disturbance of the static equilibrium: at least 1 pm (the criterion counts smaller "
            "amplitudes as round-off, and a kick of 0 leaves every cut at rest); at most "
            f"{KICK_MAX_FEEDS:g} of the feed, larger disturbances are the robust stage's, robust.max_perturbation")
REVOLUTIONS_WHY = ("at least the first revolution and two 5-revolution windows of the criterion; or null: "
                   "timedomain.groove_depth / feed, as the sweep")
PERTURBATION_WHY = ("the largest seeded waviness, in feeds per revolution: a mark an earlier pass could leave, "
                    "larger than the local-stability kick")
PRECISION_WHY = ("relative precision of the bisection for the critical perturbation: a factor 1.5 at the "
                 "coarsest; finer than 1e-4 is below what the verdicts resolve")


def with_units(units: str, default: Any = MISSING, *, factory=None, domain=None):
    """A schema field with the units of its key: the one place they are declared
    (``key_units`` and ``schema_units`` read them; listings, stacked datasets and
    studies label their coordinates with them). A group's field (a range's
    ``start``, ``stop``, ``step``) gives its units to the group's keys. A
    dimensionless number says ``"1"``. ``domain``: the values the key may take
    (a ``Domain`` or an interval ``"(0, inf)"``), the one place they are declared:
    ``check_values`` and a study's check read them (``key_domain``); every numeric key
    declares one (a range's keys on ``RangeConf``'s fields)."""
    meta = {"units": units} if domain is None else {"units": units, "domain": Domain.of(domain)}
    return field(default_factory=factory, metadata=meta) if factory is not None else field(default=default,
                                                                                           metadata=meta)


@dataclass
class StructureConf:
    mass: float = with_units("kg", domain=POSITIVE)
    inertia: float = with_units("kg m^2", domain=POSITIVE)
    l1: float = with_units("mm", domain=POSITIVE)  # guideway 1 at -l1
    l2: float = with_units("mm", domain=POSITIVE)  # guideway 2 at +l2
    l3: float = with_units("mm", domain=POSITIVE)  # tool at +l3
    b1: float = with_units("N s/m", domain=NONNEGATIVE)
    b2: float = with_units("N s/m", domain=NONNEGATIVE)


@dataclass
class CuttingConf:
    ks: float = with_units("MPa", domain=Domain(*KS_RANGE[:2], why=KS_RANGE[2]))
    angle: float = with_units("deg", domain=Domain(1.0, 89.0, why=ANGLE_WHY))
    workpiece_diameter: float = with_units("mm", domain=POSITIVE)  # for the cutting speed v_c = pi D n of the removal rate


@dataclass
class RangeConf:
    """start..stop in steps of step, in the units of the field that holds the range."""
    start: float = field(default=MISSING, metadata={"domain": POSITIVE})
    stop: float = field(default=MISSING, metadata={"domain": POSITIVE})  # and above start (check_values)
    step: float = field(default=MISSING, metadata={"domain": POSITIVE})


@dataclass
class GridConf:
    spindle_speed: RangeConf = with_units("rpm", factory=RangeConf)
    chip_width: RangeConf = with_units("mm", factory=RangeConf)


@dataclass
class LobesConf:
    f_min: float = with_units("Hz", domain=POSITIVE)
    f_max: float = with_units("Hz", domain=POSITIVE)  # and above f_min (check_values)
    df: float = with_units("Hz", domain=POSITIVE)
    load_step: float = with_units("N", domain=POSITIVE)


@dataclass
class SlopConf:
    baseline_load: float = with_units("N", domain=NONNEGATIVE)


@dataclass
class FiguresConf:
    feeds: list[float] = with_units("mm/rev", factory=list, domain=FEED)  # Fig. 17, each like `feed`
    fig5_load: float = with_units("N", domain=NONNEGATIVE)
    fig10_chip_widths: list[float] = with_units("mm", factory=list, domain=POSITIVE)  # figures: in grid.chip_width
    wide_speed: RangeConf = with_units("rpm", factory=RangeConf)  # Fig. 18
    dpi: int = with_units("1/in", domain=Domain(20, 1200))  # dots per inch of the PNG files


@dataclass
class TimeDomainConf:
    dt: float = with_units("s", domain=Domain(0.0, lo_open=True, why="integration step"))  # and 20 steps a revolution
    groove_depth: float = with_units("mm", domain=POSITIVE)
    spindle_speed: RangeConf = with_units("rpm", factory=RangeConf)
    chip_width: RangeConf = with_units("mm", factory=RangeConf)
    chunk: int = with_units("1", domain=Domain(1, why="cuts per block edge"))  # cuts per task along chip_width x spindle_speed block edge
    r1: float = with_units("1", domain=Domain(0.0, lo_open=True, why="ratio A_end / A_first of the stability criterion"))  # unstable when A_end > r1 A_first ...
    r0: float = with_units("1", domain=NONNEGATIVE)  # ... or when A_end > A_prev and A_end > r0 A_first
    start: str = MISSING  # step | static
    kick: float = with_units("um", domain=Domain(KICK_MIN_UM, why=KICK_WHY))  # tool displacement added to the static start
    early_stop: bool = False  # stop a cut once its verdict can no longer change


@dataclass
class RobustConf:
    revolutions: Optional[float] = with_units("1", None, domain=Domain(*REVOLUTIONS_RANGE, why=REVOLUTIONS_WHY, unit="revolutions"))  # per start; null: groove_depth / feed, as the sweep
    max_perturbation: float = with_units("1", domain=Domain(*PERTURBATION_RANGE, why=PERTURBATION_WHY, unit="feeds"))  # largest waviness amplitude, in feeds per revolution (a / h)
    precision: float = with_units("1", domain=Domain(*PRECISION_RANGE, why=PRECISION_WHY, unit="relative"))  # relative precision of the critical perturbation
    rho: float = with_units("1", domain=Domain(0.0, 1.0, True, True, "fraction of the start's amplitude"))  # sustained chatter: A_end >= rho A_0 ...
    delta: float = with_units("1", domain=Domain(0.0, 1.0, hi_open=True, why="relative decay per window"))  # ... and A_end >= (1 - delta) A_prev
    refine_band: float = with_units("1", domain=Domain(0.0, 1.0, hi_open=True, why="relative; 0: no cut is rerun"))  # a growth verdict within this factor of its threshold is rerun ...
    refine_band_sustained: float = with_units("1", domain=Domain(0.0, 10.0, why="relative; 0: no cut is rerun"))  # ... a sustained-chatter verdict within this factor ...
    refine_revolutions: float = with_units("1", domain=Domain(*REVOLUTIONS_RANGE, why="the revolutions of the undecided cuts' rerun", unit="revolutions"))  # ... with this many revolutions (when the start had fewer)
    width_margin: float = with_units("1", domain=Domain(0.0, 1.0, hi_open=True, why="relative"))  # a recommended cut keeps zone 0 with this much more chip width
    speed_margin: float = with_units("1", domain=Domain(0.0, 1.0, hi_open=True, why="relative"))  # ... and this drift of the spindle speed (relative, +-)
    reuse_sweep: bool = True  # the step start's verdict from the sweep store where it exists


@dataclass
class ImpactConf:
    peak_forces: list[float] = with_units("N", factory=list, domain=Domain(*PEAK_FORCE_RANGE[:2], why=PEAK_FORCE_RANGE[2]))  # one per pulse
    durations: list[float] = with_units("ms", factory=list, domain=Domain(PULSE_MIN_MS, why="10x shorter than a steel tip on steel"))  # at most (check_values) 1.3 / impact.f_max  # one per pulse
    dt: float = with_units("s", domain=POSITIVE)  # and 20 steps a pulse, a period of f_max
    length: float = with_units("s", domain=POSITIVE)  # record length (the response must decay within it)
    f_max: float = with_units("Hz", domain=POSITIVE)  # highest frequency stored


@dataclass
class ClusterConf:
    n_workers: int = with_units("1", domain=Domain(1))
    processes: bool = False  # local workers as processes (else threads of this process)
    address: Optional[str] = None
    connect_timeout: float = with_units("s", 5.0, domain=Domain(0.0, lo_open=True, why="seconds to reach cluster.address"))  # to reach cluster.address before giving up


@dataclass
class StoreConf:
    root: str = MISSING


@dataclass
class LimitsConf:
    memory_gib: float = with_units("GiB", domain=POSITIVE)  # largest array a stage may allocate
    hours: float = with_units("h", domain=POSITIVE)  # estimated wall time of the run
    announce_s: float = with_units("s", domain=POSITIVE)  # say what a run expects when it will take longer than this


@dataclass
class StudyConf:
    """A design or uncertainty study (``stage=study study=NAME``; ``pipeline/study.py``, docs/studies.md)."""
    name: str = "none"  # the dataset: <experiment>/studies/<name>.zarr
    kind: str = "none"  # none | grid | montecarlo
    parameters: Any = field(default_factory=dict)  # {group: {key: definition}}: the varied configuration keys
    samples: int = with_units("1", 0, domain=Domain(1))  # montecarlo: samples (with sensitivity: the base N of Saltelli's design)
    seed: int = with_units("1", 0, domain=Domain(0))  # montecarlo: seed of the sampling
    sampling: str = "lhs"  # montecarlo: random | lhs | sobol
    sensitivity: bool = False  # montecarlo: Sobol indices (SALib, Saltelli's design)
    confidence: float = with_units("1", 0.95, domain=Domain(0.0, 1.0, True, True))  # montecarlo: the recommended cut is stable with this probability
    interval: str = "wilson"  # montecarlo: wilson | clopper-pearson, the 95 % interval of probability_stable
    cut_chip_width: Optional[float] = with_units("mm", None, domain=POSITIVE)  # montecarlo: the cut whose probability is ...
    cut_spindle_speed: Optional[float] = with_units("rpm", None, domain=POSITIVE)  # ... reported (None: the base's best stable cut)


@dataclass
class Config:
    feed: float = with_units("mm/rev", domain=FEED)
    stage: str = "all"
    alone: bool = False  # run only `stage` (as DVC does); refuse when its inputs are missing
    store: StoreConf = field(default_factory=StoreConf)
    structure: StructureConf = field(default_factory=StructureConf)
    joint: Any = MISSING  # the chosen law's own schema (joint=NAME)
    cutting: CuttingConf = field(default_factory=CuttingConf)
    grid: GridConf = field(default_factory=GridConf)
    lobes: LobesConf = field(default_factory=LobesConf)
    slop: SlopConf = field(default_factory=SlopConf)
    figures: FiguresConf = field(default_factory=FiguresConf)
    timedomain: TimeDomainConf = field(default_factory=TimeDomainConf)
    impact: ImpactConf = field(default_factory=ImpactConf)
    robust: RobustConf = field(default_factory=RobustConf)
    cluster: ClusterConf = field(default_factory=ClusterConf)
    limits: LimitsConf = field(default_factory=LimitsConf)
    study: StudyConf = field(default_factory=StudyConf)


def register() -> None:
    """Register the schema with Hydra's ConfigStore: the whole configuration as
    ``config_schema``, each joint law's as ``joint/schema_<law>`` (its YAML file
    names it in its defaults list) and, for a law without a YAML file under
    ``conf/joint`` (one defined elsewhere, e.g. in a test), as ``joint/<law>``."""
    from hydra.core.config_store import ConfigStore

    from .physics.joints import LAWS

    cs = ConfigStore.instance()
    cs.store(name="config_schema", node=Config)
    for name, law in LAWS.items():
        cs.store(group="joint", name=f"schema_{name}", node=law.Config)
        if not (CONF_DIR / "joint" / f"{name}.yaml").is_file():
            cs.store(group="joint", name=name, node=law.Config)


# ---------------------------------------------------------------------------
# keys
# ---------------------------------------------------------------------------
def _schema_of(cfg) -> dict:
    """Nested dict of the keys the schema allows (None for a leaf)."""
    from .physics.joints import LAWS

    def walk(dc) -> dict:
        out = {}
        for f in fields(dc):
            default = f.default_factory() if f.default_factory is not _NO_DEFAULT else None
            out[f.name] = walk(type(default)) if is_dataclass(default) else None
        return out

    allowed = walk(Config)
    law = LAWS.get(str(OmegaConf.select(cfg, "joint.law", default="")))
    allowed["joint"] = walk(law.Config) if law is not None else None
    return allowed


def check_keys(cfg: DictConfig) -> None:
    """Refuse keys outside the schema (Hydra accepts ``+key=value`` for any key),
    a joint law that is not registered, and keys of another law."""
    from .physics.joints import LAWS

    law = OmegaConf.select(cfg, "joint.law", default=None)
    if law not in LAWS:
        raise ConfigError(f"joint.law={law!r}: allowed are {', '.join(sorted(LAWS))} (choose with joint=NAME)")

    def walk(node, allowed, prefix):
        for key in node.keys():
            full = f"{prefix}{key}"
            if key not in allowed:
                others = [n for n, c in LAWS.items() if n != law and key in {f.name for f in fields(c.Config)}]
                hint = (f" (a key of joint={'|'.join(others)}; this run uses joint={law})" if prefix == "joint."
                        and others else "")
                raise ConfigError(f"{full}: not a configuration key{hint}; allowed under "
                                  f"{prefix.rstrip('.') or 'the top level'}: {', '.join(sorted(allowed))}")
            if isinstance(allowed[key], dict) and isinstance(node[key], DictConfig):
                walk(node[key], allowed[key], full + ".")

    walk(cfg, _schema_of(cfg), "")


def unknown_override_keys(overrides: list[str]) -> list[tuple[str, str]]:
    """(key, hint) of command-line overrides whose key is not in the schema, read
    before Hydra composes, so that ``fed=0.16`` gets our message (suggesting
    ``feed``) rather than Hydra's hint to write ``+fed=0.16``, and a key of
    another joint law (``joint.table`` with the Hertz law) names the law that
    has it."""
    import difflib

    from .physics.joints import LAWS

    allowed = _schema_of(OmegaConf.create({}))
    groups = config_groups()
    law = _law_of(overrides)
    out = []
    for item in overrides:
        key = item.lstrip("+~").split("=", 1)[0].strip()
        if "=" not in item or key.startswith("hydra") or not key:
            continue
        parts = key.split(".")
        if parts[:2] == ["study", "parameters"]:  # a study's definitions: checked by pipeline.study
            continue
        if parts[0] == "joint" and len(parts) > 1:
            mine = {f.name for f in fields(LAWS[law].Config)} if law in LAWS else set()
            if len(parts) == 2 and parts[1] in mine:
                continue
            others = [n for n, c in LAWS.items() if parts[1] in {f.name for f in fields(c.Config)}]
            hint = (f"a key of joint={'|'.join(others)}; this run uses joint={law} (choose the law with "
                    f"joint=NAME)" if others else f"joint={law} has the keys {', '.join(sorted(mine))}")
            out.append((key, hint))
            continue
        node, ok = allowed, True
        for i, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                ok = part in groups and i == 0 and len(parts) == 1
                break
            node = node[part]
        if not ok:
            near = difflib.get_close_matches(key, _flat_keys(allowed) + sorted(groups), n=1)
            out.append((key, f"did you mean {near[0]}?" if near else ""))
    return out


def config_groups() -> set[str]:
    """The configuration groups: the folders of ``conf/`` (``joint``, ``study``, ...)."""
    return {p.name for p in CONF_DIR.iterdir() if p.is_dir()}


def _law_of(overrides: list[str]) -> str:
    """The joint law of a command line: ``joint=NAME``, else the default of config.yaml."""
    import yaml

    law = None
    for item in overrides:
        if item.split("=", 1)[0].lstrip("+~") == "joint" and "=" in item:
            law = item.split("=", 1)[1].strip()
    if law is None:
        defaults = yaml.safe_load((CONF_DIR / "config.yaml").read_text()).get("defaults", [])
        law = next((d["joint"] for d in defaults if isinstance(d, dict) and "joint" in d), "hertz")
    return law


def _parsed_overrides(overrides: list[str]):
    """(item, override, the values it stands for: each of a multirun's sweep, or
    None for a sweep that is not a list of values, an interval) of every
    command-line override Hydra's parser reads; one it cannot read is left to
    Hydra's own message."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    parser = OverridesParser.create()
    for item in overrides:
        try:
            override, = parser.parse_overrides([item])
        except HydraException:
            continue
        try:
            values = list(override.sweep_iterator()) if override.is_sweep_override() else [override.value()]
        except HydraException:
            values = None
        yield item, override, values


def wrong_override_types(overrides: list[str]) -> list[str]:
    """A refusal (one line each) for every command-line value of the wrong type
    (``feed=abc``, ``feed=[0.04,0.08]``, ``timedomain.chunk=1.5``), read
    before Hydra composes: each override is parsed by Hydra's parser and every
    value it stands for (each of a multirun's sweep ``feed=0.04,abc``) is set
    into the typed schema (the run's joint law's for ``joint.*``) as Hydra
    sets it (``OmegaConf.update(..., merge=True)``); OmegaConf's
    ``ValidationError`` becomes ``key=value: expected TYPE (OmegaConf's
    message)``. Anything else (a syntax error, an unknown key, a group's
    option) is left to the other checks and to Hydra."""
    import typing

    from omegaconf.errors import OmegaConfBaseException, ValidationError

    from .physics.joints import LAWS

    law = _law_of(overrides)
    groups = config_groups()
    hints, typed, out = typing.get_type_hints(Config), {}, []
    for item, override, values in _parsed_overrides(overrides):
        key = override.key_or_group
        if (override.is_delete() or override.package is not None or key in groups or key.startswith("hydra")
                or key.split(".")[:2] == ["study", "parameters"]):
            continue
        if values is None:  # a sweep that is not a list of values (an interval): the sweeper's
            continue
        top = key.split(".")[0]
        if top not in typed:  # the schema of this top-level key alone (all of Config's: 20 ms a command line)
            kind = (LAWS[law].Config if law in LAWS else Any) if top == "joint" else hints.get(top)
            if kind is None:
                continue
            typed[top] = OmegaConf.structured(make_dataclass("Schema", [(top, kind, field(
                default_factory=kind) if is_dataclass(kind) else field(default=MISSING))]))
        for value in values:
            try:
                OmegaConf.update(typed[top], key, value, merge=True,
                                 force_add=override.is_add() or override.is_force_add())
            except ValidationError as exc:
                given = override.get_value_element_as_str() if not override.is_sweep_override() else value
                expected = _expected_type(key, law)
                sweep = f" (a value of the multirun {item})" if override.is_sweep_override() else ""
                out.append(f"{key}={given}{sweep}: {'expected ' + expected if expected else 'wrong type'} "
                           f"({exc.msg.splitlines()[0].rstrip('.')}; README: command-line keys)")
                break
            except OmegaConfBaseException:  # not a type error (a key not in the schema): Hydra reports it
                break
    return out


def unreadable_group_files(overrides: list[str]) -> list[str]:
    """A refusal for every file of ``conf/`` that a command-line group choice
    (``study=mine``, ``joint=tabulated``; each value of a multirun's
    ``study=a,b``) selects and that is not valid YAML, read before Hydra
    composes: a key given twice in one mapping (two ``preload:`` under
    ``joint:`` of a study), a tab, a bad indent. Hydra's refusal is a
    traceback of the YAML loader and exit status 1; this names the file, the
    line and the problem (exit 2). The files of the defaults are the
    repository's own, loaded by every test run."""
    import yaml

    groups = config_groups()
    out = []
    for _, override, values in _parsed_overrides(overrides):
        if override.key_or_group not in groups or override.is_delete() or values is None:
            continue
        for value in values:
            path = CONF_DIR / override.key_or_group / f"{value}.yaml"
            if not isinstance(value, str) or not path.is_file():
                continue  # an option that is not there: unknown_group_options names the options there are
            try:
                OmegaConf.load(path)
            except yaml.YAMLError as exc:
                mark = getattr(exc, "problem_mark", None)
                where = f", line {mark.line + 1}" if mark is not None else ""
                what = getattr(exc, "problem", None) or str(exc).splitlines()[0]
                first = getattr(exc, "context_mark", None)
                also = (f" (the mapping starting at line {first.line + 1})"
                        if first is not None and "duplicate key" in str(what) else "")
                out.append(f"{override.key_or_group}={value}: conf/{override.key_or_group}/{value}.yaml{where}: "
                           f"{what}{also}; it is not read")
    return out


def group_options(group: str) -> list[str]:
    """The options a user chooses for a config group (``joint=NAME``): its
    files under ``conf/<group>/`` and what the ConfigStore holds there (a
    joint law defined without a file), without the ``schema_*`` entries the
    law files name in their defaults."""
    from hydra.core.config_store import ConfigStore

    names = {p.stem for p in (CONF_DIR / group).glob("*.yaml")}
    try:
        names |= {n.rsplit(".yaml", 1)[0] for n in ConfigStore.instance().list(group)}
    except OSError:  # the ConfigStore has no such group
        pass
    return sorted(n for n in names if not n.startswith("schema_"))


def unknown_group_options(overrides: list[str]) -> list[str]:
    """A refusal for every command-line group choice (``joint=hertzz``,
    ``study=prelod``; each value of a multirun's ``joint=hertz,lineer``) that
    names no option of its group, read before Hydra composes. Hydra's refusal
    exits 1 after a listing of its search path, and offers the law schemas
    (``schema_hertz``) among the options; this names the options (exit 2)."""
    import difflib

    groups = config_groups()
    out = []
    for _, override, values in _parsed_overrides(overrides):
        group = override.key_or_group
        if group not in groups or override.is_delete() or override.package is not None or values is None:
            continue
        options = group_options(group)
        for value in values:
            if not isinstance(value, str) or value in options or value.startswith("schema_"):
                continue
            near = difflib.get_close_matches(value, options, n=1)
            sweep = f" (a value of the multirun {override.input_line})" if override.is_sweep_override() else ""
            out.append(f"{group}={value}{sweep}: not an option of {group}; allowed are {', '.join(options)} "
                       f"(conf/{group}/)" + (f"; did you mean {group}={near[0]}?" if near else ""))
            break
    return out


def _expected_type(key: str, law: str) -> str | None:
    """The schema's type of a dotted key, in words (None when not in the schema)."""
    import typing

    from .physics.joints import LAWS

    def words(t) -> str:
        args = [a for a in typing.get_args(t) if a is not type(None)]
        if typing.get_origin(t) is typing.Union:
            return " or ".join(words(a) for a in args) + " or null"
        if typing.get_origin(t) in (list, typing.List):
            return "a list of " + ({float: "floats", int: "integers", bool: "booleans", str: "strings"}.get(
                args[0], "values") if args else "values")
        if is_dataclass(t):
            return f"a group of {', '.join(f.name for f in fields(t))}"
        return {float: "a float", int: "an integer", bool: "true or false", str: "a string"}.get(t, "any value")

    hint, dc = None, Config
    for part in key.split("."):
        if dc is None:
            return None
        if dc is Config and part == "joint":
            hint = LAWS[law].Config if law in LAWS else Any
        else:
            hints = typing.get_type_hints(dc)
            if part not in hints:
                return None
            hint = hints[part]
        dc = hint if is_dataclass(hint) else None
    return words(hint)


def _is_numeric(hint) -> bool:
    """A number, an optional number or a list of numbers (not a flag: bool is no number here)."""
    import typing

    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) is typing.Union:
        return len(args) == 1 and _is_numeric(args[0])
    if typing.get_origin(hint) in (list, typing.List):
        return bool(args) and _is_numeric(args[0])
    return hint in (int, float)


def _law_meta(law: str, attr: str) -> dict:
    """{key: its field's metadata ``attr``} of the numeric keys of joint law ``law`` (without
    ``joint.``), from its Config's fields (``field(metadata={"units": ..., "domain": ...})``); a
    numeric key without is absent."""
    import typing

    from .physics.joints import LAWS

    cls = LAWS[law].Config
    hints = typing.get_type_hints(cls)
    return {f.name: f.metadata[attr] for f in fields(cls) if _is_numeric(hints[f.name]) and attr in f.metadata}


def _schema_meta(attr: str, law: str | None) -> dict:
    """{dotted key: its field's metadata ``attr``} of every numeric key of the schema that declares
    it (a group's field gives it to the group's keys: a range's ``start``, ``stop``, ``step``);
    ``joint.*``: the keys of ``law`` (None: of every registered law, the first law's where they
    differ)."""
    from .physics.joints import LAWS

    out = dict(_config_meta(attr))
    for name in ([law] if law is not None else sorted(LAWS)):
        if name in LAWS:
            for k, v in _law_meta(name, attr).items():
                out.setdefault(f"joint.{k}", v)
    return out


@functools.cache
def _config_meta(attr: str) -> dict:
    """``_schema_meta`` of ``Config``'s own fields, walked once per ``attr``: the schema is fixed
    at import, and ``check_values`` asks for a key's units and domain (``key_units``,
    ``key_domain``) once per key, each a walk with ``typing.get_type_hints`` of every group
    (120 walks, 0.1 s a call, and a study calls it for every value of its grid). The joint
    laws' keys are not cached: a law may be registered later. Callers copy it."""
    import typing

    out = {}

    def walk(dc, prefix, inherited):
        hints = typing.get_type_hints(dc)
        for f in fields(dc):
            value = f.metadata.get(attr, inherited)
            if is_dataclass(hints[f.name]):
                walk(hints[f.name], f"{prefix}{f.name}.", value)
            elif _is_numeric(hints[f.name]) and value is not None:
                out[f"{prefix}{f.name}"] = value

    walk(Config, "", None)
    return out


def _law_units(law: str) -> dict[str, str]:
    """{key: units} of the numeric keys of joint law ``law`` (without ``joint.``)."""
    return _law_meta(law, "units")


def schema_units(law: str | None = None) -> dict[str, str]:
    """{dotted key: units} of every numeric key of the schema, derived from its fields
    (``with_units``): the one registry of units, read by listings, stacked datasets and
    studies. ``joint.*``: the keys of ``law`` (None: of every registered law)."""
    return _schema_meta("units", law)


def _agreed(key: str, declared: dict, what: str, example: str, text):
    """The one ``what`` (units, domain) the joint laws having ``key`` (``joint.<name>``) declare for
    it, {law: value or None} in ``declared``; refused, naming the laws, where one declares none or
    two differ (``text``: a value as the refusal and the comparison write it)."""
    plural = what.endswith("s")  # units are, a domain is
    if None in declared.values():
        raise ConfigError(f"{key}: a numeric key of joint={'|'.join(n for n, v in declared.items() if v is None)} "
                          f"whose {what} {'are' if plural else 'is'} not declared (field(metadata={{'{what}': "
                          f"{example}}}) on the law's Config field)")
    if len({text(v) for v in declared.values()}) > 1:
        raise ConfigError(f"{key}: its {what} differ{'' if plural else 's'} between the joint laws ("
                          + ", ".join(f"{n}: {text(v)}" for n, v in declared.items()) + "); name the law")
    return next(iter(declared.values()))


def key_units(key: str, law: str | None = None) -> str:
    """The units of configuration key ``key`` (dotted) as the schema declares them
    (``schema_units``); ``joint.*`` those of ``law`` (None: every registered law
    having the key, which must agree). A flag or a name (bool, text) is ``"1"``.
    A key that is not in the schema, or a numeric one whose units are not declared,
    is refused (``ConfigError`` naming it), never labelled "1" by default."""
    import typing

    from .physics.joints import LAWS

    parts = key.split(".")
    if parts[0] == "joint" and len(parts) == 2:
        laws = [n for n in ([law] if law is not None else sorted(LAWS)) if n in LAWS]
        held = {n: typing.get_type_hints(LAWS[n].Config)[parts[1]] for n in laws
                if parts[1] in {f.name for f in fields(LAWS[n].Config)}}
        if not held:
            raise ConfigError(f"{key}: not a key of joint={law or '|'.join(sorted(LAWS))}")
        if not any(_is_numeric(h) for h in held.values()):
            return "1"
        return _agreed(key, {n: _law_units(n).get(parts[1]) for n, h in held.items() if _is_numeric(h)},
                       "units", "'N/m'", str)
    units = schema_units(law)
    if key in units:
        return units[key]
    dc, hint = Config, None
    for part in parts:
        hints = typing.get_type_hints(dc) if dc is not None else {}
        if part not in hints:
            raise ConfigError(f"{key}: not a configuration key")
        hint = hints[part]
        dc = hint if is_dataclass(hint) else None
    if dc is not None:
        raise ConfigError(f"{key}: a group, not a key (its keys: {', '.join(f.name for f in fields(dc))})")
    if _is_numeric(hint):
        raise ConfigError(f"{key}: a numeric key whose units the schema does not declare (with_units, "
                          "pipeline/config.py)")
    return "1"


def _law_domains(law: str) -> dict[str, Domain]:
    """{key: Domain} of the numeric keys of joint law ``law`` (without ``joint.``), from its Config's
    field metadata (``field(metadata={"domain": "(0, inf)"})``); a numeric key without is absent."""
    return {k: Domain.of(v) for k, v in _law_meta(law, "domain").items()}


def schema_domains(law: str | None = None) -> dict[str, Domain]:
    """{dotted key: Domain} of every numeric key of the schema that declares one (``with_units(...,
    domain=...)``; a range's keys on ``RangeConf``'s fields): the one registry of the keys' bounds,
    read by ``check_values`` and by a study (``key_domain``). ``joint.*``: the keys of ``law``
    (None: of every registered law, the first law's where they differ)."""
    return {k: Domain.of(v) for k, v in _schema_meta("domain", law).items()}


def key_domain(key: str, law: str | None = None) -> Domain:
    """The values numeric key ``key`` (dotted) may take, as its schema field declares them;
    ``joint.*`` those of ``law`` (None: every registered law having the key, which must agree).
    A numeric key whose field declares none is refused (``ConfigError`` naming it), never
    taken as unbounded."""
    from .physics.joints import LAWS

    parts = key.split(".")
    if parts[0] == "joint" and len(parts) == 2:
        import typing

        units = key_units(key, law)  # refuses a key of no law, and a numeric key without units
        # the laws where the key is numeric (key_units' own choice): a flag or a name (joint.law, joint.mirror,
        # joint.table) has no domain, and is no "numeric key whose domain is not declared"
        laws = [n for n in ([law] if law is not None else sorted(LAWS)) if n in LAWS
                and parts[1] in {f.name for f in fields(LAWS[n].Config)}
                and _is_numeric(typing.get_type_hints(LAWS[n].Config)[parts[1]])]
        if not laws:
            raise ConfigError(f"{key}: not a numeric key ({units!r}); it has no domain")
        return _agreed(key, {n: _law_domains(n).get(parts[1]) for n in laws}, "domain", "'(0, inf)'",
                       lambda d: d.text())
    domains = schema_domains(law)
    if key in domains:
        return domains[key]
    units = key_units(key, law)  # refuses a key not in the schema, a group
    if key not in schema_units(law):
        raise ConfigError(f"{key}: not a numeric key ({units!r}); it has no domain")
    raise ConfigError(f"{key}: a numeric key whose domain the schema does not declare (with_units(..., "
                      "domain=...), pipeline/config.py)")


def check_domain(cfg, key: str, law: str | None = None) -> None:
    """Refuse, naming it, a value of ``key`` outside its declared domain (``key_domain``; each
    element of a list key as ``key[i]``; null passes: an optional key's "not given")."""
    value = OmegaConf.select(cfg, key)
    if value is None:
        return
    dom, units = key_domain(key, law), key_units(key, law)
    items = ([(f"{key}[{i}]", v) for i, v in enumerate(value)] if isinstance(value, (list, tuple, ListConfig))
             else [(key, value)])
    for where, v in items:
        _in_domain(where, v, dom, units)


def _in_domain(where: str, value, dom: Domain, units: str) -> float:
    why = f" ({dom.why})" if dom.why else ""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}={value!r}: must be a finite number {dom.text(units)}{why}")
    if dom.lo > 0 and value <= 0:
        raise ConfigError(f"{where}={value!r}: must be > 0; allowed {dom.text(units)}{why}")
    if not dom.contains(value):
        raise ConfigError(f"{where}={value!r}: must be {dom.text(units)}{why}")
    return float(value)


def _flat_keys(tree: dict, prefix="") -> list[str]:
    out = []
    for k, v in tree.items():
        out.append(prefix + k)
        if isinstance(v, dict):
            out += _flat_keys(v, f"{prefix}{k}.")
    return out


# ---------------------------------------------------------------------------
# values
# ---------------------------------------------------------------------------
def _num(cfg: DictConfig, key: str) -> float:
    value = OmegaConf.select(cfg, key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{key}={value!r}: must be a finite number")
    return float(value)


def _range(cfg, key, unit):
    """A start/stop/step range: each key's own bounds are RangeConf's declared domain
    (checked with every key's); here what ties them: start < stop, the points' number,
    a step that divides stop - start."""
    start, stop, step = (_num(cfg, f"{key}.{p}") for p in ("start", "stop", "step"))
    if stop <= start:
        raise ConfigError(f"{key}: stop={stop:g} is not above start={start:g}; the range must "
                          f"have start < stop ({unit})")
    if (stop - start) / step > 1e7:
        raise ConfigError(f"{key}: {(stop - start) / step:.3g} points from {start:g} to {stop:g} in steps of "
                          f"{step:g} {unit}; at most 1e7 (a coarser step or a smaller range)")
    range_steps(key, start, stop, step, unit)


def range_steps(key, start, stop, step, unit) -> int:
    """The number of steps of a range start..stop in ``step`` (start <= stop, step > 0);
    refuses, naming ``key``, a step that does not divide stop - start (the range
    would end short of its stop). The one check of the grid keys and of a study's ranges."""
    n = (stop - start) / step
    if abs(n - round(n)) > 1e-6 * max(1.0, n):  # the grid would end short of the stop asked for
        below, above = start + math.floor(n) * step, start + math.ceil(n) * step
        u = f" {unit}" if unit not in ("", "1") else ""
        raise ConfigError(f"{key}: step={step:g}{u} does not divide stop - start = {stop - start:g}{u} "
                          f"({n:.4g} steps), so the grid would end at {below:g}, not at stop={stop:g}; give a stop "
                          f"on the grid ({below:g} or {above:g}) or a step that divides {stop - start:g}")
    return int(round(n))


def _within(key, value, lo, hi, unit, why) -> float:
    """One number, a scalar key's or a list element's (``key`` is then ``name[i]``),
    in [lo, hi]: the same check for both, so that a list holds only values its
    scalar of the same kind could take. ``lo > 0``: zero and negatives are
    refused as "must be > 0" first."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{key}={value!r}: must be a finite number from {lo:g} to {hi:g} {unit}")
    if lo > 0 and value <= 0:
        raise ConfigError(f"{key}={value!r}: must be > 0; allowed from {lo:g} to {hi:g} {unit} ({why})")
    if not lo <= value <= hi:
        raise ConfigError(f"{key}={value!r}: must be from {lo:g} to {hi:g} {unit} ({why})")
    return float(value)


def _list(cfg, key, unit, *, allow_empty=True) -> list:
    values = OmegaConf.select(cfg, key)
    if not isinstance(values, (list, ListConfig)):
        raise ConfigError(f"{key}={values!r}: must be a list of numbers in {unit}")
    if not allow_empty and len(values) == 0:
        raise ConfigError(f"{key}: must have at least one value ({unit})")
    return list(values)


def _list_within(cfg, key, lo, hi, unit, why, *, allow_empty=True) -> list[float]:
    """Every element of a list key checked like the scalar of its kind (``_within``)."""
    return [_within(f"{key}[{i}]", x, lo, hi, unit, why)
            for i, x in enumerate(_list(cfg, key, unit, allow_empty=allow_empty))]




def _finite_leaves(node, prefix=""):
    """Every number anywhere in the configuration is finite (lists included)."""
    items = node.items() if isinstance(node, DictConfig) else enumerate(node)
    for k, v in items:
        key = f"{prefix}{k}" if isinstance(node, DictConfig) else f"{prefix.rstrip('.')}[{k}]"
        if isinstance(v, (DictConfig, ListConfig)):
            _finite_leaves(v, key + ".")
        elif isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{key}={v!r}: must be a finite number")


def check_values(cfg: DictConfig, stages: list[str]) -> None:
    """Check every value before any computation; raise ConfigError naming the key.
    ``stages``: the stages this run will execute (some checks apply to them only).
    Each key's own bounds are its schema field's declared domain (``schema_domains``;
    study.* the study's check, when one runs, joint.* the law's when the model is built);
    the bounds that tie a key to others are checked below."""
    _finite_leaves(cfg)
    from .dvc import untracked_table

    if (why := untracked_table(cfg)) is not None:  # DVC would keep the stage's old result
        raise ConfigError(why)
    for key in ("cluster.n_workers", "timedomain.chunk", "figures.dpi"):
        if isinstance(OmegaConf.select(cfg, key), bool) or not isinstance(OmegaConf.select(cfg, key), int):
            raise ConfigError(f"{key}={OmegaConf.select(cfg, key)!r}: must be an integer "
                              f"{key_domain(key).text(key_units(key))}")
    angle, beta = _num(cfg, "cutting.angle"), key_domain("cutting.angle")
    if not beta.contains(angle):  # below 1 deg the cut hardly loads X (u = sin(beta) < 0.018): radians typed as degrees
        hint = f"; {angle:g} rad would be {math.degrees(angle):.3g} deg" if 0 < angle < math.pi / 2 else ""
        raise ConfigError(f"cutting.angle={angle:g}: must be {beta.text('deg')} ({beta.why}{hint})")
    for key in schema_domains(law=""):  # every key's declared bounds (law "": no joint.* key)
        if key.split(".")[0] != "study":
            check_domain(cfg, key)
    if _num(cfg, "lobes.f_max") <= _num(cfg, "lobes.f_min"):
        raise ConfigError("lobes.f_max must be above lobes.f_min (Hz)")
    _range(cfg, "grid.spindle_speed", "rpm")
    _range(cfg, "grid.chip_width", "mm")
    _range(cfg, "figures.wide_speed", "rpm")
    # the bounds that tie a key to another (a grid, the feed, impact.f_max) apply where the stage that
    # uses the key runs: `stage=slop grid.chip_width.stop=3` need not move Fig. 10's widths
    b0, b1 = _num(cfg, "grid.chip_width.start"), _num(cfg, "grid.chip_width.stop")
    if "figures" in stages:
        _list_within(cfg, "figures.fig10_chip_widths", b0, b1, "mm",
                     "Fig. 10 draws each width's lobe diagram on the SLOP map: within its chip widths, "
                     "grid.chip_width.start..stop")
    if cfg.cluster.address is not None and not re.fullmatch(
            r"([a-z]+://)?(\[[0-9a-fA-F:.]+\]|[^\s/:\[\]]+):\d+", str(cfg.cluster.address)):
        raise ConfigError(f"cluster.address={cfg.cluster.address!r}: must be tcp://HOST:PORT of a "
                          "dask scheduler, or null for a local cluster")
    # time-domain sweep
    _range(cfg, "timedomain.spindle_speed", "rpm")
    _range(cfg, "timedomain.chip_width", "mm")
    n_max = float(grid_values(cfg.timedomain.spindle_speed).max())
    if 60.0 / n_max / _num(cfg, "timedomain.dt") < 20:
        raise ConfigError(f"timedomain.dt={_num(cfg, 'timedomain.dt'):g}: gives "
                          f"{60.0 / n_max / _num(cfg, 'timedomain.dt'):.1f} steps per revolution at "
                          f"{n_max:g} rpm, need at least 20 (dt <= {3.0 / n_max:.3g} s)")
    if "timedomain" in stages and _num(cfg, "timedomain.groove_depth") / _num(cfg, "feed") < 11:
        raise ConfigError(f"timedomain.groove_depth={_num(cfg, 'timedomain.groove_depth'):g} mm at feed="
                          f"{_num(cfg, 'feed'):g} mm/rev gives fewer than the 11 revolutions the "
                          "stability criterion needs")
    if cfg.timedomain.start not in ("step", "static"):
        raise ConfigError(f"timedomain.start={cfg.timedomain.start!r}: allowed are 'step', 'static'")
    from .model import mm, to_um  # units at the one door

    h_um = float(to_um(mm(_num(cfg, "feed"))))
    if {"timedomain", "robust"} & set(stages):  # the upper bound the feed sets
        _within("timedomain.kick", _num(cfg, "timedomain.kick"), key_domain("timedomain.kick").lo,
                KICK_MAX_FEEDS * h_um, "um",
                f"a small disturbance of the static equilibrium: at most {KICK_MAX_FEEDS:g} of the feed h = "
                f"{h_um:g} um, so that the tool stays in the cut; larger disturbances are the robust stage's, "
                "robust.max_perturbation")
    if not str(cfg.store.root):
        raise ConfigError("store.root: must be a directory path")
    # impact (hammer) pulses
    peaks = _list(cfg, "impact.peak_forces", "N", allow_empty=False)
    f_max = _num(cfg, "impact.f_max")
    pulse_max = PULSE_FT_MAX / f_max * 1e3 if "impact" in stages else math.inf
    durations = _list_within(cfg, "impact.durations", key_domain("impact.durations").lo, pulse_max, "ms",
                             f"a half-sine pulse excites up to about {PULSE_FT_MAX:g} / duration: its force "
                             f"spectrum is -20 dB there and zero at 1.5 / duration, so a longer pulse does not "
                             f"measure the compliance up to impact.f_max={f_max:g} Hz")
    if len(peaks) != len(durations):
        raise ConfigError(f"impact.peak_forces ({len(peaks)}) and impact.durations ({len(durations)}): "
                          "need one duration per peak force")
    from .model import durations as durations_s  # ms -> s at the one door

    seconds = durations_s(cfg)
    if _num(cfg, "impact.length") <= seconds.max():
        raise ConfigError("impact.length: the record must be longer than the longest pulse (s)")
    dt_max = min(float(seconds.min()) / 20, 1.0 / (20 * _num(cfg, "impact.f_max")))
    if _num(cfg, "impact.dt") > dt_max:
        raise ConfigError(f"impact.dt={_num(cfg, 'impact.dt'):g}: must be <= {dt_max:.3g} s (20 steps per "
                          "shortest pulse and per period of impact.f_max)")
    # frequency grid: enough points for the lobes to mean anything
    n_freq = (_num(cfg, "lobes.f_max") - _num(cfg, "lobes.f_min")) / _num(cfg, "lobes.df")
    if n_freq < 100:
        raise ConfigError(f"lobes.df={_num(cfg, 'lobes.df'):g}: gives {n_freq:.0f} frequency steps between "
                          "lobes.f_min and lobes.f_max; need at least 100 (df <= "
                          f"{(_num(cfg, 'lobes.f_max') - _num(cfg, 'lobes.f_min')) / 100:g} Hz)")
    # robust stability
    a_max_um = _num(cfg, "robust.max_perturbation") * h_um
    if "robust" in stages and a_max_um <= _num(cfg, "timedomain.kick"):
        raise ConfigError(f"robust.max_perturbation={_num(cfg, 'robust.max_perturbation'):g} feeds = {a_max_um:.3g} "
                          f"um at feed {_num(cfg, 'feed'):g} mm/rev is not above timedomain.kick="
                          f"{_num(cfg, 'timedomain.kick'):g} um: the largest disturbance the robust stage seeds must "
                          "exceed the local-stability kick, or every locally stable cut is 'robust' by construction")
    if "robust" in stages:
        margins_resolved(cfg, "timedomain", "the robust stage's recommended cuts")
    if cfg.robust.revolutions is None and "robust" in stages and \
            _num(cfg, "timedomain.groove_depth") / _num(cfg, "feed") < 11:
        raise ConfigError(f"robust.revolutions=null: timedomain.groove_depth={_num(cfg, 'timedomain.groove_depth'):g} "
                          f"mm at feed={_num(cfg, 'feed'):g} mm/rev gives fewer than the 11 revolutions the "
                          "stability criterion needs (set robust.revolutions)")
    if "study" in stages:  # the study's definition, its values and its cost (pipeline/study.py; imported by
        import importlib  # name, so that only the study stage's code depends on it: dvc.yaml's deps)

        importlib.import_module("pipeline.study").check(cfg)



def margins_resolved(cfg: DictConfig, grid: str, what: str) -> None:
    """Refuse a grid (``grid``.chip_width, ``grid``.spindle_speed) on which no cut
    could keep the margins (``physics.robust.safe_with_margins``): its range is
    narrower than the margin box, or its step coarser than the margin at every
    cut whose box fits. ``what`` the margins are for."""
    from .physics.robust import margin_fits, margin_steps

    w, s = _num(cfg, "robust.width_margin"), _num(cfg, "robust.speed_margin")
    b, n = grid_values(cfg[grid].chip_width), grid_values(cfg[grid].spindle_speed)
    fits_b, fits_n = margin_fits(b, n, w, s)
    db, dn = margin_steps(b, n, w, s)
    problems = []
    for fits, key, vals, margin, step, unit, box in (
            (fits_b, "chip_width", b, "robust.width_margin", db, "mm", f"b to {1 + w:g} b"),
            (fits_n, "spindle_speed", n, "robust.speed_margin", dn, "rpm", f"n +- {s:.3g} n")):
        if fits.any():
            continue
        m = w if key == "chip_width" else s
        if vals.size < 2 or vals[-1] / vals[0] < ((1 + w) if key == "chip_width" else (1 + s) / (1 - s)):
            problems.append(f"{grid}.{key} ({vals[0]:g}-{vals[-1]:g} {unit}) is narrower than the margin box of "
                            f"{margin}={m:g} ({box}): widen the range")
        else:
            problems.append(f"{grid}.{key}.step={float(cfg[grid][key].step):g} {unit} is coarser than {margin}={m:g} "
                            f"at every cut whose box ({box}) fits the grid: the box would hold no neighbour, "
                            f"nothing of the drift it promises would be checked; allowed: {grid}.{key}.step <= "
                            f"{step:.4g} {unit} (or a larger {margin}, or {margin}=0 for no margin)")
    if problems:
        raise ConfigError(f"no cut of the grid can keep the margins of {what}: " + "; ".join(problems))


def grid_values(rng) -> np.ndarray:
    """Points of a start/stop/step range, stop included when on the grid."""
    n = int(math.floor((float(rng.stop) - float(rng.start)) / float(rng.step) + 1e-9)) + 1
    return np.round(float(rng.start) + float(rng.step) * np.arange(n), 10)


def percent(fraction: float, digits: int = 1) -> str:
    """A share as a percentage with ``digits`` decimals (``97.8%``), and more
    where that would round it to 0 % or 100 % without its being so: 4 cuts of
    9191 are ``0.04%``, their agreement ``99.96%``, never ``0.0%`` and
    ``100.0%`` beside the cells a figure shows."""
    x = float(fraction)
    if x != x:
        return "nan%"
    while digits < 6 and 0 < x < 1 and round(100 * x, digits) in (0.0, 100.0):
        digits += 1
    return f"{100 * x:.{digits}f}%"


def feed_label(feed: float) -> str:
    """Directory label of a feed: ``feed-0.04`` (shortest repr of the value)."""
    return f"feed-{float(feed)!r}"


def feed_of_label(label: str) -> float | None:
    """The feed (mm/rev) a folder's name ``feed-<h>`` labels (``feed_label``'s
    inverse), None for any other name."""
    if not label.startswith("feed-"):
        return None
    try:
        return float(label[len("feed-"):])
    except ValueError:
        return None


def stored_feeds(ds) -> dict[str, float]:
    """The feeds (mm/rev) a per-feed store says it holds: its attribute
    ``feed`` and its scalar coordinate ``feed``, by what says it (either may
    be missing). The store's folder must label the same feed: one copied or
    moved into another feed's folder would be read as that feed's results
    (``experiment_store._open`` refuses it, ``contract`` reports it)."""
    out = {}
    if ds.attrs.get("feed") is not None:
        out["attribute feed"] = ds.attrs["feed"]
    if "feed" in ds.coords and ds["feed"].ndim == 0:
        out["coordinate feed"] = ds["feed"].values.item()
    return out


def resolved(cfg: DictConfig) -> dict:
    """The configuration as plain, resolved Python (dicts, lists, scalars):
    what a run reads many times, converted once (``Context.tree``)."""
    return OmegaConf.to_container(cfg, resolve=True)


def select(tree: dict, key: str):
    """The value at a dotted ``key`` of a resolved tree, None when absent (as
    ``OmegaConf.select`` on the configuration)."""
    node = tree
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def to_yaml(cfg: DictConfig | dict, drop=()) -> str:
    """The resolved configuration (or its ``resolved`` tree) as YAML, without
    the top-level keys ``drop``; the same text as ``OmegaConf.to_yaml``, made
    by the C YAML dumper."""
    import yaml

    tree = dict(cfg) if isinstance(cfg, dict) else resolved(cfg)
    for key in drop:
        tree.pop(key, None)
    return yaml.dump(tree, sort_keys=False, Dumper=getattr(yaml, "CSafeDumper", yaml.SafeDumper))


def plain(value):
    """A configuration value as plain JSON-able Python (ints of float keys as floats)."""
    if isinstance(value, (DictConfig, ListConfig)):
        value = OmegaConf.to_container(value, resolve=True)
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if hasattr(value, "value") and not isinstance(value, (int, float, str)):  # an Enum
        return value.value
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float)):
        return float(value)
    return value


def from_conf_alone(sources) -> bool:
    """Hydra's config sources ``[(provider, scheme, path), ...]`` are conf/
    alone: Hydra's own, this project's conf/ as the primary config dir, the
    schema (no ``-cd DIR``, no added search path)."""
    return [tuple(map(str, src)) for src in sources] == [
        ("hydra", "pkg", "hydra.conf"), ("main", "file", str(CONF_DIR)), ("schema", "structured", "")]


def compose(overrides=()) -> DictConfig:
    """The configuration of ``conf/`` with ``overrides``, as the command line
    composes it (for notebooks, tests and the store's notion of the defaults):
    always conf/'s, also inside a Hydra app started with another config dir
    (``-cd DIR``), whose own composition is left as it was."""
    from hydra import compose as hydra_compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    def of_conf():
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
            return hydra_compose(config_name="config", overrides=list(overrides))

    register()
    outer = GlobalHydra.instance()
    if not outer.is_initialized():
        return of_conf()
    if from_conf_alone((s.provider, s.scheme(), s.path) for s in outer.config_loader().get_sources()):
        return hydra_compose(config_name="config", overrides=list(overrides))  # inside a Hydra app of conf/
    app = outer.hydra
    outer.clear()
    try:
        return of_conf()
    finally:
        GlobalHydra.instance().clear()
        GlobalHydra.instance().initialize(app)
