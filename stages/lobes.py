"""Stage `lobes`: the lobe diagram of every cached linearization, i.e. the
surface b_lim(load, spindle_speed) with its chatter frequency.

A cache shared like the linearizations (``cache/lobes/<key>.zarr``; key: the
linearization cache, cutting coefficients, frequency and speed grids): of the
loads this run needs, only those not yet in the store are computed."""
from __future__ import annotations

import numpy as np

from pipeline import store
from pipeline.context import Context, MissingInput, existing, nearest
from pipeline.surface import LOBES, cached, load_grid, max_load, of_run, without_single_branch

from . import Stage, StageResult


def run(ctx: Context) -> StageResult:
    lin = cached(ctx, "linearize")
    if lin is None:
        raise MissingInput("the linearization cache is missing: run stage=linearize")
    path = ctx.output("lobes")
    with store.lock(path):
        old, note = existing(ctx, "lobes", path)
        if old is None and not note and nearest(ctx, "lobes"):
            ctx.notes.append(nearest(ctx, "lobes"))  # why nothing was reused: said, not stored
        note = f" ({note})" if note else ""
        # the loads this run needs, and those the cache holds already (kept)
        need = load_grid(float(ctx.cfg.lobes.load_step), max_load(ctx))
        have = old["load"].values if old is not None else need[:0]
        if np.isin(need, np.round(have, 9)).all():  # the cache has them all: nothing to assemble
            return StageResult(f"0 loads computed, {have.size} reused{note}", [path],
                               {"computed": 0, "reused": int(have.size)})
        surf = of_run(ctx, lin=lin, lobes=old, reads=("linearize",))
        lob = surf.lobes(np.union1d(need, have))
        n_new = surf.computed["lobe_loads"]
        if n_new:
            store.write_atomic(ctx.stamp(without_single_branch(lob), "lobes"), path)
    reused = lob.sizes["load"] - n_new
    return StageResult(f"{n_new} loads computed, {reused} reused{note}", [path],
                       {"computed": n_new, "reused": reused})


STAGE = Stage(
    name="lobes", run=run, store="lobes", variables=LOBES, scope="cache", needs=("linearize",),
    params=("cutting.ks", "cutting.angle", "lobes.f_min", "lobes.f_max", "lobes.df", "grid.spindle_speed"),
    # format 3: a frequency segment across which Re G changes sign is clipped, not dropped (the lobe's
    # edge at a resonance): a cache of format 2 would mix the old edges with the new loads' own
    format=3)
