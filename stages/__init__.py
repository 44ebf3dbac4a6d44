"""Pipeline stages, each declared once.

A stage module defines ``STAGE = Stage(...)``: its name, the stages it needs,
the configuration keys its result depends on (``params``), the format number
of what it writes, where it writes (``outputs``), the table of its store's
variables (``variables``, the one its writer reads) and its ``run`` function.
Everything else is derived from these declarations: the runner's order and
the ``stage=`` choices (``plan``), every store's input key (``key``: the
stage's params, format and the keys of the stages it needs), the experiment
identity (the union of the params), the dataset contract
(``pipeline.contract``: each store's variables, dims and units), ``dvc.yaml``
(``python -m pipeline dvc``; a test checks the committed file against it),
the report's sections.

``MODULES`` is the one list of stage modules, in the order ``stage=all`` runs
them (a stage's needs always run first).
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

#: every stage module, in the order of ``stage=all``
MODULES = ("linearize", "lobes", "slop", "figures", "timedomain", "compare", "impact", "robust", "study")


@dataclass
class StageResult:
    summary: str  # what the stage did, one line, with units
    outputs: list[Path] = field(default_factory=list)
    numbers: dict = field(default_factory=dict)  # counters and headline numbers (tests, report, catalogue)


@dataclass(frozen=True)
class Stage:
    name: str
    run: Callable  # (Context) -> StageResult
    #: the dataset it writes ("slop" -> slop.zarr), by which notebooks load it; None: files only
    store: str | None = None
    #: the data variables of its store, name -> ``pipeline.declared.Var``: the table its writer reads, from
    #: which the dataset contract is derived (``pipeline.contract``, docs/contract.md)
    variables: dict = field(default_factory=dict, hash=False, compare=False)
    #: where: "feed" (the experiment's feed-<h>/), "experiment" (the experiment's folder) or
    #: "cache" (cache/<store>/<key>.zarr, shared by every experiment with the same key)
    scope: str = "feed"
    #: what it writes for a configuration, (Context) -> list[Path]; default: its store
    outputs: Callable | None = None
    needs: tuple[str, ...] = ()
    #: configuration keys (dotted; a group stands for all its keys) the result depends on
    params: tuple[str, ...] = ()
    #: keys that configure only this stage's own output, not results other stages use (how figures
    #: look, a study's definition): in the stage's key, not in the experiment identity
    private: tuple[str, ...] = ()
    #: keys of what the stage draws from its store on every run (a table, figures), which shape no
    #: stored value: DVC params only, neither in the stage's key nor in the experiment identity
    view_params: tuple[str, ...] = ()
    #: run by stage=all (a stage that needs its own configuration, like a study, is run by name)
    in_all: bool = True
    #: keys that decide how much of a cache a run computes (not its key): for DVC's params
    covers: tuple[str, ...] = ()
    #: version of what the stage writes; bump it when its datasets change
    format: int = 1
    #: the stage integrates the nonlinear model in time (the integrator's limits apply)
    integrates: bool = False
    #: the stage's extra inputs beyond params and needs, e.g. other stores it reads: (Context) -> dict
    inputs: Callable | None = None
    #: DVC metrics and plots it writes under DVC (paths relative to the store root), and their
    #: contents: (Context) -> {path: text}
    dvc_metrics: tuple[str, ...] = ()
    dvc_plots: tuple[str, ...] = ()
    dvc_files: Callable | None = None

    @property
    def per_feed(self) -> bool:
        return self.scope == "feed"

    def store_path(self, ctx) -> Path | None:
        if self.store is None:
            return None
        if self.scope == "cache":
            return ctx.root / "cache" / self.store / f"{ctx.key(self.name)}.zarr"
        folder = ctx.feed_dir() if self.scope == "feed" else ctx.experiment_dir
        return folder / f"{self.store}.zarr"

    def output_paths(self, ctx) -> list[Path]:
        return self.outputs(ctx) if self.outputs is not None else [self.store_path(ctx)]


def registry() -> dict[str, Stage]:
    """Every declared stage by name, in ``MODULES`` order."""
    out = {}
    for name in MODULES:
        stage = importlib.import_module(f"stages.{name}").STAGE
        if stage.name != name:
            raise RuntimeError(f"stages/{name}.py declares STAGE.name={stage.name!r}")
        out[name] = stage
    return out


def plan(stage: str, *, alone: bool = False) -> list[str]:
    """The stages to run for ``stage=...``: ``all``, or one stage after what it
    needs (``alone``: that stage only)."""
    from pipeline.config import ConfigError

    stages = registry()
    if stage == "all":
        return [name for name, st in stages.items() if st.in_all]
    if stage not in stages:
        raise ConfigError(f"stage={stage!r}: allowed are all, {', '.join(stages)}")
    if alone:
        return [stage]
    order: list[str] = []

    def visit(name):
        for dep in stages[name].needs:
            visit(dep)
        if name not in order:
            order.append(name)

    visit(stage)
    return [s for s in stages if s in order]
