"""Run stages in dependency order, timing each and printing what it did.

``run(cfg)``: check every key and value, build the model (the SI door),
estimate the cost, find or create the experiment, then run the stages of
``stage=`` (``stages.plan``), record them in the catalogue and the feed's
``stages.json`` (one edit of each per run; also at once after a stage that
made or first used a shared cache, so that no gc takes it as unused, and
before a stage that integrates, so that a listing during a sweep shows what
is done), and write the reports. Nothing is computed or written before
all the checks have passed; a run that fails or is interrupted before
anything was written into an experiment it created removes it again
(``_take_back``), so a refusal leaves no empty experiment behind.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from omegaconf import DictConfig

from . import compile as compile_kernels, store
from .config import ConfigError, check_keys, check_values
from .context import Context
from .experiment_store import Catalog, check_writable, find_root, gc_command, in_use
from .model import ModelError, build, within_the_law
from .physics import SolverError

#: numbers of a stage result that the catalogue keeps (the experiment listing's headline numbers)
HEADLINE = ("unstable_share", "min_b_crit_mm", "agreement", "unsafe_share", "done_share")


def prepare(cfg: DictConfig, echo=print) -> tuple[list[str], object]:
    """Every check before any work: (the stages to run, the model)."""
    from stages import plan, registry

    from . import cost

    stages = plan(str(cfg.stage), alone=bool(cfg.alone))
    check_keys(cfg)
    check_values(cfg, stages)
    decl = registry()
    model = build(cfg, integrator=any(decl[s].integrates for s in stages),
                  lobes=any("lobes.df" in decl[s].params for s in stages))
    cost.check(cfg, stages, model, echo=echo)
    check_writable(find_root(str(cfg.store.root)))
    within_the_law(cfg, model, stages)  # a static solve (tabulated laws only): after the cheap checks
    if any(decl[s].integrates and decl[s].per_feed for s in stages):  # a sweep on the cluster
        from .cluster import probe

        probe(cfg, echo=echo)
    return stages, model


def context(cfg: DictConfig, model=None, echo=print, *, own_defaults: bool = False) -> Context:
    """The run context of ``cfg`` (its experiment found or created;
    ``own_defaults``: ``cfg``'s identity is known to be the defaults',
    ``experiment_store.overrides_keep_identity``)."""
    return _placed(cfg, model, echo, own_defaults=own_defaults)[0]


def _placed(cfg: DictConfig, model=None, echo=print, *, own_defaults: bool = False) -> tuple[Context, dict]:
    """``context``, and {id: catalogue entry} of the experiment when this call
    created it (else empty): what the run takes back if it fails before
    writing into it (``_take_back``)."""
    if model is None:
        model = build(cfg)
    root = find_root(str(cfg.store.root))
    unplaced = Context(cfg=cfg, model=model, root=root, experiment_dir=root, experiment_id="", echo=echo)
    return _place(unplaced, own_defaults=own_defaults)


def _place(ctx: Context, *, own_defaults: bool) -> tuple[Context, dict]:
    """``ctx`` in its experiment, found or created by ``Catalog.ensure`` (the
    identity computed once per run), and {id: entry} when this call created it
    (else empty). The one placement of a run: its first (``_placed``) and the
    one that makes the experiment again after a gc removed it (``_still_there``)
    are the same call with the same ``own_defaults``, so the experiment made
    again lands where the first was (the defaults' at the root, not under
    ``experiments/``)."""
    eid, folder, entry, new = Catalog(ctx.root).ensure(ctx.cfg, ctx.identity, own_defaults=own_defaults)
    return (replace(ctx, experiment_dir=folder, experiment_id=eid,
                    recorded_caches=set(entry.get("caches", {}).values())),
            {eid: dict(entry)} if new else {})


def run(cfg: DictConfig, echo=print, *, own_defaults: bool = False) -> dict:
    """Validate ``cfg`` and run its stage with what it needs; returns the
    StageResult of every stage run, by name (``own_defaults``: see
    ``context``; the command line says so when its overrides keep the
    defaults' identity). A run that fails or is interrupted before anything
    was written into the experiment it created leaves no experiment behind
    (``_take_back``)."""
    stages, model = prepare(cfg, echo=echo)
    ctx, made = _placed(cfg, model, echo=echo, own_defaults=own_defaults)
    try:
        return _run(cfg, ctx, stages, made, echo, own_defaults=own_defaults)
    except BaseException:
        _take_back(ctx.root, made, echo)
        raise


def _take_back(root: Path, made: dict, echo) -> None:
    """Remove the experiment this run created (``made``) if the run failed before
    anything was written into it: some refusals can only come once the
    experiment is placed (a study's unreachable cluster.address, a stage run
    alone without its inputs), and each left an empty experiment, listed with
    nothing complete (``Catalog.discard`` says when it is kept). Never hides
    the run's own error."""
    for eid, entry in made.items():
        try:
            removed = Catalog(root).discard(eid, entry)
        except Exception as exc:  # noqa: BLE001 - the run's error is what the user must see
            echo(f"[     store] note: the experiment {eid} this run created ({entry['dir']}) could not be removed "
                 f"again ({type(exc).__name__}: {exc}); `{gc_command(root, eid)}` removes it")
            continue
        if removed:
            where = root if entry["dir"] == "." else root / entry["dir"]
            echo(f"[     store] experiment {eid} ({where}) removed again: this run created it and failed before "
                 "writing anything into it")


def _run(cfg: DictConfig, ctx: Context, stages: list[str], made: dict, echo, *, own_defaults: bool) -> dict:
    """``run`` once the experiment is placed (``made``: see ``_placed``, kept up
    to date when the experiment is made again, as the run placed it:
    ``own_defaults``)."""
    from stages import registry

    _announce_compile(echo)
    decl = registry()
    catalog = Catalog(ctx.root)
    results = {}
    pending = []  # finished stages not yet in the catalogue and stages.json (written in one edit each)
    t_all = time.perf_counter()
    jobs = _compile_jobs(ctx, stages)
    compiling = compile_kernels.start(jobs)  # a first run: on the other core
    try:
        with in_use(ctx.root, ctx.experiment_id):
            ctx = _still_there(ctx, made, own_defaults=own_defaults)
            try:
                for name in stages:
                    if decl[name].integrates:  # long work ahead: the listing shows what is done meanwhile
                        _record(ctx, catalog, pending)
                    t0 = time.perf_counter()
                    if name in COMPILES and compiling.wait(COMPILES[name]) is False and COMPILES[name] == "sweep":
                        why = compile_kernels.build_failure(jobs["sweep"][0])
                        if why:
                            echo(f"[{name:>10}] note: the sweep's kernel could not be compiled ahead of time here "
                                 f"({why}); the sweep uses numba's JIT of it (slower to start; docs/speed.md)")
                    try:
                        res = decl[name].run(ctx)
                    except (ModelError, SolverError) as exc:
                        raise ConfigError(f"stage {name}: {exc} (model: {model_text(cfg)})") from None
                    res.numbers["seconds"] = time.perf_counter() - t0
                    for note in ctx.notes:
                        echo(f"[{name:>10}] note: {note}")
                    ctx.notes.clear()
                    where = ", ".join(str(p) for p in res.outputs[:3]) + (" ..." if len(res.outputs) > 3 else "")
                    echo(f"[{name:>10}] {res.summary} in {res.numbers['seconds']:.2f} s -> {where}")
                    results[name] = res
                    pending.append((decl[name], res))
                    if _new_cache(ctx, decl[name], res):  # recorded at once, so no gc takes it as unused
                        _record(ctx, catalog, pending)
                    if cfg.alone:
                        _dvc_record(ctx, decl[name], res)
            finally:  # also when a stage failed or the run was interrupted: what finished is recorded,
                _record(ctx, catalog, pending)  # still under the in-use lock (no gc in between)
            compiling.stop()
            from .report import write as write_report, write_index

            echo(f"[    report] {write_report(ctx, results)}")
            write_index(ctx.root)
    finally:
        compiling.stop()  # also when a stage failed or the run was interrupted
    if "compare" in results:  # the answer of the validation, last on the screen
        echo(f"[   summary] SLOP vs time domain at feed {ctx.feed:g} mm/rev: {results['compare'].summary}")
    echo(f"[      done] {cfg.stage} in {time.perf_counter() - t_all:.2f} s (experiment {ctx.experiment_id}, "
         f"{ctx.experiment_dir})")
    return results


def _new_cache(ctx: Context, stage, res) -> bool:
    """The stage wrote or used a shared cache that the experiment's catalogue
    entry does not record yet (a gc removes the caches no entry records)."""
    if stage.scope != "cache":
        return False
    paths = {Path(p).relative_to(ctx.root).as_posix() for p in res.outputs if str(p).endswith(".zarr")}
    if paths <= ctx.recorded_caches:
        return False
    ctx.recorded_caches.update(paths)
    return True


def _still_there(ctx: Context, made: dict, *, own_defaults: bool) -> Context:
    """The run's context once it holds the experiment's in-use lock (gc cannot
    remove it from then on): the same, or, when a gc (or a failed run taking
    back what it created, ``_take_back``) removed the experiment between
    finding it and taking the lock, the experiment made again by the run's
    own placement (``_place``, with its ``own_defaults``: made again without
    it, the defaults' experiment could come back under ``experiments/``), then
    in ``made``: this run created it."""
    from .experiment_store import EXPERIMENT

    if (ctx.experiment_dir / EXPERIMENT).is_file():
        return ctx
    ctx, now = _place(ctx, own_defaults=own_defaults)
    made.clear()
    made.update(now)
    return ctx


#: the kernel each integrating stage waits for, of those a first run compiles ahead (``pipeline.compile``)
COMPILES = {"timedomain": "sweep", "robust": "sweep", "impact": "impact"}


def _compile_jobs(ctx: Context, stages: list[str]) -> dict:
    """What a first run compiles in second processes (``pipeline.compile``): the
    sweep's kernel when a sweep runs, the impact integrator when impact does."""
    jobs = {}
    if any(COMPILES.get(s) == "sweep" for s in stages):
        from .config import grid_values
        from .timedomain import problem

        td = ctx.cfg.timedomain
        jobs["sweep"] = (problem(ctx), grid_values(td.chip_width), grid_values(td.spindle_speed))
    if any(COMPILES.get(s) == "impact" for s in stages):
        jobs["impact"] = (ctx.model.structure, ctx.model.law)
    return jobs


def _announce_compile(echo) -> None:
    """Say once, on a first run, that the compiled kernels are being built."""
    if compile_kernels.cold():
        echo("[   compile] first run: compiling the numerical kernels (once; they are cached for later runs)")


def model_text(cfg) -> str:
    s, j = cfg.structure, dict(cfg.joint)
    return (f"structure.mass={s.mass:g} kg, structure.inertia={s.inertia:g} kg m^2, "
            + ", ".join(f"joint.{k}={v}" for k, v in j.items()))


def _record(ctx: Context, catalog: Catalog, pending: list) -> None:
    """The catalogue entries of the finished stages ``pending`` ([(stage, result)],
    emptied) in one edit of the catalogue, and their lines in the feed's
    stages.json in one edit of it."""
    if not pending:
        return
    records = []
    for stage, res in pending:
        numbers = {k: float(res.numbers[k]) for k in HEADLINE if k in res.numbers}
        outputs = [p for p in res.outputs if str(p).endswith(".zarr")]
        caches = {stage.store: outputs[0]} if stage.scope == "cache" and outputs else None
        records.append(ctx.catalog_entry(stage.name, outputs[0] if outputs else None, numbers,
                                         complete=bool(res.numbers.get("complete", True)), caches=caches))
    catalog.record(ctx.experiment_id, records)
    log_path = ctx.feed_dir() / "stages.json"
    with store.lock(log_path, wait=60):  # two runs of one feed never drop each other's line
        try:
            log = store.read_json(log_path, default={})
        except store.DamagedStore as exc:
            ctx.echo(f"[{pending[0][0].name:>10}] note: {exc}; started afresh")
            log = {}
        for stage, res in pending:
            log[stage.name] = {"summary": res.summary, "seconds": res.numbers.get("seconds"),
                               "when": time.strftime("%Y-%m-%d %H:%M:%S"), "key": ctx.key(stage.name),
                               "outputs": [str(p) for p in res.outputs], "numbers": _jsonable(res.numbers)}
        store.write_text(log_path, json.dumps(log, indent=1))
    pending.clear()


def _jsonable(numbers: dict) -> dict:
    out = {}
    for k, v in numbers.items():
        try:
            json.dumps(v)
            out[k] = v
        except TypeError:
            out[k] = float(v) if hasattr(v, "__float__") else str(v)
    return out


def _dvc_record(ctx: Context, stage, res) -> None:
    """Under DVC (``alone=true``): ``<root>/dvc/<stage>.json``, the stage's
    DVC output: what it wrote and the content of it (manifest checksums), with
    no time stamps, so that an unchanged result leaves DVC's view unchanged."""
    from .context import digest

    written = {}
    for p in res.outputs:
        p = Path(p)
        if str(p).endswith(".zarr") and p.exists():
            try:
                written[str(p.relative_to(ctx.root))] = digest(store.read_manifest(p)["files"])
            except store.DamagedStore:
                written[str(p.relative_to(ctx.root))] = "unverifiable"
        elif p.is_file():
            written[str(p.relative_to(ctx.root))] = store.file_hash(p.read_bytes())
    rec = {"stage": stage.name, "experiment": ctx.experiment_id, "key": ctx.key(stage.name), "written": written}
    store.write_text(ctx.root / "dvc" / f"{stage.name}.json", json.dumps(rec, indent=1, sort_keys=True) + "\n")
    if stage.dvc_files is not None:
        for rel, content in stage.dvc_files(ctx).items():
            store.write_text(ctx.root / rel, content)


def main_error(exc: BaseException) -> int:
    print(f"error: {exc}", file=sys.stderr)
    return 2


try:
    from hydra.experimental.callback import Callback as _HydraCallback
except ImportError:  # pragma: no cover
    _HydraCallback = object


class MultirunSummary(_HydraCallback):
    """Hydra callback (conf/config.yaml): at the end of a multirun, every job's
    overrides and closing line, and exit 2 if a job failed."""

    def __init__(self):
        self.lines: list[str] = []
        self.failed = 0

    def on_job_end(self, config, job_return, **kwargs) -> None:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        if HydraConfig.get().mode != RunMode.MULTIRUN:
            return
        try:
            text = str(job_return.return_value)
        except BaseException as exc:  # noqa: BLE001 - the job raised: report it with the others
            text = f"FAILED: {type(exc).__name__}: {exc}"
        self.failed += text.startswith("FAILED")
        self.lines.append(f"#{len(self.lines)} {' '.join(job_return.overrides) or '(defaults)'}: {text}")

    def on_multirun_end(self, config, **kwargs) -> None:
        print(f"[  multirun] {len(self.lines)} jobs" + (f", {self.failed} failed" if self.failed else ""), flush=True)
        for line in self.lines:
            print(f"[  multirun] {line}", flush=True)
        if self.failed:
            sys.exit(2)
