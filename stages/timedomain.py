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

This module keeps its top-level imports light (numpy and the simulator): the
worker processes import it to run ``simulate_block``.
"""
from __future__ import annotations

import json
import os
import signal

import numpy as np

from pipeline.physics.simulate import simulate_cuts

from . import Stage, StageResult

#: data variables of the store: name -> (dtype, units, long_name); ``done`` is written last
VARIABLES = {
    "max_deflection": ("f8", "m", "maximal tool deflection |x_P| over the cut"),
    "amplitude": ("f8", "m", "vibration amplitude at the end: half peak-to-peak of x_P over the last 5 revolutions"),
    "chatter_frequency": ("f8", "Hz", "dominant spectral peak of x_P at the end of the cut (NaN when flat)"),
    "lost_contact": ("bool", "1", "the tool left the cut (chip thickness <= 0) at some step"),
    "stable": ("bool", "1", "stable verdict of the criterion (r1, r0 in the dataset attributes)"),
    "a_first": ("f8", "m", "half peak-to-peak of x_P over the first revolution (A_first)"),
    "a_prev": ("f8", "m", "half peak-to-peak of x_P over the 5 revolutions before the last 5 (A_prev)"),
}

#: TEST-ONLY hook: when this environment variable names a file path, the first task
#: that can create that file (O_EXCL) kills its worker process with os._exit, to
#: test that a dead worker's block is recomputed. Never set it outside the tests.
TEST_CRASH_ENV = "PIPELINE_TEST_CRASH_ONCE"


# ---------------------------------------------------------------------------
# the task (runs in the worker processes)
# ---------------------------------------------------------------------------
def _test_crash_hook():
    marker = os.environ.get(TEST_CRASH_ENV)
    if not marker:
        return
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.close(fd)
    os._exit(17)


def simulate_block(prob: dict, chip_widths_mm, speeds_rpm) -> dict:
    """Simulate the block chip_widths x speeds (the task of a worker); 2-D arrays
    (chip_width, spindle_speed) of the store's variables, plus ``steps``."""
    _test_crash_hook()
    return simulate(prob, chip_widths_mm, speeds_rpm)


def simulate(prob: dict, chip_widths_mm, speeds_rpm) -> dict:
    kw = dict(prob)
    structure, law = kw.pop("structure"), kw.pop("law")
    kw.pop("early_stop", None)
    widths = np.asarray(chip_widths_mm, dtype=float) * 1e-3
    speeds = np.asarray(speeds_rpm, dtype=float)
    ss, bb = np.meshgrid(speeds, widths)  # (width, speed), row-major
    res = simulate_cuts(structure, law, speeds_rpm=ss.ravel(), chip_widths=bb.ravel(), **kw)
    out = {name: res[name].reshape(ss.shape).astype(dtype) for name, (dtype, *_) in VARIABLES.items()}
    out["steps"] = int(res["n_steps"].sum())
    return out


def warm_kernel(prob: dict, speed_rpm: float, chip_width_mm: float) -> None:
    """Load (or compile and cache) the kernel with one cut in this process."""
    simulate(prob, [chip_width_mm], [speed_rpm])


def dask_setup(worker):  # noqa: ARG001 - called by distributed in each worker that preloads this module
    """Workers ignore Ctrl-C: the client stops the sweep and closes them."""
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread of the worker process
        pass


# ---------------------------------------------------------------------------
# the stage
# ---------------------------------------------------------------------------
def problem(ctx) -> dict:
    """Keyword arguments of the simulation (SI) shared by every cut of the sweep."""
    from pipeline.model import sweep

    return {"structure": ctx.model.structure, "law": ctx.model.law, **sweep(ctx.cfg)}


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
        with connect(cfg, preload=[__name__]) as client:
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
