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
  second concurrent sweep of the same store is refused.
- Ctrl-C stops the sweep after saying how many cuts are done; the same
  command resumes it.

The task the workers run, and the store's variables: ``pipeline.timedomain``.
"""
from __future__ import annotations

import json

import numpy as np

from pipeline.timedomain import VARIABLES, problem, simulate_block, warm_kernel

from . import Stage, StageResult

def _cost(chip_width, spindle_speed, prob):
    n_rev = prob["groove_depth"] / prob["feed"]

    def cost(rows, cols):
        return float(np.sum(n_rev * 60.0 / (spindle_speed[cols] * prob["dt"]))) * (rows.stop - rows.start)
    return cost


def run(ctx) -> StageResult:
    from pipeline import cost as costs, store, sweep
    from pipeline.cluster import connect
    from pipeline.config import ConfigError, feed_label, grid_values
    from pipeline.context import differences

    cfg = ctx.cfg
    path = ctx.output("timedomain")
    key = ctx.key("timedomain")
    chip_width = grid_values(cfg.timedomain.chip_width)
    spindle_speed = grid_values(cfg.timedomain.spindle_speed)
    chunk = int(cfg.timedomain.chunk)
    n_total = chip_width.size * spindle_speed.size
    label = f"{feed_label(ctx.feed)}: {chip_width.size} x {spindle_speed.size} cuts"
    prob = problem(ctx)
    found = []  # the damage found by read_state: once repaired, the store reads clean the next time

    def read_state():
        """(done, chunk, note) of the store (call it holding the lock), refusing
        one made from other inputs; damaged blocks come back not done."""
        for line in store.recover(path):
            ctx.notes.append(f"{path.name}: {line} (left by a run that died)")
        if not path.exists():
            return None, chunk, ""
        st = sweep.state(path, VARIABLES)
        if st.attrs.get("input_key") != key:
            try:
                stored = json.loads(st.attrs.get("input", "{}"))
            except ValueError:
                stored = {}
            diff = differences(stored, ctx.inputs("timedomain")) or ["the store records no readable inputs"]
            raise ConfigError(
                f"{path} was computed from other inputs; refusing to mix results ({'; '.join(diff)}). "
                f"Delete {path} to recompute it, or use another store.root.")
        note = ""
        if st.damaged:
            (rows, cols), names = st.damaged[0]
            note = (f" ({len(st.damaged)} damaged block(s), e.g. {', '.join(names)} of the block at chip_width "
                    f"{chip_width[rows.start]:g} mm, spindle_speed {spindle_speed[cols.start]:g} rpm: marked not "
                    "done and recomputed)")
            found.append(note)
        elif found:
            note = found[0]
        if st.chunk != chunk:
            note += f" (the store's chunk {st.chunk} kept; timedomain.chunk={chunk} shapes new stores only)"
        return st.done, st.chunk, note

    def pending_of(done, chunk_):
        return [(r, c) for r, c in sweep.blocks(chip_width.size, spindle_speed.size, chunk_)
                if done is None or not done[r, c].all()]

    stats = {"computed": 0, "steps": 0, "workers": "no workers needed"}
    attrs = _root_attrs(path)
    pending = None
    if attrs.get("complete") is True and attrs.get("input_key") == key:  # finished before: no cluster needed
        with store.lock(path, wait=0, what=" (a time-domain sweep)"):
            done, chunk, note = read_state()
            pending = pending_of(done, chunk)
            already = int(done.sum())
    if pending is None or pending:
        template = None

        def make_template():
            ds = sweep.template(VARIABLES, chip_width, spindle_speed)
            td = cfg.timedomain
            ds.attrs.update({"dt": float(td.dt), "dt_units": "s", "groove_depth": float(td.groove_depth),
                             "groove_depth_units": "mm", "r1": float(td.r1), "r0": float(td.r0),
                             "start": str(td.start), "chunk": int(chunk), "complete": False,
                             "criterion": "unstable when A_end > r1 A_first, or A_end > A_prev and A_end > "
                                          "r0 A_first (A: half peak-to-peak of x_P; first revolution, last 5, "
                                          "the 5 before)"})
            return ctx.stamp(ds, "timedomain")

        background = sweep.Background(warm=lambda: warm_kernel(prob, float(spindle_speed.max()),
                                                               float(chip_width.min())),
                                      prepare=make_template if not path.exists() else None)
        # the cluster first: an unreachable cluster.address fails before any file is made
        with connect(cfg, preload=["pipeline.timedomain"]) as client:
            with store.lock(path, wait=0, what=" (a time-domain sweep)"):
                done, chunk, note = read_state()
                pending = pending_of(done, chunk)
                already = 0 if done is None else int(done.sum())
                template = background.result()
                if pending:
                    if done is None:
                        sweep.write_template(template if template is not None else make_template(), path, chunk)
                    stats = sweep.run_blocks(client, simulate_block, prob, chip_width, spindle_speed, pending,
                                             sweep.BlockWriter(path, VARIABLES, chunk),
                                             label=f"timedomain {feed_label(ctx.feed)}", n_total=n_total,
                                             already=already, cost=_cost(chip_width, spindle_speed, prob))
                    costs.record_rate(ctx.root, stats["steps"], stats["sweep_s"], stats["n_workers"])
    with store.lock(path, wait=0, what=" (a time-domain sweep)"):
        done_now = sweep.state(path, VARIABLES).done
        stable = sweep.read(path, "stable")
        n_done = int(done_now.sum())
        unstable = float(1.0 - stable[done_now].mean()) if n_done else float("nan")
        complete = n_done == n_total
        headline = {"unstable_share_timedomain": unstable, "done_share": n_done / n_total}
        if complete and not _root_attrs(path).get("complete"):
            sweep.finish(path, complete=True, headline=json.dumps(headline))
    n_blocks = len(sweep.blocks(chip_width.size, spindle_speed.size, chunk))
    summary = (f"{label}: {stats['computed']} cuts computed ({stats['steps']:.3g} steps), {already} already "
               f"done, {len(pending)} of {n_blocks} chunks of {chunk} x {chunk} run ({stats['workers']}), "
               f"{unstable:.1%} of the cuts unstable{note}")
    numbers = {"cuts": n_total, "already_done": already, "done": n_done, "chunks": n_blocks,
               "chunks_run": len(pending), "unstable_fraction": unstable, "complete": complete,
               "done_share": n_done / n_total, **stats}
    return StageResult(summary, [path], numbers)


def _root_attrs(path) -> dict:
    try:
        return json.loads((path / "zarr.json").read_text()).get("attributes", {})
    except (OSError, ValueError):
        return {}


STAGE = Stage(
    name="timedomain", run=run, store="timedomain", integrates=True,
    params=("structure", "joint", "cutting.ks", "cutting.angle", "feed", "timedomain.dt",
            "timedomain.groove_depth", "timedomain.spindle_speed", "timedomain.chip_width", "timedomain.r1",
            "timedomain.r0", "timedomain.start", "timedomain.kick", "timedomain.early_stop"),
    format=2)
