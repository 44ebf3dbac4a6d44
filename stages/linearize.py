"""Stage `linearize`: static nonlinear analysis at every load of the cache
grid -> joint deflections, forces, tangent stiffnesses, modes.

The store is a cache shared by every experiment with the same structure,
joint law and load step (``cache/linearization/<key>.zarr``); a run needing
loads up to F computes only the grid loads above the cached maximum."""
from __future__ import annotations

from pipeline import store
from pipeline.context import Context, existing, nearest
from pipeline.surface import LINEARIZATION, max_load, of_run, without_single_branch

from . import Stage, StageResult


def run(ctx: Context) -> StageResult:
    path = ctx.output("linearize")
    with store.lock(path):
        old, note = existing(ctx, "linearize", path)
        if old is None and not note and nearest(ctx, "linearize"):
            ctx.notes.append(nearest(ctx, "linearize"))  # why nothing was reused: said, not stored
        note = f" ({note})" if note else ""
        surf = of_run(ctx, lin=old, lobes=None)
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
    name="linearize", run=run, store="linearization", variables=LINEARIZATION, scope="cache",
    params=("structure", "joint", "lobes.load_step"),
    # format 3: an overdamped mode paired from its two real eigenvalues (physics.structure.modes; zeta > 1,
    # before zeta = 1 and wn = |la|): a cache of format 2 grown with new loads would mix the two answers
    format=3,
    covers=("feed", "grid.chip_width", "timedomain.chip_width", "slop.baseline_load", "cutting.ks", "cutting.angle"))
