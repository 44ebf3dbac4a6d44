"""Run stages in dependency order, timing each and printing what it did."""
from __future__ import annotations

import importlib
import time

from omegaconf import DictConfig

from .config import ConfigError, validate

#: stage -> the stages it needs up to date first
NEEDS = {
    "linearize": [],
    "lobes": ["linearize"],
    "slop": ["lobes"],
    "figures": ["slop"],
    "timedomain": [],
    "compare": ["slop", "timedomain"],
    "impact": [],
}
#: stages of `stage=all`, in order
ALL = ["linearize", "lobes", "slop", "figures", "timedomain", "compare", "impact"]


def plan(stage: str) -> list[str]:
    """The stages to run for ``stage``, dependencies first."""
    if stage == "all":
        return list(ALL)
    if stage not in NEEDS:
        raise ConfigError(f"stage={stage!r}: allowed are all, {', '.join(NEEDS)}")
    order: list[str] = []

    def visit(name):
        for dep in NEEDS[name]:
            visit(dep)
        if name not in order:
            order.append(name)

    visit(stage)
    return order


def run(cfg: DictConfig, echo=print) -> dict:
    """Validate ``cfg`` and run its stage with what it needs; returns the
    StageResult of every stage run, by name."""
    validate(cfg)
    stage = cfg.stage.value if hasattr(cfg.stage, "value") else str(cfg.stage)
    results = {}
    t_all = time.perf_counter()
    for name in plan(stage):
        module = importlib.import_module(f"stages.{name}")
        t0 = time.perf_counter()
        res = module.run(cfg)
        res.numbers["seconds"] = time.perf_counter() - t0
        where = ", ".join(str(p) for p in res.outputs)
        echo(f"[{name:>10}] {res.summary} in {res.numbers['seconds']:.2f} s -> {where}")
        results[name] = res
    from .report import write as write_report

    echo(f"[    report] {write_report(cfg, results)}")
    if "compare" in results:  # the answer of the validation, last on the screen
        echo(f"[   summary] SLOP vs time domain at feed {float(cfg.feed):g} mm/rev: {results['compare'].summary}")
    echo(f"[      done] {stage} in {time.perf_counter() - t_all:.2f} s")
    return results
