"""Stage `linearize`: static nonlinear analysis at every load of the cache
grid -> joint deflections, forces, tangent stiffnesses, modes.

The store is a cache shared by every experiment with the same structure,
joint law and load step (``cache/linearization/<key>.zarr``); a run needing
loads up to F computes only the grid loads above the cached maximum."""
from __future__ import annotations

from pipeline import store
from pipeline.config import grid_values
from pipeline.context import Context, existing, nearest
from pipeline.model import cut_loads, feed, frequencies
from pipeline.surface import LobeSurface, without_single_branch

from . import Stage, StageResult


def max_load(ctx: Context, feeds=None) -> float:
    """Largest tool X-force (N) the run needs linearized: every cut of the SLOP grid
    at the feeds, and, for the configured feed, every cut of the time-domain grid
    (compared with SLOP) and the linear baseline's load."""
    cfg = ctx.cfg
    b_max = float(grid_values(cfg.grid.chip_width).max())
    if feeds is not None:
        return float(max(cut_loads(ctx.model, b_max, feed(cfg, h)) for h in feeds))
    b_max = max(b_max, float(grid_values(cfg.timedomain.chip_width).max()))
    return max(float(cut_loads(ctx.model, b_max, feed(cfg))), float(cfg.slop.baseline_load))


def surface(ctx: Context, lin=None, lobes=None) -> LobeSurface:
    """The lobe surface of this configuration over the given caches."""
    cfg = ctx.cfg
    return LobeSurface(ctx.model, load_step=float(cfg.lobes.load_step), frequencies=frequencies(cfg),
                       speeds=grid_values(cfg.grid.spindle_speed), lin=lin, lobes=lobes)


def cached(ctx: Context):
    """The linearization cache of this configuration in memory, or None."""
    path = ctx.output("linearize")
    with store.lock(path):
        ds, _ = existing(ctx, "linearize", path)
    return ds


def run(ctx: Context) -> StageResult:
    path = ctx.output("linearize")
    with store.lock(path):
        old, note = existing(ctx, "linearize", path)
        if old is None and not note:
            note = nearest(ctx, "linearize")
        surf = surface(ctx, lin=old)
        lin = surf.linearization(max_load(ctx))
        n_new = surf.computed["linearizations"]
        reused = lin.sizes["load"] - n_new
        if n_new:
            ds = ctx.stamp(without_single_branch(lin), "linearize", load_step=float(ctx.cfg.lobes.load_step))
            store.write_atomic(ds, path)
    top = float(lin["load"].max())
    if not n_new:
        return StageResult(f"0 loads computed, {reused} reused (cache covers 0..{top:g} N){note}", [path],
                           {"computed": 0, "reused": reused})
    first = float(lin["load"].values[reused])
    return StageResult(f"{n_new} loads computed ({first:g}..{top:g} N), {reused} reused{note}", [path],
                       {"computed": n_new, "reused": reused})


STAGE = Stage(
    name="linearize", run=run, store="linearization", scope="cache",
    params=("structure", "joint", "lobes.load_step"), format=2,
    covers=("feed", "grid.chip_width", "timedomain.chip_width", "slop.baseline_load", "cutting.ks", "cutting.angle"))
