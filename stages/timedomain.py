"""Stage `timedomain`: the nonlinear time-domain sweep of one feed (SPEC 6)
-> feed-<h>/timedomain.zarr, one simulated cut per (chip_width, spindle_speed).

Physics: ``pipeline.physics.simulate.simulate_cuts`` (full nonlinear joint law,
surface memory, RK4 with step ``timedomain.dt``, groove depth / feed
revolutions, SPEC 6 verdict with ``timedomain.r1``/``r0``, start
``timedomain.start``), direction factor sin(beta) as in the lobes.

Chunks, regions, resume
-----------------------
The grid (chip_width x spindle_speed) is cut into blocks of ``timedomain.chunk``
x ``timedomain.chunk`` cuts. A block is one task on the dask cluster
(``pipeline.cluster.connect``) and exactly one zarr chunk of every variable of
the store, so region writes never share a chunk.

1. If the store does not exist, its template is written once (coordinates,
   attributes, every variable with fill values: NaN for floats, False for
   bools; no data chunks) to a temporary directory that is renamed into place,
   so the store either exists whole or not at all.
2. If it exists, its ``input_key`` (hash of everything the results depend on,
   ``input_parts``) must equal this configuration's. Otherwise the stage REFUSES
   (``ConfigError``, listing the keys that differ); it never mixes results and
   never replaces the old store: delete the store or use another ``store.root``
   (under DVC, whose out is ``persist: true``, delete it before ``dvc repro``
   after changing one of those parameters).
   The store's own chunk layout is kept (``timedomain.chunk`` only shapes new
   stores).
3. The blocks with any cut not ``done`` (read from the store) are submitted,
   most expensive first (low speeds have more steps), with ``retries=1``; a
   worker process that dies is replaced by its nanny and its task rerun.
4. As each block finishes (``distributed.as_completed``, tqdm bar on stderr)
   the client writes it to its region of the store's zarr arrays, the data
   variables first and then, in a separate write, its ``done`` cells (zarr's
   local store replaces each chunk file atomically). An interrupt (Ctrl-C,
   SIGKILL of the whole process group) loses at most the blocks in flight and
   never leaves a cut marked done without its data. Rerunning the same command
   computes only the blocks not done; the result is identical to an
   uninterrupted run because each cut's result depends on its own (n, b) only
   (``simulate_cuts`` zero-pads each cut's spectrum to its own length).
   The region writes go through zarr directly on the arrays xarray created
   (same chunks, same data, aligned regions), not through
   ``Dataset.to_zarr(region=...)``: that re-opens and re-validates the whole
   store on every call, ~35 ms of client CPU per block against ~11 ms, and on a
   2-core machine the client shares the cores with the two workers.
5. Metadata are consolidated once at the end.

Start-up: while the cluster starts (``cluster.address`` null: a LocalCluster of
``cluster.n_workers`` processes whose workers import this module as they
start; else a Client of that scheduler), a thread of this process loads the
numba kernel on one cut (compiling and caching it if the cache is cold, ~25 s)
and builds the template. No task is submitted before that, so the workers load
the kernel from the on-disk cache and never compile it, let alone two at once.

Ctrl-C stops the sweep after saying how many cuts are done; the same command
resumes it. The summary gives the cuts computed and already done, the chunks
run, and the share of unstable cuts.

This module keeps its top-level imports light (numpy and the simulator): the
worker processes import it to run ``simulate_block``; xarray, zarr and
distributed are imported where the client side needs them.
"""
from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from pipeline.config import ConfigError, _joint_identity, digest, feed_label, grid_values, validate
from pipeline.physics.cutting import direction_factor
from pipeline.physics.simulate import simulate_cuts

from . import StageResult

DIMS = ("chip_width", "spindle_speed")
#: data variables of the store: name -> (dtype, units, long_name); ``done`` is written last
VARIABLES = {
    "max_deflection": ("f8", "m", "maximal tool deflection |x_P| over the cut"),
    "amplitude": ("f8", "m", "vibration amplitude at the end: half peak-to-peak of x_P over the last 5 revolutions"),
    "chatter_frequency": ("f8", "Hz", "dominant spectral peak of x_P at the end of the cut (NaN when flat)"),
    "lost_contact": ("bool", "1", "the tool left the cut (chip thickness <= 0) at some step"),
    "stable": ("bool", "1", "stable verdict of the SPEC 6 criterion (r1, r0 in the dataset attributes)"),
    "a_first": ("f8", "m", "half peak-to-peak of x_P over the first revolution (A_first)"),
    "a_prev": ("f8", "m", "half peak-to-peak of x_P over the 5 revolutions before the last 5 (A_prev)"),
}
DONE = ("bool", "1", "the cut is computed and its values are written (elsewhere the variables hold "
                     "their fill values: NaN, False)")

#: TEST-ONLY hook: when this environment variable names a file path, the first task
#: that can create that file (O_EXCL) kills its worker process with os._exit, to
#: test that a dead worker's block is recomputed. Never set it outside the tests.
TEST_CRASH_ENV = "PIPELINE_TEST_CRASH_ONCE"


# ---------------------------------------------------------------------------
# configuration -> problem
# ---------------------------------------------------------------------------
def _floats(obj):
    if isinstance(obj, dict):
        return {k: _floats(v) for k, v in obj.items()}
    if isinstance(obj, bool) or not isinstance(obj, (int, float)):
        return obj
    return float(obj)


def input_parts(cfg) -> dict:
    """Everything the results depend on, by configuration key."""
    td = cfg.timedomain
    return _floats({
        "structure": OmegaConf.to_container(cfg.structure),
        "joint": _joint_identity(cfg),
        "cutting": OmegaConf.to_container(cfg.cutting),
        "feed": cfg.feed,
        "timedomain": {
            "spindle_speed": OmegaConf.to_container(td.spindle_speed),
            "chip_width": OmegaConf.to_container(td.chip_width),
            "dt": td.dt, "groove_depth": td.groove_depth, "r1": td.r1, "r0": td.r0, "start": str(td.start),
        },
    })


def input_key(cfg) -> str:
    return digest(input_parts(cfg))


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _differences(old: dict, new: dict) -> list[str]:
    a, b = _flat(old), _flat(new)
    return [f"{k}: {a.get(k, '(absent)')!r} in the store, {b.get(k, '(absent)')!r} now"
            for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def problem(cfg) -> dict:
    """Keyword arguments of ``simulate_cuts`` (SI) shared by every cut of the sweep."""
    from pipeline.physics.joints import make_joint
    from pipeline.physics.structure import make_structure

    td = cfg.timedomain
    return {"structure": make_structure(cfg.structure), "law": make_joint(cfg.joint),
            "ks": float(cfg.cutting.ks) * 1e6, "direction": direction_factor(cfg.cutting.angle),
            "feed": float(cfg.feed) * 1e-3, "dt": float(td.dt), "groove_depth": float(td.groove_depth) * 1e-3,
            "r1": float(td.r1), "r0": float(td.r0), "start": str(td.start)}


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
    """Simulate the block chip_widths x speeds; 2-D arrays (chip_width, spindle_speed)
    of the store's variables, plus ``steps`` (integration steps of the block)."""
    _test_crash_hook()
    kw = dict(prob)
    structure, law = kw.pop("structure"), kw.pop("law")
    widths = np.asarray(chip_widths_mm, dtype=float) * 1e-3
    speeds = np.asarray(speeds_rpm, dtype=float)
    out = {name: np.empty((widths.size, speeds.size), dtype=dtype) for name, (dtype, *_) in VARIABLES.items()}
    ss, bb = np.meshgrid(speeds, widths)  # (width, speed), row-major
    res = simulate_cuts(structure, law, speeds_rpm=ss.ravel(), chip_widths=bb.ravel(), **kw)
    for name in VARIABLES:
        out[name][:] = res[name].reshape(ss.shape)
    steps = int(res["n_steps"].sum())
    out["steps"] = steps
    return out


def warm_kernel(prob: dict, speed_rpm: float, chip_width_mm: float) -> None:
    """Load (or compile and cache) the numba kernel with one cut in this process."""
    kw = dict(prob)
    simulate_cuts(kw.pop("structure"), kw.pop("law"), speeds_rpm=[speed_rpm],
                  chip_widths=[chip_width_mm * 1e-3], **kw)


# ---------------------------------------------------------------------------
# the store (client side)
# ---------------------------------------------------------------------------
def blocks(n_rows: int, n_cols: int, chunk: int) -> list[tuple[slice, slice]]:
    """(chip_width slice, spindle_speed slice) of every block, row-major."""
    return [(slice(r, min(r + chunk, n_rows)), slice(c, min(c + chunk, n_cols)))
            for r in range(0, n_rows, chunk) for c in range(0, n_cols, chunk)]


def template(cfg, chip_width, spindle_speed, chunk: int, key: str):
    """The store's dataset before any cut: fill values, coordinates, attributes."""
    import xarray as xr

    from pipeline import store

    shape = (chip_width.size, spindle_speed.size)
    data = {}
    for name, (dtype, units, long_name) in {**VARIABLES, "done": DONE}.items():
        fill = np.nan if dtype == "f8" else False
        data[name] = store.variable(DIMS, np.full(shape, fill, dtype=dtype), units, long_name)
    td = cfg.timedomain
    ds = xr.Dataset(data, coords={
        "chip_width": store.variable(("chip_width",), chip_width, "mm", "chip width"),
        "spindle_speed": store.variable(("spindle_speed",), spindle_speed, "rpm", "spindle speed"),
    }, attrs={
        "feed": float(cfg.feed), "feed_units": "mm/rev", "dt": float(td.dt), "dt_units": "s",
        "groove_depth": float(td.groove_depth), "groove_depth_units": "mm", "r1": float(td.r1),
        "r0": float(td.r0), "start": str(td.start), "chunk": int(chunk),
        "criterion": "unstable when A_end > r1 A_first, or A_end > A_prev and A_end > r0 A_first "
                     "(A: half peak-to-peak of x_P; first revolution, last 5, the 5 before)",
    })
    return store.stamp(ds, cfg, input_key=key, input=json.dumps(input_parts(cfg), sort_keys=True))


def write_template(ds, path: Path, chunk: int) -> None:
    """Write the template (metadata, coordinates, fill values) atomically."""
    import shutil

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    enc = {}
    for name in ds.data_vars:
        enc[name] = {"chunks": (chunk, chunk)}
        if ds[name].dtype.kind == "f":
            enc[name]["_FillValue"] = np.nan
    # zarr 3 writes no chunk equal to the fill value: this writes metadata and coordinates only
    ds.to_zarr(tmp, mode="w", zarr_format=3, consolidated=False, encoding=enc)
    tmp.rename(path)


def _read_store(path: Path) -> tuple[dict, np.ndarray, int]:
    """(attributes, done, chunk) of an existing store, read with zarr (cheap)."""
    import zarr

    group = zarr.open_group(str(path), mode="r", zarr_format=3)
    done = group["done"]
    chunks = tuple(done.chunks)
    chunk = int(chunks[0]) if len(set(chunks)) == 1 else int(group.attrs.get("chunk", -1))
    return dict(group.attrs), np.asarray(done[...], dtype=bool), chunk


class BlockWriter:
    """Region writes of finished blocks into the store's zarr arrays (opened once).

    Each block is one zarr chunk of every variable (its start is a multiple of
    the chunk), so writes never share a chunk. The data variables are written
    first, then the block's ``done`` cells: a cut is never marked done without
    its data (zarr's local store writes each chunk file atomically)."""

    def __init__(self, path: Path, chunk: int):
        import zarr

        group = zarr.open_group(str(path), mode="r+", zarr_format=3)
        self.arrays = {name: group[name] for name in (*VARIABLES, "done")}
        self.chunk = chunk
        for name, arr in self.arrays.items():
            if tuple(arr.chunks) != (chunk, chunk):
                raise RuntimeError(f"{path}/{name}: zarr chunks {arr.chunks}, expected ({chunk}, {chunk})")

    def write(self, res: dict, rows: slice, cols: slice) -> None:
        if rows.start % self.chunk or cols.start % self.chunk:
            raise ValueError(f"block {rows}, {cols} is not aligned to the chunk {self.chunk}")
        for name in VARIABLES:
            self.arrays[name][rows, cols] = res[name]
        self.arrays["done"][rows, cols] = np.ones(res["stable"].shape, dtype=bool)  # after the data


def _consolidated(path: Path) -> bool:
    try:
        meta = json.loads((path / "zarr.json").read_text())
    except (OSError, ValueError):
        return False
    return bool(meta.get("consolidated_metadata"))


def _cost(chip_width, spindle_speed, rows, cols, prob) -> float:
    """Integration steps of a block (what a task costs)."""
    n_rev = prob["groove_depth"] / prob["feed"]
    per_cut = n_rev * 60.0 / (spindle_speed[cols] * prob["dt"])
    return float(per_cut.sum()) * (rows.stop - rows.start)


# ---------------------------------------------------------------------------
# the stage
# ---------------------------------------------------------------------------
def run(cfg) -> StageResult:
    from pipeline import store

    validate(cfg)  # the runner did; cheap, and direct calls get the same messages
    path = store.path_of(cfg, "timedomain")
    with store.exclusive(path):  # one sweep at a time per store
        return _run(cfg, path)


def _run(cfg, path) -> StageResult:
    key = input_key(cfg)
    chip_width = grid_values(cfg.timedomain.chip_width)
    spindle_speed = grid_values(cfg.timedomain.spindle_speed)
    chunk = int(cfg.timedomain.chunk)
    n_total = chip_width.size * spindle_speed.size
    label = f"{feed_label(cfg.feed)}: {chip_width.size} x {spindle_speed.size} cuts"

    note = ""
    done = None
    if path.exists():
        attrs, done, stored_chunk = _read_store(path)
        if attrs.get("input_key") != key:
            try:
                stored = json.loads(attrs.get("input", "{}"))
            except ValueError:
                stored = {}
            diff = _differences(stored, input_parts(cfg)) or ["the store records no readable inputs"]
            raise ConfigError(
                f"{path} was computed with a different configuration; refusing to mix results "
                f"({'; '.join(diff)}). Delete {path} to recompute it, or use another store.root.")
        if stored_chunk != chunk:
            note = f" (the store's chunk {stored_chunk} kept; timedomain.chunk={chunk} shapes new stores only)"
            chunk = stored_chunk

    prob = problem(cfg)
    pending = [(r, c) for r, c in blocks(chip_width.size, spindle_speed.size, chunk)
               if done is None or not done[r, c].all()]
    already = 0 if done is None else int(done.sum())
    stats = {"computed": 0, "steps": 0, "workers": "no workers needed"}
    if pending:
        pending.sort(key=lambda rc: -_cost(chip_width, spindle_speed, *rc, prob))
        make_template = None
        if done is None:
            def make_template():
                return template(cfg, chip_width, spindle_speed, chunk, key)
        stats = _sweep(cfg, path, prob, chip_width, spindle_speed, pending, make_template, chunk, n_total,
                       already)
    if not _consolidated(path):
        import zarr

        zarr.consolidate_metadata(str(path))

    _, done, _ = _read_store(path)
    stable = _read_array(path, "stable")
    n_done = int(done.sum())
    unstable = float(1.0 - stable[done].mean()) if n_done else float("nan")
    n_blocks = len(blocks(chip_width.size, spindle_speed.size, chunk))
    summary = (f"{label}: {stats['computed']} cuts computed ({stats['steps']:.3g} steps), {already} already "
               f"done, {len(pending)} of {n_blocks} chunks of {chunk} x {chunk} run ({stats['workers']}), "
               f"{unstable:.1%} of the cuts unstable{note}")
    numbers = {"cuts": n_total, "already_done": already, "done": n_done, "chunks": n_blocks,
               "chunks_run": len(pending), "unstable_fraction": unstable, **stats}
    return StageResult(summary, [path], numbers)


def _read_array(path: Path, name: str) -> np.ndarray:
    import zarr

    return np.asarray(zarr.open_array(str(path / name), mode="r", zarr_format=3)[...])


def _prepare(out: dict, prob, speed_rpm, chip_width_mm, make_template):
    """Background part of the start-up, while the cluster starts: load the kernel
    in this process (compiling and caching it if the cache is cold), build the
    template dataset (imports xarray)."""
    try:
        warm_kernel(prob, speed_rpm, chip_width_mm)
        out["template"] = make_template() if make_template is not None else None
    except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
        out["error"] = exc


def _sweep(cfg, path, prob, chip_width, spindle_speed, pending, make_template, chunk, n_total, already) -> dict:
    """Run the pending blocks on the cluster and write each as it arrives.
    ``make_template``: builds the template to write first (None: the store exists)."""
    from distributed import as_completed
    from tqdm import tqdm

    from pipeline.cluster import connect, describe

    prep: dict = {}
    thread = threading.Thread(target=_prepare, args=(prep, prob, float(spindle_speed.max()),
                                                     float(chip_width.min()), make_template), daemon=True)
    thread.start()
    computed = steps = 0
    t0 = time.perf_counter()
    # the local workers import this module as they start; they get no task before
    # the kernel is loaded here, so they load it from the cache and never compile it
    with connect(cfg, preload=[__name__]) as client:
        t_up = time.perf_counter()
        thread.join()
        if "error" in prep:
            raise prep["error"]
        t_go = time.perf_counter()
        futures = {}
        for rank, (rows, cols) in enumerate(pending):  # most expensive first
            fut = client.submit(simulate_block, prob, chip_width[rows], spindle_speed[cols], retries=1,
                                pure=False, priority=len(pending) - rank)
            futures[fut] = (rows, cols)
        if prep["template"] is not None:  # while the first blocks run
            write_template(prep["template"], path, chunk)
        writer = BlockWriter(path, chunk)
        bar = tqdm(total=n_total, initial=already, unit="cut", desc=f"timedomain {feed_label(cfg.feed)}",
                   file=sys.stderr, mininterval=0.5, dynamic_ncols=True)
        try:
            for fut, res in as_completed(futures, loop=client.loop, with_results=True):
                rows, cols = futures.pop(fut)
                writer.write(res, rows, cols)
                computed += res["stable"].size
                steps += res["steps"]
                bar.update(res["stable"].size)
        except KeyboardInterrupt:
            bar.close()
            print(f"interrupted: {already + computed} of {n_total} cuts are done in {path}; rerun the same "
                  "command to compute the rest", file=sys.stderr)
            raise
        finally:
            bar.close()
        workers = describe(client)
        t_end = time.perf_counter()
    return {"computed": computed, "steps": steps, "workers": workers, "cluster_start_s": t_up - t0,
            "prepare_wait_s": t_go - t_up, "sweep_s": t_end - t_go, "cluster_close_s": time.perf_counter() - t_end}
