"""Stage `timedomain`: the nonlinear time-domain sweep of one feed
-> feed-<h>/timedomain.zarr, one simulated cut per (chip_width, spindle_speed).

Physics: ``simulate_cuts`` (full nonlinear joint law, surface memory, RK4
with step ``timedomain.dt``, groove depth / feed revolutions, the stability
criterion with ``timedomain.r1``/``r0``, start ``timedomain.start``).
The sweep machinery (blocks = zarr chunks = dask tasks, done flags, checks
of a store before resuming, the cluster loop) is ``pipeline.sweep``.

- A store made from other inputs (only possible within one experiment after
  a change of the stage's format) is refused with the reason; damaged blocks
  are marked not done and computed again; damaged metadata is refused,
  naming the file.
- One sweep per store at a time: the store's lock is taken once the cluster
  answers (an unreachable ``cluster.address`` leaves nothing behind) and a
  second concurrent sweep of the same store is refused while cuts are left
  to compute (once all are done, the other run holds the lock only for a
  moment: waited for, ``regions.enter_lock``).
- Ctrl-C stops the sweep after saying how many cuts are done; the same
  command resumes it.

The task the workers run, and the store's variables: ``pipeline.timedomain``.
"""
from __future__ import annotations

import numpy as np

from pipeline.sweep import table
from pipeline.timedomain import VARIABLES, problem, simulate_block, warm_kernel

from . import Stage, StageResult

def _cost(chip_width, spindle_speed, prob):
    n_rev = prob["groove_depth"] / prob["feed"]

    def cost(rows, cols):
        return float(np.sum(n_rev * 60.0 / (spindle_speed[cols] * prob["dt"]))) * (rows.stop - rows.start)
    return cost


def run(ctx) -> StageResult:
    from pipeline import sweep
    from pipeline.config import feed_label, grid_values

    cfg = ctx.cfg
    td = cfg.timedomain
    chip_width = grid_values(td.chip_width)
    spindle_speed = grid_values(td.spindle_speed)
    prob = problem(ctx)
    attrs = {"dt": float(td.dt), "dt_units": "s", "groove_depth": float(td.groove_depth), "groove_depth_units": "mm",
             "r1": float(td.r1), "r0": float(td.r0), "start": str(td.start),
             "criterion": "unstable when A_end > r1 A_first, or A_end > A_prev and A_end > r0 A_first (A: half "
                          "peak-to-peak of x_P; first revolution, last 5, the 5 before)"}
    r = sweep.run_stage(ctx, "timedomain", variables=VARIABLES, task=simulate_block, problem=prob,
                        chip_width=chip_width, spindle_speed=spindle_speed, chunk=int(td.chunk), attrs=attrs,
                        warm=lambda: warm_kernel(prob, chip_width, spindle_speed),
                        cost=_cost(chip_width, spindle_speed, prob), preload=["pipeline.timedomain"],
                        what="a time-domain sweep")
    stable = sweep.read(r["path"], "stable")["stable"]
    done = r["done"]
    unstable = float(1.0 - stable[done].mean()) if r["n_done"] else float("nan")
    if r["complete"]:
        sweep.finish_stage(r["path"], {"unstable_share_timedomain": unstable, "done_share": 1.0})
    chunk = r["chunk"]
    summary = (f"{feed_label(ctx.feed)}: {chip_width.size} x {spindle_speed.size} cuts: {r['computed']} cuts computed "
               f"({r['steps']:.3g} steps), {r['already']} already done, {r['pending']} of {r['n_blocks']} chunks of "
               f"{chunk} x {chunk} run ({r['workers']}), {unstable:.1%} of the cuts unstable{r['note']}")
    numbers = {"cuts": r["n_total"], "already_done": r["already"], "done": r["n_done"], "chunks": r["n_blocks"],
               "chunks_run": r["pending"], "unstable_fraction": unstable, "complete": r["complete"],
               "done_share": r["n_done"] / r["n_total"],
               **{k: r[k] for k in ("computed", "steps", "workers", "sweep_s") if k in r}}
    return StageResult(summary, [r["path"]], numbers)


STAGE = Stage(
    name="timedomain", run=run, store="timedomain", variables=table(VARIABLES), integrates=True,
    params=("structure", "joint", "cutting.ks", "cutting.angle", "feed", "timedomain.dt",
            "timedomain.groove_depth", "timedomain.spindle_speed", "timedomain.chip_width", "timedomain.r1",
            "timedomain.r0", "timedomain.start", "timedomain.kick", "timedomain.early_stop"),
    format=2)
