"""Design and uncertainty studies: the SLOP map of many configurations, on dask,
as one labelled dataset per study (docs/studies.md).

A study varies configuration keys of the experiment's configuration (its
*base*) and evaluates SLOP at every point:

- **grid** (design): one or two keys over lists or ranges; the dataset's
  dims are the keys (named by their last part, with units) and the map's;
- **montecarlo** (uncertainty): keys drawn from distributions (normal,
  lognormal, uniform, each truncated where asked); the dataset keeps every
  sample's map and adds the statistics: ``probability_stable`` with its
  interval, quantiles of ``b_crit``, the recommended cut, and with
  ``sensitivity`` the Sobol indices (SALib, Saltelli's design).

A point needs no lobe cache: it linearizes its configuration at exactly the
cut loads of its chip-width grid (and the baseline load), takes the lobe
diagram of each and evaluates every chip width at its own load, on every
static branch (no interpolation in load).

This module is what the dask workers import (``evaluate_batch``): numpy and
the model at module level, the rest where it is needed. Layout of the
store and how it resumes: ``template``, ``write_template``, ``state`` and
``finish`` below, on ``pipeline/regions.py``.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import regions

# ---------------------------------------------------------------------------
# what a study may vary
# ---------------------------------------------------------------------------
KINDS = ("grid", "montecarlo")
DISTRIBUTIONS = {"normal": ("mean", "sd", "low", "high", "relative"),
                 "lognormal": ("median", "sigma", "low", "high", "relative"),
                 "uniform": ("low", "high", "relative")}
GRID_FIELDS = ("values", "start", "stop", "step", "num")
SAMPLINGS = ("random", "lhs", "sobol")
INTERVALS = ("wilson", "clopper-pearson")
#: groups whose numbers a study may vary (grid.*: the map's own axes; the rest: how runs run)
GROUPS = ("feed", "structure", "joint", "cutting", "lobes", "slop", "timedomain", "impact")
#: names a parameter's coordinate may not take
RESERVED = {"chip_width", "spindle_speed", "sample", "quantile", "parameter", "feed"}
QUANTILES = (0.05, 0.5, 0.95)
#: a truncation (normal, lognormal) more than this many standard deviations of the sampled normal
#: variable (x for a normal, ln x for a lognormal) from its centre keeps (almost) no probability
#: (P(Z > 30) = 5e-198): every sample would sit at the truncation's edge, or be inf or NaN
TRUNCATION_SD = 30.0
#: seconds of work a task should hold (points are batched up to it)
TASK_S = 4.0
#: TEST-ONLY hook: seconds each task sleeps (to test a study killed while it runs). Never set it outside tests.
TEST_SLEEP_ENV = "PIPELINE_TEST_STUDY_SLEEP"


def _err(msg: str):
    from .config import ConfigError

    return ConfigError(msg)


@dataclass(frozen=True)
class Param:
    """One varied key: its grid values, or its distribution (in the key's units)."""

    key: str
    name: str  # the coordinate's name
    units: str
    base: float  # the value in the base configuration
    values: tuple = ()  # grid
    dist: str = ""  # montecarlo: normal | lognormal | uniform
    loc: float = math.nan  # normal: mean; lognormal: median; uniform: low
    scale: float = math.nan  # normal: sd; lognormal: sigma of ln; uniform: high - low
    low: float = -math.inf  # truncation (normal, lognormal)
    high: float = math.inf

    @property
    def where(self) -> str:
        return f"study.parameters.{self.key}"

    def support(self) -> tuple[float, float, bool]:
        """(lowest, highest value, the lowest is excluded) the distribution can give."""
        if self.dist == "uniform":
            return self.loc, self.loc + self.scale, False
        if self.scale == 0:
            return self.loc, self.loc, False
        if self.dist == "lognormal":
            return max(self.low, 0.0), self.high, self.low <= 0
        return self.low, self.high, False

    def ppf(self, u) -> np.ndarray:
        """Values at the probabilities ``u`` (the inverse of the distribution function)."""
        from scipy import stats

        u = np.clip(np.asarray(u, dtype=float), 1e-12, 1 - 1e-12)
        if self.dist == "uniform":
            return self.loc + self.scale * u
        if self.scale == 0:
            return np.full(u.shape, self.loc)
        if self.dist == "normal":
            if math.isinf(self.low) and math.isinf(self.high):
                return stats.norm.ppf(u, self.loc, self.scale)
            a, b = (self.low - self.loc) / self.scale, (self.high - self.loc) / self.scale
            return np.clip(stats.truncnorm.ppf(u, a, b, self.loc, self.scale), self.low, self.high)
        # lognormal: ln X = ln(median) + sigma Z, truncated in Z
        mu = math.log(self.loc)
        a, b = self.z_bounds()
        z = stats.norm.ppf(u) if math.isinf(a) and math.isinf(b) else stats.truncnorm.ppf(u, a, b)
        return np.clip(np.exp(mu + self.scale * z), self.low, self.high)

    def z_bounds(self) -> tuple[float, float]:
        """The truncation low..high in standard deviations of the sampled normal variable Z from
        its centre (normal: x = mean + sd Z; lognormal: ln x = ln(median) + sigma Z): where the
        samples are drawn (``ppf``, truncated in Z). For scale > 0."""
        if self.dist == "lognormal":
            mu = math.log(self.loc)
            return ((math.log(self.low) - mu) / self.scale if self.low > 0 else -math.inf,
                    (math.log(self.high) - mu) / self.scale if math.isfinite(self.high) else math.inf)
        return (self.low - self.loc) / self.scale, (self.high - self.loc) / self.scale

    def record(self) -> dict:
        """The resolved definition (absolute numbers) as it enters the study's key."""
        if self.values:
            return {"values": [float(v) for v in self.values]}
        out = {"dist": self.dist}
        if self.dist == "uniform":
            out.update(low=self.loc, high=self.loc + self.scale)
        else:
            out.update({("mean" if self.dist == "normal" else "median"): self.loc,
                        ("sd" if self.dist == "normal" else "sigma"): self.scale})
            out.update({k: v for k, v in (("low", self.low), ("high", self.high)) if math.isfinite(v)})
        return out

    def text(self) -> str:
        u = f" {self.units}" if self.units not in ("1", "") else ""
        if self.values:
            return f"{self.key} in [{', '.join(f'{v:g}' for v in self.values)}]{u}"
        r = self.record()
        if self.dist == "uniform":
            return f"{self.key} ~ uniform({r['low']:.4g}, {r['high']:.4g}){u}"
        trunc = "".join(f", {k} {r[k]:.4g}" for k in ("low", "high") if k in r)
        if self.dist == "normal":
            return f"{self.key} ~ normal(mean {self.loc:.4g}, sd {self.scale:.4g}{trunc}){u}"
        return f"{self.key} ~ lognormal(median {self.loc:.4g}, sigma {self.scale:.4g}{trunc}){u}"


# ---------------------------------------------------------------------------
# reading and checking a study's definition
# ---------------------------------------------------------------------------
def kind(cfg) -> str:
    return str(cfg.study.kind)


def _definitions(cfg) -> list[tuple[str, object]]:
    """(dotted key, definition) of ``study.parameters`` (nested by group)."""
    from omegaconf import OmegaConf

    tree = OmegaConf.to_container(cfg.study.parameters, resolve=True) if cfg.study.parameters is not None else {}
    if not isinstance(tree, dict):
        raise _err(f"study.parameters={tree!r}: must map configuration keys (nested by group, as in conf/) "
                   "to their values or distributions")
    out = []
    given = {}  # dotted key -> how the definition wrote it (nested and dotted forms flatten to one key)

    def walk(node, path):
        for k, v in node.items():
            here = (*path, str(k))
            key = ".".join(here)
            # a group of keys, or one key's definition: a definition's fields are numbers or lists, so a mapping
            # under a field's name is a key of that name (timedomain: {spindle_speed: {step: {dist: ...}}} is
            # timedomain.spindle_speed.step's distribution, not a range of timedomain.spindle_speed)
            if isinstance(v, dict) and (not (set(v) & (set(GRID_FIELDS) | {"dist"}))
                                        or any(isinstance(x, dict) for x in v.values())):
                if not v:
                    raise _err(f"study.parameters.{key}: empty; give values or a distribution")
                walk(v, here)
            else:
                form = "".join(f"{p}: {{" for p in here[:-1]) + here[-1] + "}" * (len(here) - 1)
                if key in given:
                    raise _err(f"study.parameters.{key}: given twice (as {given[key]} and as {form}: nested "
                               "and dotted forms name the same key); define each key once")
                given[key] = form
                out.append((key, v))

    walk(tree, ())
    return out


def _key_value(cfg, key: str) -> float:
    """The base value of a key a study may vary; refuses any other key, naming it."""
    import difflib

    from omegaconf import OmegaConf

    where = f"study.parameters.{key}"
    group = key.split(".")[0]
    if group == "grid":
        raise _err(f"{where}: grid.* are the axes of every map of the study (chip width and speed), not a "
                   "parameter; vary a key of " + ", ".join(GROUPS))
    if group == "study":
        raise _err(f"{where}: a study cannot vary its own definition")
    value = OmegaConf.select(cfg, key, default="__missing__", throw_on_missing=False)
    if isinstance(value, str) and value == "__missing__":
        from .context import flat

        known = [k for k in flat(OmegaConf.to_container(cfg, resolve=True)) if k.split(".")[0] in GROUPS]
        near = difflib.get_close_matches(key, known, n=1)
        raise _err(f"{where}: {key} is not a configuration key" + (f" (did you mean {near[0]}?)" if near else ""))
    if group not in GROUPS:
        raise _err(f"{where}: {key} says how the pipeline runs, not what it computes; a study varies the "
                   f"numbers of {', '.join(GROUPS)}")
    if isinstance(value, bool) or not isinstance(value, float):
        raise _err(f"{where}: {key}={value!r} is not a numeric configuration key (a study varies "
                   "real-valued keys such as joint.preload, cutting.ks, structure.b1)")
    return float(value)


def depends_on() -> tuple[str, ...]:
    """The keys a study's results depend on: the study stage's declared ``params``
    (stages/study.py; a group stands for all its keys)."""
    from stages import registry

    return tuple(registry()["study"].params)


def _depends_check(key: str) -> None:
    """A grid study varies only keys its results depend on: over any other key every
    point has the same map, and the headline's best design would be an arbitrary tie.
    (A montecarlo study may carry one: its Sobol indices are 0, docs/studies.md (c).)"""
    allowed = [a for a in depends_on() if a.split(".")[0] != "grid"]  # grid.*: the maps' axes, refused before
    if not any(key == a or key.startswith(a + ".") for a in allowed):
        raise _err(f"study.parameters.{key}: a grid study's results do not depend on {key} (every point would "
                   f"give the same map, and the best design an arbitrary tie); vary a key the study stage "
                   f"depends on: {', '.join(allowed)} (a group stands for its keys; stages/study.py params)")


def _number(where: str, value, *, positive=False, nonnegative=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _err(f"{where}={value!r}: must be a finite number")
    if positive and value <= 0:
        raise _err(f"{where}={value!r}: must be > 0")
    if nonnegative and value < 0:
        raise _err(f"{where}={value!r}: must be >= 0")
    return float(value)


def _coordinate_names(keys: list[str]) -> dict[str, str]:
    last = [k.split(".")[-1] for k in keys]
    out = {}
    for k, name in zip(keys, last):
        clash = last.count(name) > 1 or (name in RESERVED and k != "feed")
        out[k] = k.replace(".", "_") if clash else name
    return out


def _grid_param(cfg, key, spec, name, units, base) -> Param:
    where = f"study.parameters.{key}"
    if isinstance(spec, (list, tuple)):
        spec = {"values": list(spec)}
    if not isinstance(spec, dict):
        raise _err(f"{where}={spec!r}: give values: [...], or start, stop and step or num")
    unknown = sorted(set(spec) - set(GRID_FIELDS))
    if unknown or "dist" in spec:
        raise _err(f"{where}: {', '.join(unknown or ['dist'])}: not a field of a grid study's parameter "
                   f"(allowed: {', '.join(GRID_FIELDS)}); distributions belong to study.kind=montecarlo")
    if "values" in spec:
        if set(spec) != {"values"}:
            raise _err(f"{where}: give either values or start/stop/step|num, not both")
        vals = spec["values"]
        if not isinstance(vals, (list, tuple)) or len(vals) == 0:
            raise _err(f"{where}.values: empty; give at least one value ({units})")
        vals = [_number(f"{where}.values[{i}]", v) for i, v in enumerate(vals)]
    else:
        missing = [f for f in ("start", "stop") if f not in spec]
        if missing or ("step" in spec) == ("num" in spec):
            raise _err(f"{where}: a range needs start, stop and one of step or num")
        start, stop = _number(f"{where}.start", spec["start"]), _number(f"{where}.stop", spec["stop"])
        if stop < start:
            raise _err(f"{where}: start={start:g} > stop={stop:g}: the range is empty ({units})")
        if "num" in spec:
            num = spec["num"]
            if isinstance(num, bool) or not isinstance(num, int) or num < 1:
                raise _err(f"{where}.num={num!r}: the range is empty; need an integer >= 1")
            if num > 1 and stop == start:
                raise _err(f"{where}: start = stop = {start:g} with num={num}: the values would repeat")
            if num == 1 and stop != start:  # linspace would give start only and drop the stop asked for
                raise _err(f"{where}.num=1: a range from start={start:g} to stop={stop:g} needs num >= 2 (its "
                           f"ends and the values between); for one value give values: [{start:g}]")
            # rounded as a step's range below: linspace(0.01, 0.1, 10) gives feed 0.04000000000000001, a
            # point no experiment, robust map or .sel(feed=0.04) of the same value finds
            vals = list(np.round(np.linspace(start, stop, num), 10)) if num > 1 else [start]
        else:
            from .config import range_steps

            step = _number(f"{where}.step", spec["step"], positive=True)
            n = range_steps(where, start, stop, step, units) + 1  # refuses a step that ends short of the stop
            if n > 100000:
                raise _err(f"{where}: {n} values from {start:g} to {stop:g} in steps of {step:g}; at most 100000")
            vals = list(np.round(start + step * np.arange(n), 10))
    if len(set(vals)) != len(vals):
        raise _err(f"{where}: the values repeat ({vals}); each must appear once")
    return Param(key=key, name=name, units=units, base=base, values=tuple(float(v) for v in vals))


def _distribution_param(cfg, key, spec, name, units, base) -> Param:
    where = f"study.parameters.{key}"
    if not isinstance(spec, dict) or "dist" not in spec:
        raise _err(f"{where}: a montecarlo study needs a distribution: {{dist: normal|lognormal|uniform, ...}} "
                   "(docs/studies.md)")
    dist = spec["dist"]
    if dist not in DISTRIBUTIONS:
        raise _err(f"{where}.dist={dist!r}: allowed are {', '.join(DISTRIBUTIONS)}")
    unknown = sorted(set(spec) - set(DISTRIBUTIONS[dist]) - {"dist"})
    if unknown:
        raise _err(f"{where}: {', '.join(unknown)}: not a field of a {dist} distribution "
                   f"(allowed: {', '.join(DISTRIBUTIONS[dist])})")
    relative = spec.get("relative", False)
    if not isinstance(relative, bool):
        raise _err(f"{where}.relative={relative!r}: must be true or false")
    if relative and not base > 0:
        raise _err(f"{where}: relative: true needs a base value > 0 ({key}={base:g})")
    f = base if relative else 1.0

    def num(field_, *, scaled=True, **kw):
        if field_ not in spec:
            raise _err(f"{where}: a {dist} distribution needs {field_}")
        return _number(f"{where}.{field_}", spec[field_], **kw) * (f if scaled else 1.0)

    low = num("low") if "low" in spec else -math.inf
    high = num("high") if "high" in spec else math.inf
    if dist == "uniform":
        low, high = num("low"), num("high")
        if high < low:
            raise _err(f"{where}: low={low:g} > high={high:g}: an empty distribution ({units})")
        return Param(key=key, name=name, units=units, base=base, dist=dist, loc=low, scale=high - low)
    if low >= high:
        raise _err(f"{where}: low={low:g} >= high={high:g}: the truncation leaves nothing ({units})")
    if dist == "normal":
        mean = num("mean") if "mean" in spec else base
        sd = num("sd", nonnegative=True)
        if sd == 0 and not low <= mean <= high:
            raise _err(f"{where}: sd=0 puts every sample at the mean {mean:g}, outside low/high")
        p = Param(key=key, name=name, units=units, base=base, dist=dist, loc=mean, scale=sd, low=low, high=high)
        if sd > 0:
            _truncation_check(p)
        return p
    median = num("median", positive=True) if "median" in spec else base
    if median <= 0:
        raise _err(f"{where}: a lognormal distribution needs a median > 0 (the base value is {base:g})")
    sigma = num("sigma", scaled=False, nonnegative=True)
    if high <= 0:
        raise _err(f"{where}: high={high:g}: a lognormal distribution has only values > 0")
    if sigma == 0 and not low <= median <= high:
        raise _err(f"{where}: sigma=0 puts every sample at the median {median:g}, outside low/high")
    p = Param(key=key, name=name, units=units, base=base, dist=dist, loc=median, scale=sigma, low=low, high=high)
    if sigma > 0:
        _truncation_check(p)
    return p


def _truncation_check(p: Param) -> None:
    """Refuse a truncation that keeps (almost) no probability: low..high more than
    ``TRUNCATION_SD`` standard deviations of Z from the centre, where the samples are
    drawn (``Param.z_bounds``; for a lognormal in ln space, not in x). Its samples
    would all sit at the edge (a plausible value of a distribution not asked for),
    or be inf or NaN."""
    from scipy import stats

    a, b = p.z_bounds()
    if not (a > TRUNCATION_SD or b < -TRUNCATION_SD):
        return
    u = f" {p.units}" if p.units not in ("1", "") else ""
    kept = float(stats.norm.sf(a) if a > TRUNCATION_SD else stats.norm.cdf(b))
    side, edge, z = ("low", p.low, a) if a > TRUNCATION_SD else ("high", p.high, b)
    if p.dist == "lognormal":
        where = (f"ln({side}) lies {abs(z):.3g} sigma from ln(median) (median {p.loc:g}{u}, {side} {edge:g}{u}, "
                 f"sigma {p.scale:g} of ln x)")
        allowed = (f"low <= median exp({TRUNCATION_SD:g} sigma) = {p.loc * math.exp(min(TRUNCATION_SD * p.scale, 700)):.4g}"
                   f"{u} and high >= median exp(-{TRUNCATION_SD:g} sigma) = "
                   f"{p.loc * math.exp(-min(TRUNCATION_SD * p.scale, 700)):.4g}{u}")
    else:
        where = f"{side} {edge:g}{u} lies {abs(z):.3g} sd from the mean {p.loc:g}{u} (sd {p.scale:g}{u})"
        allowed = (f"low <= mean + {TRUNCATION_SD:g} sd = {p.loc + TRUNCATION_SD * p.scale:.4g}{u} and "
                   f"high >= mean - {TRUNCATION_SD:g} sd = {p.loc - TRUNCATION_SD * p.scale:.4g}{u}")
    raise _err(f"{p.where}: {where}: the truncation keeps a probability of "
               + (f"{kept:.2g}" if kept > 0 else "below 1e-300")
               + f" of this {p.dist} distribution, so every sample would sit at its {side} edge (or be inf or NaN); "
               f"allowed: low..high within {TRUNCATION_SD:g} "
               + ("sigma of ln x from ln(median)" if p.dist == "lognormal" else "sd from the mean")
               + f", {allowed} (or a larger {'sigma' if p.dist == 'lognormal' else 'sd'})")


def parameters(cfg) -> list[Param]:
    """The varied keys of ``cfg.study`` with their values or distributions (checked,
    in the units of conf/); refuses naming the key."""
    from .config import key_units

    defs = _definitions(cfg)
    k = kind(cfg)
    if not defs:
        raise _err("study.parameters: no keys to vary; name one or two (grid) or any number (montecarlo) "
                   "of configuration keys, e.g. joint: {preload: {values: [100.0, 140.0, 200.0]}}")
    keys = [key for key, _ in defs]
    names = _coordinate_names(keys)
    out = []
    for key, spec in defs:
        base = _key_value(cfg, key)
        if k == "grid":
            _depends_check(key)
        units = key_units(key, law=str(cfg.joint.law))  # the schema's (refused when it declares none)
        make = _grid_param if k == "grid" else _distribution_param
        out.append(make(cfg, key, spec, names[key], units, base))
    if k == "grid" and len(out) > 2:
        raise _err(f"study.parameters: a grid study crosses one or two keys, not {len(out)} "
                   f"({', '.join(keys)}); use kind=montecarlo for more")
    return out


def _domain_check(p: Param, law: str) -> None:
    """A distribution (or grid value) that can leave the key's domain is refused: the
    domain its schema field declares (``config.key_domain``: the bounds ``check_values``
    applies too; a key without one is refused by name, never left unchecked)."""
    from .config import key_domain

    dom = key_domain(p.key, law)
    lo, lo_open, hi, hi_open = dom.lo, dom.lo_open, dom.hi, dom.hi_open
    u = f" {p.units}" if p.units != "1" else ""
    if p.values:
        for v in p.values:
            if v < lo or (lo_open and v == lo) or v > hi or (hi_open and v == hi):
                raise _err(f"{p.where}: {v:g}{u} is unphysical ({p.key} must be "
                           f"{'>' if lo_open else '>='} {lo:g}{u}" + (f" and {'<' if hi_open else '<='} {hi:g}{u}"
                                                                       if math.isfinite(hi) else "") + ")")
        return
    s_lo, s_hi, s_lo_open = p.support()
    below = s_lo < lo or (s_lo == lo and lo_open and not s_lo_open)
    above = s_hi > hi or (s_hi == hi and hi_open)
    if below or above:
        side, bound = ("low", lo) if below else ("high", hi)
        can = (f"values {'<=' if lo_open else '<'} {lo:g}{u}" if below else
               f"values {'>=' if hi_open else '>'} {hi:g}{u}")
        how = "without truncation" if (below and math.isinf(p.low) and p.dist == "normal") or \
                                       (above and math.isinf(p.high)) else ("as given" if p.dist == "uniform" else "as truncated")
        must = ('>' if lo_open else '>=') if below else ('<' if hi_open else '<=')
        raise _err(f"{p.where}: this {p.dist} distribution {how} can produce {can}, which is unphysical "
                   f"({p.key} must be {must} {bound:g}{u}); truncate it ({side}: ...)"
                   + (" or use a lognormal distribution" if below and lo == 0 else ""))


def _with(cfg, values: dict):
    """A copy of ``cfg`` with ``values`` ({dotted key: value})."""
    import copy

    from omegaconf import OmegaConf

    c = copy.deepcopy(cfg)
    for key, value in values.items():
        OmegaConf.update(c, key, float(value), merge=False)
    return c


def _value_check(cfg, p: Param, value: float, what: str) -> None:
    """Run the configuration's own checks and the model's plausibility on ``value``."""
    from .config import ConfigError, check_values
    from .model import build

    try:
        c = _with(cfg, {p.key: value})
        check_values(c, [])
        build(c, lobes=True)
    except ConfigError as exc:
        u = f" {p.units}" if p.units != "1" else ""
        raise _err(f"{p.where}: {p.key}={value:g}{u} ({what}) is refused: {exc}") from None


def check(cfg) -> None:
    """Every check of a study before any work (``config.check_values`` calls it
    for ``stage=study``): the definition, the physics of its values, its cost."""
    k = kind(cfg)
    s = cfg.study
    if k == "none":
        if bool(cfg.alone):  # under DVC: the study stage has nothing to do
            return
        from .config import CONF_DIR

        names = sorted(p.stem for p in (CONF_DIR / "study").glob("*.yaml") if p.stem != "none")
        raise _err(f"stage=study: choose a study with study=NAME ({', '.join(names)}: conf/study/), "
                   "or define one (docs/studies.md)")
    if k not in KINDS:
        raise _err(f"study.kind={k!r}: allowed are none, {', '.join(KINDS)}")
    from .config import margins_resolved

    margins_resolved(cfg, "grid", "a study's most productive cuts")
    name = str(s.name)
    if not name or name == "none" or not all(c.isalnum() or c in "_-." for c in name) or name.startswith("."):
        raise _err(f"study.name={name!r}: the dataset's name (letters, digits, _ - .); not 'none'")
    params = parameters(cfg)
    if k == "grid":
        if bool(s.sensitivity):
            raise _err("study.sensitivity: Sobol indices need kind=montecarlo")
    else:
        from .config import check_domain, key_domain

        n = s.samples
        for key, v in (("study.samples", n), ("study.seed", s.seed)):
            if isinstance(v, bool) or not isinstance(v, int):
                raise _err(f"{key}={v!r}: must be an integer {key_domain(key).text()}")
        for key in ("study.samples", "study.seed", "study.confidence", "study.cut_chip_width",
                    "study.cut_spindle_speed"):  # their declared domains (the schema's fields)
            check_domain(cfg, key)
        if s.sampling not in SAMPLINGS:
            raise _err(f"study.sampling={s.sampling!r}: allowed are {', '.join(SAMPLINGS)}")
        if (s.sampling == "sobol" or s.sensitivity) and (n < 2 or n & (n - 1)):
            raise _err(f"study.samples={n}: the Sobol' sequence" + (" of Saltelli's design" if s.sensitivity else "")
                       + f" needs a power of 2 (e.g. {2 ** max(1, round(math.log2(max(n, 2))))})")
        if s.interval not in INTERVALS:
            raise _err(f"study.interval={s.interval!r}: allowed are {', '.join(INTERVALS)}")
        _cut(cfg)
    for p in params:
        _domain_check(p, str(cfg.joint.law))
    if k == "grid":
        n_points = int(np.prod([len(p.values) for p in params]))
    else:
        n_points = int(s.samples) * (len(params) + 2 if s.sensitivity else 1)
    _cost_check(cfg, k, n_points)  # before drawing the samples
    # the configuration's own checks and the model's plausibility, at the values the points will have
    des = design(cfg, params)
    for j, p in enumerate(params):
        column = des.values[:, j]
        for value, what in ((float(column.min()), "the smallest value of the study"),
                            (float(column.max()), "the largest value of the study")):
            _value_check(cfg, p, value, what)
    if k == "grid":
        for p in params:
            for v in (p.values if len(p.values) <= 100 else ()):
                _value_check(cfg, p, v, "a value of the study")
    _points_within_the_law(cfg, des)


def _points_within_the_law(cfg, des: Design) -> None:
    """A tabulated law: every point's static operating points within the
    table (``model.within_the_law``), before any work; found by the points
    themselves, the study stopped at the first such point, after the points
    before it, and a rerun stopped there again. Nothing to do for a law given
    everywhere."""
    from .config import ConfigError
    from .model import build, within_the_law

    if build(cfg).law.defined_span() is None:
        return
    keys = [p.key for p in des.params]
    for row in np.unique(des.values, axis=0):
        c = _with(cfg, dict(zip(keys, row)))
        try:
            within_the_law(c, build(c), [])
        except ConfigError as exc:
            point = ", ".join(f"{p.key}={v:g}" for p, v in zip(des.params, row))
            raise _err(f"study point {point}: {exc}") from None


def _cut(cfg) -> tuple[float, float] | None:
    """The cut whose probability a montecarlo study reports (mm, rpm), or None."""
    from .config import grid_values

    b, n = cfg.study.cut_chip_width, cfg.study.cut_spindle_speed
    if (b is None) != (n is None):
        raise _err("study.cut_chip_width, study.cut_spindle_speed: give both (a cut) or neither (the base "
                   "configuration's most productive stable cut)")
    if b is None:
        return None
    chip, speeds = grid_values(cfg.grid.chip_width), grid_values(cfg.grid.spindle_speed)
    for key, v, grid, unit in (("study.cut_chip_width", b, chip, "mm"), ("study.cut_spindle_speed", n, speeds, "rpm")):
        v = _number(key, v)
        if not grid[0] <= v <= grid[-1]:
            raise _err(f"{key}={v:g} {unit}: outside the map ({grid[0]:g} to {grid[-1]:g} {unit}, grid.*)")
        near = grid[np.argsort(np.abs(grid - v), kind="stable")[:2]]
        step = float(np.min(np.diff(grid))) if grid.size > 1 else 1.0
        if abs(near[0] - v) > 1e-6 * step:  # the probability is a cell's: the nearest one's, silently, before
            raise _err(f"{key}={v:g} {unit}: not a cell of the map (grid.{key.split('_', 1)[1]}: {grid[0]:g} to "
                       f"{grid[-1]:g} step {step:g} {unit}); the nearest: {' or '.join(f'{x:g}' for x in sorted(near))}"
                       f" {unit}")
    return float(b), float(n)


# ---------------------------------------------------------------------------
# the points
# ---------------------------------------------------------------------------
@dataclass
class Design:
    """The points of a study: ``values`` (n_points, D) in the keys' units, on a
    point grid of ``shape`` with dims ``dims`` (row-major)."""

    kind: str
    params: list
    dims: tuple
    shape: tuple
    values: np.ndarray
    base_n: int = 0  # Saltelli's N (sensitivity)
    sampling: str = ""

    @property
    def n_points(self) -> int:
        return int(np.prod(self.shape))

    @property
    def keys(self) -> list[str]:
        return [p.key for p in self.params]

    def region_values(self, rows: slice) -> np.ndarray:
        """The points of a region (rows of the first point dim, all of the others)."""
        inner = int(np.prod(self.shape[1:])) if len(self.shape) > 1 else 1
        return self.values[rows.start * inner:rows.stop * inner]

    def saltelli(self) -> dict:
        """Rows of Saltelli's matrices A, B and AB_i (sensitivity designs)."""
        d = len(self.params)
        idx = np.arange(self.n_points)
        step = d + 2
        return {"A": idx[idx % step == 0], "B": idx[idx % step == d + 1]}

    def independent_rows(self) -> np.ndarray:
        """The samples that are draws of the joint distribution (all; Saltelli: A and B)."""
        if self.base_n:
            s = self.saltelli()
            return np.sort(np.r_[s["A"], s["B"]])
        return np.arange(self.n_points)


def unit_samples(n: int, d: int, seed: int, sampling: str, sensitivity: bool) -> np.ndarray:
    """Points of the unit hypercube [0, 1)^d: Saltelli's design (SALib, n (d + 2)
    rows, no second order) or n random, Latin-hypercube or scrambled Sobol' rows."""
    from scipy.stats import qmc

    if sensitivity:
        from SALib.sample import sobol as saltelli

        problem = {"num_vars": d, "names": [f"x{i}" for i in range(d)], "bounds": [[0.0, 1.0]] * d}
        return saltelli.sample(problem, n, calc_second_order=False, scramble=True, seed=seed)
    if sampling == "random":
        return np.random.default_rng(seed).random((n, d))
    if sampling == "lhs":
        return qmc.LatinHypercube(d=d, rng=seed).random(n)
    return qmc.Sobol(d=d, scramble=True, rng=seed).random(n)


def sample_values(params: list, n: int, seed: int, sampling: str, sensitivity: bool) -> np.ndarray:
    """(rows, D) values of the distributions of ``params`` (one code path for every
    study and for the checks of the statistics, e.g. the Ishigami function)."""
    u = unit_samples(n, len(params), seed, sampling, sensitivity)
    return np.column_stack([p.ppf(u[:, j]) for j, p in enumerate(params)])


def design(cfg, params=None) -> Design:
    params = parameters(cfg) if params is None else params
    s = cfg.study
    if kind(cfg) == "grid":
        shape = tuple(len(p.values) for p in params)
        mesh = np.meshgrid(*[np.asarray(p.values) for p in params], indexing="ij")
        values = np.column_stack([m.ravel() for m in mesh])
        return Design("grid", params, tuple(p.name for p in params), shape, values)
    n, seed, sens = int(s.samples), int(s.seed), bool(s.sensitivity)
    values = sample_values(params, n, seed, str(s.sampling), sens)
    return Design("montecarlo", params, ("sample",), (values.shape[0],), values, base_n=n if sens else 0,
                  sampling="saltelli" if sens else str(s.sampling))


def resolved(cfg) -> dict:
    """What the study's key is made of beyond its own keys: the resolved
    definitions (absolute numbers, whatever their base values)."""
    if kind(cfg) not in KINDS:
        return {}
    try:
        return {"resolved": {p.key: p.record() for p in parameters(cfg)}}
    except ValueError:
        return {"resolved": "invalid"}


# ---------------------------------------------------------------------------
# one point (runs in the dask workers)
# ---------------------------------------------------------------------------
def margins(cfg) -> tuple[float, float]:
    """The margins of a recommended cut, the robust stage's: (relative chip-width
    growth, relative speed drift) (``robust.width_margin``, ``robust.speed_margin``)."""
    return float(cfg.robust.width_margin), float(cfg.robust.speed_margin)


def removal_rate(chip_width_mm, feed_mm: float, cutting_speed_m_s) -> np.ndarray:
    """Material removal rate b h v_c in cm^3/min (b, h in mm, v_c in m/s)."""
    from .model import mm, to_cm3_per_min
    from .physics.robust import removal_rate as rate

    return to_cm3_per_min(rate(mm(chip_width_mm), float(mm(feed_mm)), cutting_speed_m_s))


def best_cut(ok, chip_width, spindle_speed, feed_mm: float, cutting_speed_m_s, margin: tuple[float, float]):
    """(chip width mm, speed rpm, removal rate cm^3/min) of the most productive cut
    that keeps the ``margin`` (``margins``) in ``ok``
    (``physics.robust.safe_with_margins``); NaNs when there is none."""
    from .physics.robust import safe_with_margins

    keep = safe_with_margins(ok, chip_width, spindle_speed, *margin)
    if not keep.any():
        return math.nan, math.nan, math.nan
    q = np.where(keep, removal_rate(np.asarray(chip_width)[:, None], feed_mm, np.asarray(cutting_speed_m_s)[None, :]),
                 -np.inf)
    i, j = np.unravel_index(int(np.argmax(q)), q.shape)
    return float(chip_width[i]), float(spindle_speed[j]), float(q[i, j])


def linear_promise(linear_b_lim, spindle_speed, n: float, margin: tuple[float, float]) -> float:
    """The chip width (mm) the linear lobes promise at speed ``n`` with the same
    margins: their smallest b_lim over n +- the speed margin, divided by 1 + the
    width margin (a formula, so not limited to the map's grid; inf where no lobe
    reaches)."""
    grow, drift = margin
    speeds = np.asarray(spindle_speed, dtype=float)
    window = np.abs(speeds - n) <= drift * n + 1e-9 * n
    return float(np.min(np.asarray(linear_b_lim)[window])) / (1 + grow)


def evaluate(cfg, chip_width, spindle_speed) -> dict:
    """The SLOP map of one configuration and what a study keeps of it.

    The map at exactly the cut loads of ``chip_width`` (mm), without a cache
    (``surface.exact_slop``), then the most productive cut with margins and
    the linear baseline's promise there."""
    from .model import build, cutting_speed, feed, frequencies
    from .surface import exact_slop

    chip = np.asarray(chip_width, dtype=float)
    speeds = np.asarray(spindle_speed, dtype=float)
    m = exact_slop(build(cfg), chip, feed(cfg), frequencies(cfg), speeds, float(cfg.slop.baseline_load))
    stable, b_crit, linear = m["stable"], m["b_crit"], m["linear_b_lim"]
    vc = cutting_speed(cfg, speeds)
    h_mm = float(cfg.feed)
    b_best, n_best, q_best = best_cut(stable, chip, speeds, h_mm, vc, margins(cfg))
    lin_b = lin_q = math.nan
    if math.isfinite(n_best):
        j = int(np.argmin(np.abs(speeds - n_best)))
        lin_b = float(linear[j])
        lin_q = float(removal_rate(linear_promise(linear, speeds, n_best, margins(cfg)), h_mm, vc[j]))
    return {"stable": stable, "b_crit": b_crit, "linear_b_lim": linear, "stable_share": float(stable.mean()),
            "best_chip_width": b_best, "best_spindle_speed": n_best, "best_removal_rate": q_best,
            "linear_b_lim_at_best": lin_b, "linear_removal_rate": lin_q}


#: per-point variables: name -> (dtype, units, long_name, trailing dims)
POINT_VARIABLES = {
    "stable": ("bool", "1", "SLOP verdict of the point's configuration: stable on every static branch",
               ("chip_width", "spindle_speed")),
    "b_crit": ("f8", "mm", "smallest SLOP-unstable chip width (NaN: none in range)", ("spindle_speed",)),
    "linear_b_lim": ("f8", "mm", "linear lobes at the baseline load slop.baseline_load", ("spindle_speed",)),
    "stable_share": ("f8", "1", "share of the (chip_width, spindle_speed) grid that is SLOP-stable", ()),
    "best_chip_width": ("f8", "mm", "chip width of the most productive stable cut with margins (chip width "
                                    "+ robust.width_margin, speed +- robust.speed_margin)", ()),
    "best_spindle_speed": ("f8", "rpm", "spindle speed of the most productive stable cut with margins", ()),
    "best_removal_rate": ("f8", "cm3/min", "removal rate b h v_c of the most productive stable cut with "
                                           "margins (v_c = pi D n, D = cutting.workpiece_diameter)", ()),
    "linear_b_lim_at_best": ("f8", "mm", "linear baseline's b_lim at the best cut's speed", ()),
    "linear_removal_rate": ("f8", "cm3/min", "removal rate the linear baseline promises at the best cut's "
                                             "speed: its smallest b_lim over speed +- robust.speed_margin, / (1 + "
                                             "robust.width_margin) (inf: unbounded)",
                            ()),
}
#: per point: the point is computed (written last; a study's template has it false throughout)
POINT_DONE = ("bool", "1", "the point is computed and its values are written (elsewhere: fill values NaN, False)", ())


_G, _S, _P, _Q = ("chip_width", "spindle_speed"), ("spindle_speed",), ("parameter",), ("quantile",)
_ROBUST = "of the robust stage's map (zone 0, robustly stable) with margins, where robust_map"
_GRID = "a grid study"
_MC, _MC_DONE = "a montecarlo study", "a finished montecarlo study"
_AT_CUT, _SOBOL = "a finished montecarlo study with a cut to report", "a finished montecarlo study with study.sensitivity"
_WHAT = ("of b_crit at each speed (NaN b_crit: one step above the grid; NaN index: b_crit does not vary in the rows "
         "A and B)")
#: what a study's kind adds to the per-point variables: (dims, units, long_name, when[, lead]); a grid study's
#: after all of its point dims (lead "points": ``robust_cuts``), a montecarlo study's on their own dims
#: (``template``: the base configuration's map; ``statistics``: once every point is done). A long_name's
#: ``{fields}`` are filled in by its writer.
KIND_VARIABLES = {
    "robust_map": ((), "1", "the store holds the robust stage's map of this point's configuration (complete, same "
                   "inputs)", _GRID, "points"),
    "robust_best_chip_width": ((), "mm", f"chip width of the most productive cut {_ROBUST}", _GRID, "points"),
    "robust_best_spindle_speed": ((), "rpm", f"spindle speed of the most productive cut {_ROBUST}", _GRID, "points"),
    "robust_best_removal_rate": ((), "cm3/min", f"removal rate b h v_c of the most productive cut {_ROBUST}", _GRID,
                                 "points"),
    "deterministic_stable": (_G, "1", "SLOP map of the base configuration", _MC),
    "deterministic_b_crit": (_S, "mm", "b_crit of the base configuration", _MC),
    **{f"deterministic_{name}": ((), POINT_VARIABLES[name][1], f"{POINT_VARIABLES[name][2]}, base configuration",
                                 _MC) for name in ("best_chip_width", "best_spindle_speed", "best_removal_rate")},
    "probability_stable": (_G, "1", "probability that the cut is SLOP-stable ({samples} samples)", _MC_DONE),
    "probability_stable_low": (_G, "1", "lower end of the 95 % {method} interval of probability_stable", _MC_DONE),
    "probability_stable_high": (_G, "1", "upper end of the 95 % {method} interval of probability_stable", _MC_DONE),
    "b_crit_quantile": (_Q + _S, "mm", "quantiles of b_crit over the samples (NaN: the quantile lies above the grid)",
                        _MC_DONE),
    "recommended_chip_width": ((), "mm", "chip width of the most productive cut stable with probability >= "
                               "{confidence:g} (the lower end of its 95 % interval, probability_stable_low), with "
                               "margins (NaN: none; fewer than {need} samples can show none)", _MC_DONE),
    "recommended_spindle_speed": ((), "rpm", "spindle speed of the recommended cut", _MC_DONE),
    "recommended_removal_rate": ((), "cm3/min", "removal rate b h v_c of the recommended cut", _MC_DONE),
    "cut_chip_width": ((), "mm", "the cut whose probability is reported (study.cut_chip_width or the base "
                       "configuration's best cut)", _AT_CUT),
    "cut_spindle_speed": ((), "rpm", "speed of the cut whose probability is reported", _AT_CUT),
    "probability_at_cut": ((), "1", "probability that that cut is SLOP-stable", _AT_CUT),
    "S1_b_crit": (_P + _S, "1", f"first-order Sobol index {_WHAT}", _SOBOL),
    "S1_b_crit_conf": (_P + _S, "1", "half width of the 95 % bootstrap interval of S1_b_crit", _SOBOL),
    "ST_b_crit": (_P + _S, "1", f"total Sobol index {_WHAT}", _SOBOL),
    "ST_b_crit_conf": (_P + _S, "1", "half width of the 95 % bootstrap interval of ST_b_crit", _SOBOL),
    "S1_b_crit_mean": (_P, "1", "S1_b_crit averaged over the speeds, weighted by the variance of b_crit there",
                       _SOBOL),
    "S1_b_crit_mean_conf": (_P, "1", "half width of the 95 % bootstrap interval of S1_b_crit_mean (the speeds "
                            "resampled together)", _SOBOL),
    "ST_b_crit_mean": (_P, "1", "ST_b_crit averaged over the speeds, weighted by the variance of b_crit there",
                       _SOBOL),
    "ST_b_crit_mean_conf": (_P, "1", "half width of the 95 % bootstrap interval of ST_b_crit_mean (the speeds "
                            "resampled together)", _SOBOL),
    "S1_stable_share": (_P, "1", "first-order Sobol index of the stable share", _SOBOL),
    "S1_stable_share_conf": (_P, "1", "half width of the 95 % bootstrap interval of S1_stable_share", _SOBOL),
    "ST_stable_share": (_P, "1", "total Sobol index of the stable share", _SOBOL),
    "ST_stable_share_conf": (_P, "1", "half width of the 95 % bootstrap interval of ST_stable_share", _SOBOL),
}


def table() -> dict:
    """The table of a study store's variables its stage declares and the
    contract checks (``declared.Var`` by name, the dims after the point dims):
    ``POINT_VARIABLES`` and ``done``, what ``template`` writes, and what a
    grid or a montecarlo study adds (``KIND_VARIABLES``, each with the
    ``when`` of its kind). The writers build these variables from it
    (``kind_vars``)."""
    from .declared import Var, of_dtypes

    per_point = of_dtypes({**POINT_VARIABLES, "done": POINT_DONE})
    return {**{name: var._replace(lead="points") for name, var in per_point.items()},
            **{name: Var(*entry) for name, entry in KIND_VARIABLES.items()}}


def kind_vars(values: dict, *, lead: tuple = (), attrs: dict | None = None, **fields) -> dict:
    """The variables ``values`` (by name) that a study's kind adds, with their
    declared dims (after ``lead``), units and long_name (``KIND_VARIABLES``,
    its ``{fields}`` filled in): ``declared.data_vars`` of that table."""
    from .declared import Var, data_vars

    return data_vars({name: Var(*entry) for name, entry in KIND_VARIABLES.items()}, values, lead=lead,
                     attrs=attrs, **fields)


def _test_sleep():
    delay = os.environ.get(TEST_SLEEP_ENV)
    if delay:
        time.sleep(float(delay))


def evaluate_batch(problem: dict, values) -> dict:
    """The task of a worker: ``evaluate`` every point of ``values`` (k, D); the
    variables stacked along a leading axis of k."""
    from omegaconf import OmegaConf

    _test_sleep()
    cfg = OmegaConf.create(problem["base"])
    out = {name: [] for name in POINT_VARIABLES}
    for row in np.atleast_2d(values):
        for key, v in zip(problem["keys"], row):
            OmegaConf.update(cfg, key, float(v), merge=False)
        res = evaluate(cfg, problem["chip_width"], problem["spindle_speed"])
        for name in POINT_VARIABLES:
            out[name].append(res[name])
    return {name: np.asarray(v, dtype=POINT_VARIABLES[name][0]) for name, v in out.items()}


def dask_setup(worker):  # noqa: ARG001 - called by distributed in each worker that preloads this module
    """Workers ignore Ctrl-C: the client stops the study and closes them."""
    import signal

    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:
        pass


def problem(cfg, des: Design) -> dict:
    """What every task of a study shares: the base configuration (plain), the keys, the grids."""
    from omegaconf import OmegaConf

    from .config import grid_values

    return {"base": OmegaConf.to_container(cfg, resolve=True, enum_to_str=True), "keys": des.keys,
            "chip_width": grid_values(cfg.grid.chip_width), "spindle_speed": grid_values(cfg.grid.spindle_speed)}


# ---------------------------------------------------------------------------
# statistics
# ---------------------------------------------------------------------------
def interval(k, n, method: str = "wilson", level: float = 0.95):
    """(low, high) of a binomial proportion k / n: Wilson's score interval or
    Clopper-Pearson's exact one."""
    from scipy import stats

    k = np.asarray(k, dtype=float)
    n = float(n)
    alpha = 1.0 - level
    if method == "clopper-pearson":
        lo = np.where(k > 0, stats.beta.ppf(alpha / 2, k, n - k + 1), 0.0)
        hi = np.where(k < n, stats.beta.ppf(1 - alpha / 2, k + 1, n - k), 1.0)
        return lo, hi
    z = stats.norm.ppf(1 - alpha / 2)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)


def b_crit_quantiles(b_crit, qs=QUANTILES) -> np.ndarray:
    """Quantiles (len(qs), speeds) of b_crit over the samples (sample values:
    ``inverted_cdf``); NaN b_crit (no unstable chip width in range) counts as
    above the grid, and a quantile there is NaN."""
    b = np.where(np.isnan(b_crit), np.inf, np.asarray(b_crit, dtype=float))
    q = np.quantile(b, list(qs), axis=0, method="inverted_cdf")
    return np.where(np.isinf(q), np.nan, q)


def censored(b_crit, chip_width) -> np.ndarray:
    """b_crit with NaN (none unstable in range) as one grid step above the top (mm):
    the output of the sensitivity analysis."""
    chip = np.asarray(chip_width, dtype=float)
    top = chip[-1] + (chip[-1] - chip[-2] if chip.size > 1 else 0.0)
    return np.where(np.isnan(b_crit), top, b_crit)


#: bootstrap resamples of the Sobol indices' intervals (SALib's default)
SOBOL_RESAMPLES = 100


def sobol_indices(Y, d: int, seed: int = 1, resamples: bool = False):
    """First-order and total Sobol indices (SALib, Saltelli's design without second
    order) of every column of ``Y`` (rows, m) or of ``Y`` (rows,): (S1, S1_conf, ST,
    ST_conf), each (d, m) or (d,); NaN for a column that does not vary in the rows A
    and B (no variance to share). The bootstrap of the confidence intervals is
    seeded (``seed`` >= 1), so every column is resampled with the same rows;
    ``resamples``: also the
    bootstrap's estimates of S1 and ST, each (SOBOL_RESAMPLES, d, m) or
    (SOBOL_RESAMPLES, d), from which an interval of any combination of the columns
    follows (``weighted_index``)."""
    import warnings

    from SALib.analyze import sobol as analyze

    Y = np.asarray(Y, dtype=float)
    one = Y.ndim == 1
    Y2 = Y[:, None] if one else Y
    out = np.full((4, d, Y2.shape[1]), np.nan)
    boot = np.full((2, SOBOL_RESAMPLES, d, Y2.shape[1]), np.nan)
    problem = {"num_vars": d, "names": [f"x{i}" for i in range(d)], "bounds": [[0.0, 1.0]] * d}
    # the variance the indices share is that of the rows A and B (SALib's estimators): where only
    # the mixed rows AB_i vary there is none, and SALib would give 0 +- 0 (with a warning), not NaN
    step = d + 2
    ab = np.flatnonzero((np.arange(Y2.shape[0]) % step == 0) | (np.arange(Y2.shape[0]) % step == d + 1))
    for c in range(Y2.shape[1]):
        y = Y2[:, c]
        if not np.all(np.isfinite(y)) or np.ptp(y[ab]) <= 1e-12 * max(1.0, float(np.abs(y).max())):
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            s = analyze.analyze(problem, y, calc_second_order=False, num_resamples=SOBOL_RESAMPLES,
                                conf_level=0.95, seed=max(int(seed), 1), keep_resamples=resamples)
        out[:, :, c] = [s["S1"], s["S1_conf"], s["ST"], s["ST_conf"]]
        if resamples:
            boot[:, :, :, c] = [s["S1_conf_all"], s["ST_conf_all"]]
    res = tuple(o[:, 0] if one else o for o in out)
    return res + tuple(b[..., 0] if one else b for b in boot) if resamples else res


def weighted_index(index, boot, weights):
    """The mean of Sobol indices (d, m) over the columns, weighted by ``weights``
    (m,; 0: left out), and the half width of its 95 % bootstrap interval from the
    bootstrap's estimates ``boot`` (R, d, m), every column resampled with the same
    rows (``sobol_indices``), the weights held at their values: (mean (d,),
    half width (d,)); NaN without weight."""
    from scipy import stats

    w = np.asarray(weights, dtype=float)
    total = w.sum()
    d = np.asarray(index).shape[0]
    if not total > 0:
        return np.full(d, np.nan), np.full(d, np.nan)

    def mean(x):
        return np.nansum(np.where(w > 0, x, 0.0) * w, axis=-1) / total

    draws = mean(np.asarray(boot))  # (R, d)
    return mean(np.asarray(index)), stats.norm.ppf(0.975) * np.std(draws, axis=0, ddof=1)


def recommend(probability_low, chip_width, spindle_speed, feed_mm: float, cutting_speed_m_s, confidence: float,
              margin: tuple[float, float]):
    """The most productive cut SLOP-stable with probability >= ``confidence`` as
    far as the samples show it: the lower end of its interval
    (``probability_low``, ``interval``) >= ``confidence``, with the ``margin``:
    (chip width mm, speed rpm, removal rate cm^3/min). The point estimate is
    not enough: one stable sample gives P = 1 with an interval down to 0.21."""
    return best_cut(np.asarray(probability_low) >= confidence - 1e-12, np.asarray(chip_width),
                    np.asarray(spindle_speed), feed_mm, cutting_speed_m_s, margin)


def min_samples(confidence: float, method: str = "wilson", level: float = 0.95) -> int:
    """The fewest independent samples whose interval (``interval``) can reach
    ``confidence`` at all: its lower end when every sample is stable. Fewer
    samples can recommend no cut (``recommend``)."""
    from scipy import stats

    if method == "clopper-pearson":  # (alpha / 2)^(1/n) >= c
        n = math.log((1 - level) / 2) / math.log(confidence)
    else:  # n / (n + z^2) >= c
        z = stats.norm.ppf(1 - (1 - level) / 2)
        n = confidence * z * z / (1 - confidence)
    n = max(int(math.floor(n)) - 1, 1)
    while float(interval(n, n, method, level)[0]) < confidence - 1e-12:
        n += 1
    return n


def min_study_samples(need: int, sampling: str, sensitivity: bool) -> int:
    """The smallest ``study.samples`` that gives ``need`` independent samples
    (``min_samples``) and that the study accepts: Saltelli's base N, a power of 2
    whose rows A and B are 2 N draws; a Sobol' sequence's count, a power of 2;
    else ``need`` itself."""
    if sensitivity:
        return 1 << (-(-need // 2) - 1).bit_length()
    if sampling == "sobol":
        return 1 << (need - 1).bit_length()
    return need


def statistics(ds, des: Design, cfg, base: dict) -> tuple:
    """The statistics of a finished montecarlo study: (dataset of the new
    variables, headline numbers). ``ds``: the study's dataset (points loaded)."""
    import xarray as xr

    from .model import cutting_speed
    from .store import variable

    s = cfg.study
    chip, speeds = ds.chip_width.values, ds.spindle_speed.values
    rows = des.independent_rows()
    stable = np.asarray(ds.stable.values, dtype=bool)[rows]
    n = rows.size
    k = stable.sum(axis=0)
    p = k / n
    lo, hi = interval(k, n, str(s.interval))
    q = b_crit_quantiles(ds.b_crit.values[rows])
    vc = cutting_speed(cfg, speeds)
    h = float(cfg.feed)
    rb, rn, rq = recommend(lo, chip, speeds, h, vc, float(s.confidence), margins(cfg))
    need = min_samples(float(s.confidence), str(s.interval))
    cut = _cut(cfg) or (base["best_chip_width"], base["best_spindle_speed"])
    method = "Wilson score" if s.interval == "wilson" else "Clopper-Pearson"
    values = {"probability_stable": p, "probability_stable_low": lo, "probability_stable_high": hi,
              "b_crit_quantile": q, "recommended_chip_width": rb, "recommended_spindle_speed": rn,
              "recommended_removal_rate": rq}
    coords = {"quantile": variable(("quantile",), np.asarray(QUANTILES), "1", "quantile of the samples")}
    heads = {"samples": int(n), "study_samples": int(s.samples), "recommended_chip_width_mm": rb,
             "recommended_spindle_speed_rpm": rn,
             "recommended_removal_rate_cm3_min": rq, "confidence": float(s.confidence), "interval": str(s.interval),
             "min_samples_for_confidence": need,
             "min_study_samples_for_confidence": min_study_samples(need, str(s.sampling), bool(des.base_n))}
    if all(math.isfinite(v) for v in cut):
        i = int(np.argmin(np.abs(chip - cut[0])))
        j = int(np.argmin(np.abs(speeds - cut[1])))
        pc, (lc, hc) = float(p[i, j]), (float(lo[i, j]), float(hi[i, j]))
        values.update({"cut_chip_width": chip[i], "cut_spindle_speed": speeds[j], "probability_at_cut": pc})
        heads.update({"cut_chip_width_mm": float(chip[i]), "cut_spindle_speed_rpm": float(speeds[j]),
                      "probability_at_cut": pc, "probability_at_cut_low": lc, "probability_at_cut_high": hc})
    if des.base_n:
        d = len(des.params)
        yb = censored(ds.b_crit.values, chip)
        ys = np.asarray(ds.stable_share.values, dtype=float)
        seed = int(s.seed) + 1
        s1, s1c, st, stc, s1_boot, st_boot = sobol_indices(yb, d, seed, resamples=True)
        a1, a1c, at, atc = sobol_indices(ys, d, seed)
        var = np.var(yb[rows], axis=0)
        w = np.where(np.isfinite(st).all(axis=0), var, 0.0)
        s1m, s1mc = weighted_index(s1, s1_boot, w)
        stm, stmc = weighted_index(st, st_boot, w)

        P = ("parameter",)
        values.update({"S1_b_crit": s1, "S1_b_crit_conf": s1c, "ST_b_crit": st, "ST_b_crit_conf": stc,
                       "S1_b_crit_mean": s1m, "S1_b_crit_mean_conf": s1mc, "ST_b_crit_mean": stm,
                       "ST_b_crit_mean_conf": stmc, "S1_stable_share": a1, "S1_stable_share_conf": a1c,
                       "ST_stable_share": at, "ST_stable_share_conf": atc})
        keys = des.keys
        coords["parameter"] = variable(P, np.arange(d), "1", "uncertain parameter: " + "; ".join(
            f"{i} {key}" for i, key in enumerate(keys)), flag_values=np.arange(d), flag_meanings=" ".join(keys))
        order = np.argsort(-np.nan_to_num(at, nan=-1))
        heads["sobol_ranking_stable_share"] = [keys[i] for i in order]
        heads["ST_stable_share"] = {keys[i]: float(at[i]) for i in range(d)}
        heads["ST_stable_share_conf"] = {keys[i]: float(atc[i]) for i in range(d)}
        heads["ST_b_crit_mean"] = {keys[i]: float(v) for i, v in enumerate(stm)}
        heads["ST_b_crit_mean_conf"] = {keys[i]: float(v) for i, v in enumerate(stmc)}
    data = kind_vars(values, attrs={"probability_stable": {"samples": int(n)}}, samples=int(n), method=method,
                     confidence=float(s.confidence), need=need)
    return xr.Dataset(data, coords=coords), heads


def robust_zone_map(root: Path, cfg, notes: list | None = None, experiments: dict | None = None):
    """The robust stage's map of configuration ``cfg`` at its feed, if the store
    holds it complete and made from exactly ``cfg``'s robust inputs: (zone (W, S),
    chip width mm (W,), spindle speed rpm (S,)); else None. Read under the
    store's lock; a damaged one is not used, and ``notes`` gets a line saying
    how to repair it. ``experiments``: the catalogue's, when the caller has read
    it already. Nothing is created."""
    from . import store
    from .context import Context
    from .experiment_store import Catalog, experiment_id, identity_params
    from .model import build

    eid = experiment_id(identity_params(cfg))
    entry = (Catalog(root).read()["experiments"] if experiments is None else experiments).get(eid)
    if entry is None:
        return None
    ctx = Context(cfg=cfg, model=build(cfg), root=Path(root), experiment_dir=Path(root) / entry["dir"],
                  experiment_id=eid)
    path = ctx.output("robust")
    if not path.is_dir():
        return None
    with store.lock(path):
        attrs = store.root_attrs(path)
        if attrs.get("complete") is not True or attrs.get("input_key") != ctx.key("robust"):
            return None
        try:
            man = store.verify(path)
            with store.open_zarr(path, man, chunks=None) as ds:  # a chunk gone since the check: DamagedStore
                return ds.zone.values, ds.chip_width.values, ds.spindle_speed.values
        except store.DamagedStore as exc:
            if notes is not None:
                notes.append(f"{exc}: not used; `python -m pipeline stage=robust` with this point's values "
                             "recomputes it")
            return None


def robust_cuts(root: Path, cfg, des: Design, notes: list | None = None) -> "xr.Dataset":
    """Per point of a grid study, the most productive cut of the robust stage's
    map with its margins, where the store holds that map for the point's
    configuration (``robust_zone_map``; ``robust_map`` false and NaNs elsewhere,
    where the point's cut stays the SLOP map's, ``best_*``). Cheap (no
    simulation): made again on every run of the study, so that a robust map
    made, recomputed or removed since is taken into account."""
    import xarray as xr

    from .experiment_store import Catalog
    from .model import cutting_speed

    experiments = Catalog(root).read()["experiments"]  # once for every point
    found = np.zeros(des.n_points, dtype=bool)
    best = np.full((3, des.n_points), np.nan)
    for k, row in enumerate(des.values):
        pcfg = _with(cfg, dict(zip(des.keys, row)))
        zmap = robust_zone_map(root, pcfg, notes, experiments)
        if zmap is None:
            continue
        zone, chip, speeds = zmap
        found[k] = True
        best[:, k] = best_cut(zone == 0, chip, speeds, float(pcfg.feed), cutting_speed(pcfg, speeds), margins(pcfg))
    shape, dims = des.shape, des.dims
    return xr.Dataset(kind_vars({"robust_map": found.reshape(shape), "robust_best_chip_width": best[0].reshape(shape),
                                 "robust_best_spindle_speed": best[1].reshape(shape),
                                 "robust_best_removal_rate": best[2].reshape(shape)}, lead=tuple(dims)))


def _same_robust(ds, extra) -> bool:
    """The stored robust cuts equal ``extra`` (NaN equal to NaN)."""
    return all(name in ds and np.array_equal(np.asarray(ds[name].values), np.asarray(extra[name].values),
                                             equal_nan=extra[name].dtype.kind == "f")
               for name in extra.data_vars)


def grid_headline(ds, des: Design) -> dict:
    share = np.asarray(ds.stable_share.values, dtype=float)
    i = np.unravel_index(int(np.nanargmax(share)), share.shape)
    best = {p.name: float(p.values[i[j]]) for j, p in enumerate(des.params)}
    # a tie (e.g. slop.baseline_load moves only the linear lobes: every SLOP map is the same) names
    # the first point of the tie; how many share it is said, so that it is not read as the best
    out = {"points": des.n_points, "best_design": best, "best_stable_share": float(share[i]),
           "best_stable_share_points": int(np.sum(share == share[i]))}
    # the SLOP maps' cuts rank every point alike; the robust maps' cuts (another grid, another check)
    # rank only the points that have one, named apart
    for prefix, name in (("", "best_removal_rate"), ("robust_", "robust_best_removal_rate")):
        if name not in ds:
            continue
        q = np.asarray(ds[name].values, dtype=float)
        if not np.isfinite(q).any():
            continue
        iq = np.unravel_index(int(np.nanargmax(np.nan_to_num(q, nan=-1))), q.shape)
        out[f"most_productive_{prefix}design"] = {p.name: float(p.values[iq[j]]) for j, p in enumerate(des.params)}
        out[f"best_{prefix}removal_rate_cm3_min"] = float(q[iq])
        out[f"best_{prefix}removal_rate_points"] = int(np.sum(q == q[iq]))
    if "robust_map" in ds:
        out["robust_points"] = int(np.asarray(ds.robust_map.values).sum())
    return out


# ---------------------------------------------------------------------------
# the store: a template, then regions of points with done flags
# ---------------------------------------------------------------------------
#
# A study's store is written by regions (pipeline/regions.py), like the time-domain sweep: a
# region is ``batch`` rows of the first point dim (all of the other point dims) and exactly one
# zarr chunk of every per-point variable and of ``done``; it is one dask task. The template
# (coordinates, the samples, fill values, ``done`` all false) is written whole, with a manifest of
# its files; each ``done`` chunk is recorded with its two legal contents (all false, all true), so
# the manifest checks it whichever it is. When every region is done the statistics are added, the
# metadata consolidated, and a manifest of every file written (``whole``): from then on the store
# is checked like any whole store.
def store_path(ctx) -> Path:
    return ctx.experiment_dir / "studies" / f"{ctx.cfg.study.name}.zarr"


def figures_dir(ctx) -> Path:
    return ctx.experiment_dir / "studies" / f"{ctx.cfg.study.name}-figures"


def template(des: Design, chip_width, spindle_speed, feed: float | None, base: dict | None = None):
    """The store's dataset before any point: coordinates (the keys' values, with
    units), every per-point variable at its fill value, ``done`` false; a
    montecarlo study also has the base configuration's map (``deterministic_*``)."""
    import xarray as xr

    from .declared import coord
    from .store import variable

    pdims, pshape = des.dims, des.shape
    coords = {"chip_width": coord("chip_width", chip_width), "spindle_speed": coord("spindle_speed", spindle_speed)}
    if des.kind == "grid":
        for p in des.params:
            coords[p.name] = variable((p.name,), np.asarray(p.values), p.units, f"configuration key {p.key}")
    else:
        coords["sample"] = variable(("sample",), np.arange(des.n_points), "1", "sample number"
                                    + (" (Saltelli's design: rows A, AB_1..AB_D, B of each base sample)"
                                       if des.base_n else ""))
        for j, p in enumerate(des.params):
            coords[p.name] = variable(("sample",), des.values[:, j], p.units, f"configuration key {p.key} ({p.text()})")
    if feed is not None:
        from .context import FEED

        coords["feed"] = variable((), feed, *FEED)
    sizes = {"chip_width": len(chip_width), "spindle_speed": len(spindle_speed)}
    data = {}
    for name, (dtype, units, long_name, trail) in POINT_VARIABLES.items():
        shape = pshape + tuple(sizes[d] for d in trail)
        fill = np.nan if dtype == "f8" else False
        data[name] = variable(pdims + trail, np.full(shape, fill, dtype=dtype), units, long_name)
    data["done"] = variable(pdims, np.zeros(pshape, dtype=bool), *POINT_DONE[1:3])
    if base is not None and des.kind == "montecarlo":
        data.update(kind_vars({f"deterministic_{name}": base[name] for name in (
            "stable", "b_crit", "best_chip_width", "best_spindle_speed", "best_removal_rate")}))
    return xr.Dataset(data, coords=coords)


def write_template(ds, path: Path, batch: int) -> None:
    """Write the template atomically (``regions.write_template``): every
    per-point variable and ``done`` in chunks of ``batch`` points of the first
    point dim, a manifest of its files with the ``done`` chunks' two legal
    contents."""
    import zarr

    from .store import manifest_entries

    def entries(tmp, files):
        out = manifest_entries(tmp, [p for p in files if not p.relative_to(tmp).as_posix().startswith("done/c/")])
        done = zarr.open_group(str(tmp), mode="r+", zarr_format=3)["done"].with_config({"write_empty_chunks": True})
        for value in (True, False):  # the done chunks: all true, then all false (as they stay)
            done[...] = np.full(tuple(done.shape), value)
            for p in (tmp / "done" / "c").rglob("*"):
                if p.is_file():
                    rel = p.relative_to(tmp).as_posix()
                    out.setdefault(rel, []).append(manifest_entries(tmp, [p])[rel])
        return out

    chunks = {name: tuple(batch if i == 0 else n for i, n in enumerate(ds[name].shape))
              for name in (*POINT_VARIABLES, "done")}
    regions.write_template(ds, Path(path), chunks, entries=entries, study_regions=True,
                           point_dims=list(ds.done.dims))


def point_regions(shape: tuple, batch: int) -> list[tuple[slice, ...]]:
    """The regions of a study of points ``shape``: ``batch`` rows of the first
    point dim, all of the others."""
    return regions.regions(shape, (batch, *shape[1:]))


def state(path: Path, *, repair: bool = True, data: bool = True) -> regions.RegionState:
    """The state of a study store (``regions.state`` of its per-point variables)."""
    return regions.state(path, POINT_VARIABLES, repair=repair, data=data)


def finish(path: Path, stats, **attrs) -> None:
    """Add the statistics (``stats``: a dataset of new variables, or None), set
    attributes, consolidate the metadata (``regions.consolidate``) and write a
    manifest of every file."""
    from .store import checksummed_encoding, fresh_dir, write_manifest

    path = Path(path)
    if stats is not None and (stats.data_vars or stats.coords):
        tmp = fresh_dir(path, "tmp")
        try:
            stats.to_zarr(tmp, mode="w", zarr_format=3, consolidated=False, encoding=checksummed_encoding(stats))
            for name in (*stats.data_vars, *stats.coords):
                if (tmp / name).is_dir() and name not in ("chip_width", "spindle_speed"):
                    shutil.rmtree(path / name, ignore_errors=True)
                    shutil.copytree(tmp / name, path / name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    regions.consolidate(path, **attrs)
    from .store import _files, flush_files

    flush_files(_files(path))  # the chunks written unflushed (RegionWriter), on the disk before the manifest records them
    write_manifest(path, None, study_regions=True, whole=True)


# ---------------------------------------------------------------------------
# the run (the stage's body)
# ---------------------------------------------------------------------------
def per_point_seconds(cfg) -> float:
    """Estimated seconds of one core per point (the cost model of pipeline/cost.py)."""
    from .config import grid_values
    from .cost import LOBES_S_PER_SAMPLE, STATIC_S_PER_LOAD

    lob = cfg.lobes
    n_freq = math.floor((float(lob.f_max) - float(lob.f_min)) / float(lob.df) + 1e-9) + 1
    w = grid_values(cfg.grid.chip_width).size + 1
    s = grid_values(cfg.grid.spindle_speed).size
    return w * STATIC_S_PER_LOAD + w * n_freq * LOBES_S_PER_SAMPLE + w * s * 2e-7 + 3e-3


def _cost_check(cfg, kind_: str, n_points: int) -> None:
    """Refuse a study beyond limits.hours or limits.memory_gib (the limits of pipeline/cost.py)."""
    from .config import grid_values
    from .cost import GIB, _duration

    workers = max(int(cfg.cluster.n_workers), 1)
    seconds = n_points * per_point_seconds(cfg) / workers
    w, s = grid_values(cfg.grid.chip_width).size, grid_values(cfg.grid.spindle_speed).size
    n_freq = math.floor((float(cfg.lobes.f_max) - float(cfg.lobes.f_min)) / float(cfg.lobes.df) + 1e-9) + 1
    memory = max(min(w + 1, 256) * n_freq * 16 * 3, n_points * w * s * 10 + n_points * s * 8 * 4)
    what = (f"study.samples={int(cfg.study.samples)} ({n_points} configurations)" if kind_ == "montecarlo"
            else f"study.parameters ({n_points} grid points)")
    if memory > float(cfg.limits.memory_gib) * GIB:
        raise _err(f"{what}, grid.chip_width, grid.spindle_speed: the study would need about {memory / GIB:.3g} GiB "
                   f"({n_points} SLOP maps of {w} x {s} cuts); the limit is limits.memory_gib="
                   f"{float(cfg.limits.memory_gib):g} GiB (raise it if this machine has the memory)")
    if seconds > float(cfg.limits.hours) * 3600:
        raise _err(f"{what}, lobes.df, grid.*: the study would take about {_duration(seconds)} ({n_points} SLOP "
                   f"maps at about {per_point_seconds(cfg) * 1e3:.0f} ms each on {workers} workers); the limit is "
                   f"limits.hours={float(cfg.limits.hours):g} h (fewer samples, or raise the limit)")


def batch_size(cfg, des: Design) -> int:
    """Rows of the first point dim per region (task): up to TASK_S of work, and
    at least 4 tasks per worker where there are enough points."""
    inner = int(np.prod(des.shape[1:])) if len(des.shape) > 1 else 1
    per_row = per_point_seconds(cfg) * inner
    workers = max(int(cfg.cluster.n_workers), 1)
    by_time = max(1, int(TASK_S / per_row))
    by_spread = max(1, math.ceil(des.shape[0] / (4 * workers)))
    return int(min(by_time, by_spread, des.shape[0]))


def inputs(ctx) -> dict:
    """The stage's extra inputs: the resolved definitions (``resolved``)."""
    return resolved(ctx.cfg)


def run(ctx):
    """Compute (or resume, or only finish) the study of ``ctx.cfg`` and draw its
    figures; returns (summary, outputs, numbers)."""
    from . import store
    from .cluster import connect
    from .config import grid_values
    from .context import differences
    from .sweep import Background

    cfg = ctx.cfg
    path = store_path(ctx)
    key = ctx.key("study")
    des = design(cfg)
    chip, speeds = grid_values(cfg.grid.chip_width), grid_values(cfg.grid.spindle_speed)
    varies_feed = "feed" in des.keys
    label = f"study {cfg.study.name}: {des.n_points} points ({' x '.join(map(str, des.shape))})"
    found = []

    def read_state(batch_new):
        for line in store.recover(path):
            ctx.notes.append(f"{path.name}: {line} (left by a run that died)")
        if not path.exists():
            return None, batch_new, False
        st = state(path)
        if st.attrs.get("input_key") != key:
            try:
                stored = json.loads(st.attrs.get("input", "{}"))
            except ValueError:
                stored = {}
            diff = differences(stored, ctx.inputs("study")) or ["the store records no readable inputs"]
            raise _err(f"{path} was computed from another study definition or base configuration; refusing to mix "
                       f"results ({'; '.join(diff)}). Delete {path} to recompute it, or give the study another "
                       f"name (study.name=...)")
        if st.damaged:
            (rows, *_), names = st.damaged[0]
            found.append(f" ({len(st.damaged)} damaged region(s), e.g. {', '.join(names)} of points "
                         f"{rows.start}..{rows.stop - 1}: marked not done and recomputed)")
        return st.done, st.chunks[0], st.whole

    def pending_of(done, batch_):
        return [r for r in point_regions(des.shape, batch_) if done is None or not done[r].all()]

    stats = {"computed": 0, "workers": "no workers needed", "sweep_s": 0.0}
    batch = batch_size(cfg, des)
    pending, already, whole = None, 0, False
    if path.exists():  # finished, resumable or made from another definition: look before starting a cluster
        with contextlib.ExitStack() as held:  # refused while another run computes it, waited for once all is done
            regions.enter_lock(held, path, what=" (a study)")
            done, batch, whole = read_state(batch)
            pending = pending_of(done, batch)
            already = 0 if done is None else int(done.sum())
    base_box = {}
    if pending is None or pending:
        def warm():  # the base configuration's map: loads the kernels here, and the montecarlo template needs it
            base_box["base"] = evaluate(cfg, chip, speeds)

        def make_template():
            ds = template(des, chip, speeds, None if varies_feed else ctx.feed, base_box.get("base"))
            ds.attrs.update(_describe(cfg, des, batch))
            return ctx.stamp(ds, "study", per_feed=False)

        background = Background(warm=warm)
        with connect(cluster_cfg(cfg), preload=["pipeline.study"]) as client, contextlib.ExitStack() as held:
            regions.enter_lock(held, path, what=" (a study)")
            done, batch, whole = read_state(batch)
            pending = pending_of(done, batch)
            background.result()
            if done is None:
                write_template(make_template(), path, batch)
                ctx.record_started("study", path)  # `list` shows it incomplete if this run is killed
            already = 0 if done is None else int(done.sum())
            if pending:
                stats = run_regions(client, problem(cfg, des), des, pending, regions.RegionWriter(path, POINT_VARIABLES),
                                    label=label, already=already)
    with store.lock(path, what=" (a study)"):  # another run holds it now only to check or finish it: waited for
        # the regions were checked when this run read the store, or written by it since: the done flags suffice
        st = state(path, data=False)
        n_done = int(st.done.sum())
        complete = n_done == des.n_points
        ds = _open(path)
        if complete and not st.whole:
            if des.kind == "montecarlo":
                base = base_box.get("base") or {n: ds[f"deterministic_{n}"].values.item() for n in
                                                ("best_chip_width", "best_spindle_speed")}
                extra, headline = statistics(ds, des, cfg, base)
            else:
                extra = robust_cuts(ctx.root, cfg, des, ctx.notes)
                headline = grid_headline(ds.assign(extra.data_vars), des)
            finish(path, extra, complete=True, headline=json.dumps(headline))
            ds = ds.merge(extra) if extra is not None else ds
            ds.attrs.update(store.root_attrs(path))
        elif complete and des.kind == "grid":  # the robust maps of the points, as the store has them now
            extra = robust_cuts(ctx.root, cfg, des, ctx.notes)
            if not _same_robust(ds, extra):
                headline = grid_headline(ds.assign(extra.data_vars), des)
                finish(path, extra, complete=True, headline=json.dumps(headline))
                ctx.notes.append(f"{path.name}: the robust maps of its points changed since it was made: "
                                 "their cuts updated (robust_*)")
                ds = _open(path)
    headline = json.loads(ds.attrs.get("headline", "{}"))
    figures = []
    if complete:
        from .plotting.study import draw

        figures = draw(ds, ctx.key("study"), figures_dir(ctx), int(cfg.figures.dpi))
    n_regions = len(point_regions(des.shape, batch))
    summary = (f"{label}: {stats['computed']} computed, {already} already done, {len(pending or [])} of {n_regions} "
               f"regions run ({stats['workers']})" + (f"; {headline_text(des.kind, headline)}" if complete else
                                                      f"; {n_done} of {des.n_points} done") + "".join(found[:1]))
    numbers = {"points": des.n_points, "computed": stats["computed"], "already_done": already, "done": n_done,
               "regions": n_regions, "regions_run": len(pending or []), "complete": complete,
               "done_share": n_done / des.n_points, "batch": batch, "headline": headline,
               "sweep_s": stats.get("sweep_s", 0.0), "workers": stats["workers"]}
    return summary, [path, *figures], numbers


def cluster_cfg(cfg):
    """The configuration the study's cluster is started from: a local cluster of
    worker processes. A point is mostly Python (the static solver, the datasets)
    and holds the GIL, so threads of one process would share one core (the
    5-key Sobol study: 137 s on threads, 73 s on 2 processes). Also with
    ``cluster.address``, where it only makes the refusal of an address that
    does not answer name the local cluster the study would get instead."""
    from omegaconf import OmegaConf

    if OmegaConf.select(cfg, "cluster.processes", default=None) in (None, True):
        return cfg
    return _with_value(cfg, "cluster.processes", True)


def _with_value(cfg, key, value):
    import copy

    from omegaconf import OmegaConf

    c = copy.deepcopy(cfg)
    OmegaConf.update(c, key, value, merge=False)
    return c


def _open(path: Path):
    """The study's store, loaded, through ``store.open_zarr`` with its manifest: a chunk
    of a point marked done that is gone since the regions were checked (or damaged) is
    ``DamagedStore`` naming the store and the chunk; a plain ``xr.open_zarr`` read a gone
    one as the fill value (``stable`` False, ``b_crit`` NaN) into the statistics."""
    from . import store

    return store.open_zarr(path, store.read_manifest(path), consolidated=False, chunks=None).load()


def _describe(cfg, des: Design, batch: int) -> dict:
    out = {"study": str(cfg.study.name), "kind": des.kind, "keys": json.dumps(des.keys), "feed": float(cfg.feed),
           "feed_units": "mm/rev",
           "definition": json.dumps({p.key: p.text() for p in des.params}), "batch": int(batch), "complete": False,
           "margins": "chip width +{:.0%}, spindle speed +-{:.0%}".format(*margins(cfg))}
    if des.kind == "montecarlo":
        out.update({"samples": int(cfg.study.samples), "seed": int(cfg.study.seed), "sampling": des.sampling,
                    "confidence": float(cfg.study.confidence), "interval": str(cfg.study.interval)})
    return out


def headline_text(kind_: str, h: dict) -> str:
    if kind_ == "grid":
        def tie(n, what, among):  # a maximum several points share: the first is named, not a best design
            if n <= 1:
                return ""
            return (f" (a tie: {'all' if n == among else f'{n} of {among}'} points have the same {what}: the "
                    "first is named, none is the best)")

        best = ", ".join(f"{k}={v:g}" for k, v in h.get("best_design", {}).items())
        text = f"largest stable share {h.get('best_stable_share', float('nan')):.1%} at {best}"
        text += tie(h.get("best_stable_share_points", 1), "stable share", h.get("points"))
        if "most_productive_design" in h:
            prod = ", ".join(f"{k}={v:g}" for k, v in h["most_productive_design"].items())
            text += f", most productive cut {h['best_removal_rate_cm3_min']:.4g} cm3/min at {prod}"
            text += tie(h.get("best_removal_rate_points", 1), "removal rate", h.get("points"))
        if "most_productive_robust_design" in h:
            prod = ", ".join(f"{k}={v:g}" for k, v in h["most_productive_robust_design"].items())
            text += (f"; of the {h['robust_points']} point(s) with a robust map, the most productive robustly "
                     f"stable cut {h['best_robust_removal_rate_cm3_min']:.4g} cm3/min at {prod}")
            text += tie(h.get("best_robust_removal_rate_points", 1), "robustly stable removal rate",
                        h.get("robust_points"))
        return text
    conf = h.get("confidence", 0.95)
    if math.isfinite(h.get("recommended_chip_width_mm", float("nan"))):
        text = (f"recommended cut {h['recommended_chip_width_mm']:g} mm at {h['recommended_spindle_speed_rpm']:g} rpm "
                f"({h['recommended_removal_rate_cm3_min']:.4g} cm3/min; P(stable) >= {conf:g} at the lower end of "
                "its 95 % interval)")
    elif "min_samples_for_confidence" in h and h["samples"] < h["min_samples_for_confidence"]:
        # Saltelli's design: study.samples is the base N, whose rows A and B are the 2 N draws counted here
        rows = h.get("study_samples", h["samples"])
        drawn = (f"{h['samples']} independent samples (rows A and B of Saltelli's design, study.samples={rows})"
                 if rows != h["samples"] else f"{h['samples']} samples")
        text = (f"no recommended cut: with {drawn} the 95 % interval of P(stable) cannot reach "
                f"{conf:g} (it needs study.samples >= {h['min_study_samples_for_confidence']})")
    else:
        text = f"no recommended cut: no cut's 95 % interval of P(stable) reaches {conf:g} with the margins"
    if "probability_at_cut" in h:
        text += (f"; P(stable) of {h['cut_chip_width_mm']:g} mm at {h['cut_spindle_speed_rpm']:g} rpm = "
                 f"{h['probability_at_cut']:.3f} [{h['probability_at_cut_low']:.3f}, "
                 f"{h['probability_at_cut_high']:.3f}]")
    if "sobol_ranking_stable_share" in h:
        half = h.get("ST_stable_share_conf", {})  # the intervals' half widths
        text += "; total Sobol index of the stable share: " + ", ".join(
            f"{k} {h['ST_stable_share'][k]:.2f}" + (f" +- {half[k]:.2f}" if k in half else "")
            for k in h["sobol_ranking_stable_share"])
        top = max((v for v in h["ST_stable_share"].values() if np.isfinite(v)), default=np.nan)
        if half and np.isfinite(top) and max(half.values()) >= top:
            text += (" (the 95 % intervals are wider than the largest index: no ranking at this study.samples; "
                     "more samples narrow them)")
    return text


def run_regions(client, prob: dict, des: Design, pending: list, writer, *, label: str, already: int = 0) -> dict:
    """Run the pending regions as dask tasks and write each as it arrives
    (``regions.run``; ``already``: the points done before)."""
    scattered = client.scatter(prob, broadcast=True)

    def submit(region, priority):
        return client.submit(evaluate_batch, scattered, des.region_values(region[0]), retries=1, pure=False,
                             priority=priority)

    return regions.run(client, submit, pending, writer, label=label, unit="point", total=des.n_points,
                       already=already, counts=())


# ---------------------------------------------------------------------------
# notebook helpers and the time-domain spot check
# ---------------------------------------------------------------------------
def parameter_keys(ds) -> list[str]:
    """The configuration keys of a study's dataset, in the order of its ``parameter`` coordinate."""
    return json.loads(ds.attrs["keys"])


def spot_check(cfg, ds, *, cuts: int = 10, configs: int = 40, seed: int = 12345, low: float = 0.2,
               high: float = 0.8, client=None) -> list[dict]:
    """The time-domain check of a montecarlo study's probabilities: at ``cuts``
    cuts where ``probability_stable`` lies in (low, high), simulate ``configs``
    configurations drawn afresh from the study's distributions, from the static
    start (``simulate_cuts``, SI arguments from ``pipeline.model``), and compare
    the stable fraction with the 95 % binomial interval around the prediction.
    Runs on ``client`` (dask) when given. Returns one row per cut."""
    from scipy import stats as sst

    p = ds.probability_stable.values
    chip, speeds = ds.chip_width.values, ds.spindle_speed.values
    cand = np.argwhere((p > low) & (p < high))
    if cand.size == 0:
        return []
    order = np.lexsort((cand[:, 0], cand[:, 1]))
    cand = cand[order]
    pick = cand[np.unique(np.linspace(0, len(cand) - 1, min(cuts, len(cand))).round().astype(int))]
    params = parameters(cfg)
    values = sample_values(params, configs, seed, "random", False)
    widths = chip[pick[:, 0]]
    rpm = speeds[pick[:, 1]]
    jobs = [(cfg_values(cfg, params, row), widths, rpm) for row in values]
    if client is not None:
        futs = client.map(_simulate_config, jobs, pure=False)
        verdicts = np.array(client.gather(futs))
    else:
        verdicts = np.array([_simulate_config(job) for job in jobs])  # (configs, cuts)
    rows = []
    for c, (i, j) in enumerate(pick):
        pred = float(p[i, j])
        k = int(verdicts[:, c].sum())
        lo, hi = sst.binom.ppf(0.025, configs, pred), sst.binom.ppf(0.975, configs, pred)
        rows.append({"chip_width": float(chip[i]), "spindle_speed": float(speeds[j]), "predicted": pred,
                     "observed": k / configs, "low": lo / configs, "high": hi / configs,
                     "inside": bool(lo <= k <= hi)})
    return rows


def cfg_values(cfg, params, row) -> dict:
    """(plain configuration with the values of ``row``) for a worker."""
    from omegaconf import OmegaConf

    c = _with(cfg, {p.key: v for p, v in zip(params, row)})
    OmegaConf.update(c, "timedomain.start", "static", merge=False)
    return OmegaConf.to_container(c, resolve=True, enum_to_str=True)


def _simulate_config(job) -> list[bool]:
    """Time-domain verdicts of the cuts (widths mm, speeds rpm) of one configuration."""
    from omegaconf import OmegaConf

    from .model import build, mm, sweep as sweep_args
    from .physics.cut import simulate_cuts

    plain, widths, rpm = job
    cfg = OmegaConf.create(plain)
    model = build(cfg, integrator=True)
    kw = sweep_args(cfg)
    kw.pop("early_stop", None)
    res = simulate_cuts(model.structure, model.law, speeds_rpm=np.asarray(rpm, dtype=float),
                        chip_widths=mm(widths), **kw)
    return [bool(v) for v in res["stable"]]
