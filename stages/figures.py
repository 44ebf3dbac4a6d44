"""Stage `figures`: the paper's figures of one feed as PNG files in
``feed-<h>/figures/`` (the figures registered for this stage in
``pipeline.plotting``).

Reads the caches and the feed's slop.zarr and never writes a store: what a
figure needs beyond the caches (other feeds' loads, the wide speed range of
Fig. 18, a load off the cache grid) is computed in memory by the lobe-surface
library. Fig. 17 shows ``figures.feeds`` and every feed of the experiment,
from their slop.zarr where it is up to date, else computed in memory. A rerun
with the same inputs (its private keys, the SLOP key of every feed shown) and
intact files draws nothing.
"""
from __future__ import annotations

from pipeline import store
from pipeline.config import grid_values
from pipeline.context import Context, MissingInput, existing
from pipeline.model import feed as feed_m

from pipeline.surface import max_load, of_run

from . import Stage, StageResult


def shown_feeds(ctx: Context) -> list[float]:
    present = [float(p.parent.name[len("feed-"):]) for p in ctx.experiment_dir.glob("feed-*/slop.zarr")]
    return sorted(set(float(h) for h in ctx.cfg.figures.feeds) | set(present) | {ctx.feed})


def inputs(ctx: Context) -> dict:
    return {"feeds": {repr(h): ctx.with_feed(h).key("slop") for h in shown_feeds(ctx)}}


def paper_inputs(ctx: Context):
    from pipeline.plotting.paper import PaperInputs  # matplotlib: only where figures are drawn

    slop_path = ctx.output("slop")
    with store.lock(slop_path):
        slop_ds, note = existing(ctx, "slop", slop_path)
    if slop_ds is None:
        raise MissingInput(f"{slop_path} is missing or stale{': ' + note if note else ''}: run stage=slop")
    surf = of_run(ctx)
    if surf.lin is None or surf.lob is None:
        raise MissingInput("the linearization/lobe cache is missing: run stage=lobes")
    cfg = ctx.cfg
    chip = grid_values(cfg.grid.chip_width)
    base = float(cfg.slop.baseline_load)
    maps = {ctx.feed: (slop_ds, "store")}
    for h in shown_feeds(ctx):
        if h != ctx.feed:
            other = ctx.with_feed(h)
            path = other.output("slop")
            ds = None
            if path.parent.is_dir():  # else no run has made (or is making) that feed: the lock would leave
                with store.lock(path):  # a feed folder holding only its lock file, read as a feed run
                    ds, _ = existing(other, "slop", path)
            maps[h] = (ds, "store") if ds is not None else (surf.slop(feed_m(cfg, h), chip, base), "memory")
    return PaperInputs(model=ctx.model, surf=surf, slop=slop_ds, feed=ctx.feed, f_max=max_load(ctx),
                       fig5_load=float(cfg.figures.fig5_load), fig10_chip_widths=list(cfg.figures.fig10_chip_widths),
                       wide_slop=surf.slop(feed_m(cfg), chip, base, speeds=grid_values(cfg.figures.wide_speed)),
                       baseline_load=base, maps=maps)


def run(ctx: Context) -> StageResult:
    from pipeline.plotting import draw_recorded

    out_dir = ctx.feed_dir() / "figures"
    made = {}

    def make():
        made["inputs"] = paper_inputs(ctx)
        return made["inputs"]

    paths, now = draw_recorded("figures", ctx.key("figures"), make, out_dir, int(ctx.cfg.figures.dpi))
    if not now:
        return StageResult(f"{len(paths)} figures up to date", [out_dir], {"figures": 0, "in_memory_feeds": 0})
    inp = made["inputs"]
    in_memory = [h for h, (_, src) in inp.maps.items() if src == "memory"]
    computed = inp.surf.computed
    extra = (f"; in memory: {computed['linearizations']} linearizations, {computed['lobe_loads']} "
             "lobe diagrams" + (f", SLOP of feeds {', '.join(f'{h:g}' for h in in_memory)} mm/rev"
                                if in_memory else ""))
    return StageResult(f"{len(paths)} figures: {', '.join(p.stem for p in paths)}{extra}", [out_dir],
                       {"figures": len(paths), "in_memory_feeds": len(in_memory), **computed})


STAGE = Stage(
    name="figures", run=run, needs=("slop",), private=("figures",), inputs=inputs,
    outputs=lambda ctx: [ctx.feed_dir() / "figures" / f"{name}.png" for name in figure_names("figures")])


def figure_names(stage: str) -> list[str]:
    from pipeline.plotting import figures_of

    return [f.name for f in figures_of(stage)]
