"""Sweeps over a (chip_width, spindle_speed) grid on a dask cluster, written
block by block into a zarr store that resumes after any interruption.

The grid is cut into blocks of ``chunk`` x ``chunk`` cuts. A block is one
task on the cluster (``pipeline.cluster.connect``) and exactly one zarr chunk
of every variable: the regions of a store written by regions
(``pipeline/regions.py``: the template, the resume check, the writes, the
consolidation, the cluster loop), whose manifest is marked ``sweep``, by which
``store.verify`` (e.g. in ``pipeline.load``) checks the done blocks too.

The tasks run ``task(problem, chip_widths_mm, speeds_rpm) -> dict`` of 2-D
arrays; each cut's result depends on its own (n, b) only, so a resumed sweep
is identical to an uninterrupted one.
"""
from __future__ import annotations

import base64
import contextlib
import json
import threading
from pathlib import Path

import numpy as np

from . import regions
from .declared import COORDS as _COORDS, of_dtypes

DIMS = ("chip_width", "spindle_speed")
#: the coordinates of a sweep store: name -> (units, long_name) (``declared.COORDS``)
COORDS = {name: _COORDS[name] for name in DIMS}
DONE = ("bool", "1", "the cut is computed and its values are written (elsewhere the variables hold "
                     "their fill values: NaN, False)")


def table(variables: dict) -> dict:
    """The table of a sweep store's variables (``declared.Var`` by name) that its
    stage declares and the contract checks: ``variables`` (name -> (dtype,
    units, long_name), what ``template`` writes) on ``DIMS``, and ``done``."""
    return of_dtypes({**variables, "done": DONE}, DIMS)


def block_edge(chunk: int, n_rows: int, n_cols: int) -> int:
    """The edge of the blocks (and of a new store's zarr chunks) of a grid of
    n_rows x n_cols cuts: ``chunk``, cut to the grid's longer side (a chunk
    beyond the grid is the grid along that axis; written whole, 100000 x
    100000 floats would be 75 GiB per variable)."""
    return min(int(chunk), max(int(n_rows), int(n_cols)))


def blocks(n_rows: int, n_cols: int, chunk: int) -> list[tuple[slice, slice]]:
    """(chip_width slice, spindle_speed slice) of every block, row-major."""
    return regions.regions((n_rows, n_cols), (chunk, chunk))


def _fill(dtype: str):
    """A template's fill value: NaN for floats, -1 for integers, False for booleans."""
    return np.nan if dtype == "f8" else (-1 if dtype.startswith("i") else False)


def template(variables: dict, chip_width, spindle_speed):
    """The store's dataset before any cut: fill values and coordinates
    (``variables``: name -> (dtype, units, long_name); ``done`` is added)."""
    import xarray as xr

    from .store import variable

    shape = (chip_width.size, spindle_speed.size)
    data = {}
    for name, (dtype, units, long_name) in {**variables, "done": DONE}.items():
        data[name] = variable(DIMS, np.full(shape, _fill(dtype), dtype=dtype), units, long_name)
    return xr.Dataset(data, coords={name: variable((name,), values, *COORDS[name])
                                    for name, values in zip(DIMS, (chip_width, spindle_speed))})


#: xarray's encoding of the attribute ``_FillValue`` NaN of a float64 variable (base64 of its bytes)
_NAN_FILL = base64.standard_b64encode(np.array(np.nan).tobytes()).decode()


def template_files(variables: dict, chip_width, spindle_speed, chunk: int, *, attrs: dict, flags=None,
                   feed=None) -> dict[str, bytes]:
    """The files of a new sweep store, made without xarray: byte for byte what
    ``write_template`` writes for ``template(variables, chip_width,
    spindle_speed)`` with the dataset attributes ``attrs``, the ``flags`` on
    their variables and, unless None, the scalar coordinate ``feed``
    (``Context.stamp``); tests/test_integrity.py compares the two. A sweep
    starts on this: xarray's import, with the ``dask.array`` it brings, is
    about a quarter of a warm sweep's whole process (docs/speed.md)."""
    from .context import FEED
    from .store import Array, checksummed_codecs, encode_arrays

    def array(name, dims, values, units, long_name, chunks, **extra):
        at = {"units": units, "long_name": long_name, **_json_ready(extra)}
        if feed is not None and name not in (*DIMS, "feed"):
            at["coordinates"] = "feed"  # xarray names a data variable's scalar coordinates so
        kind = values.dtype.kind
        if kind == "f":
            at["_FillValue"] = _NAN_FILL
        fill = np.nan if kind == "f" else (-1 if kind in "iu" else None)
        return Array(name, values, fill, at, {"compressors": checksummed_codecs(), "chunks": chunks, "config": {},
                                               "dimension_names": dims})

    shape = (chip_width.size, spindle_speed.size)
    flags = flags or {}
    arrays = []
    for name, (dtype, units, long_name) in {**variables, "done": DONE}.items():
        extra = {"flag_values": flags[name][0], "flag_meanings": flags[name][1]} if name in flags else {}
        arrays.append(array(name, DIMS, np.full(shape, _fill(dtype), dtype=dtype), units, long_name,
                            (chunk, chunk), **extra))
    for name, values in zip(DIMS, (chip_width, spindle_speed)):
        arrays.append(array(name, (name,), np.asarray(values, dtype=float), *COORDS[name], "auto"))
    if feed is not None:
        arrays.append(array("feed", (), np.asarray(float(feed)), *FEED, "auto"))
    return encode_arrays(_json_ready(attrs), arrays, consolidated=False)


def _json_ready(attrs: dict) -> dict:
    """Attributes as xarray encodes them for zarr: numpy values as lists and
    Python scalars."""
    return {k: v.tolist() if isinstance(v, (np.ndarray, np.generic)) else v for k, v in attrs.items()}


def write_template(ds, path: Path, chunk: int) -> None:
    """Write the template (metadata, coordinates, fill values) atomically
    (``regions.write_template``): every data variable in chunks of ``chunk`` x
    ``chunk`` cuts, its manifest marked ``sweep``."""
    regions.write_template(ds, Path(path), {name: (chunk, chunk) for name in ds.data_vars}, sweep=True)


def write_files(data: dict, path: Path) -> None:
    """Write a template's files (``template_files``) atomically, its manifest
    marked ``sweep``, as ``write_template`` does."""
    regions.write_files(Path(path), data, sweep=True)


def state(path: Path, variables, *, repair: bool = True, data: bool = True) -> regions.RegionState:
    """The state of a sweep store (``regions.state``; ``variables`` None: every
    array shaped and chunked like ``done``)."""
    return regions.state(path, variables, repair=repair, data=data)


def finish(path: Path, **attrs) -> None:
    """Set attributes and consolidate the metadata, once, at the end
    (``regions.consolidate``)."""
    regions.consolidate(path, **attrs)


def read(path: Path, *names: str) -> dict[str, np.ndarray]:
    """Variables ``names`` of a sweep store by name, through ``store.open_arrays``
    (``open_zarr``'s checked store, without xarray: a sweep's process imports none;
    the store's done chunks listed once for all of them): a chunk of a block marked
    done that is gone (or damaged) since the sweep checked it is ``DamagedStore``
    naming the store and the chunk; a plain ``zarr.open_array`` read a gone one as the
    fill value (``stable`` False: unstable, ``zone`` -1) and the stage went on with exit 0."""
    from . import store

    return {name: np.asarray(a[...]) for name, a in store.open_arrays(Path(path), names).items()}


# ---------------------------------------------------------------------------
# the cluster loop
# ---------------------------------------------------------------------------
class Background:
    """Work of this process while the cluster starts and the template is
    written: ``warm()`` loads (or compiles) the kernels once, so that the
    workers load them from the cache and never compile them. ``result()``
    waits for it and raises what it raised."""

    def __init__(self, warm=None):
        self.box: dict = {}

        def work():
            try:
                warm()
            except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
                self.box["error"] = exc

        self.thread = threading.Thread(target=work, daemon=True) if warm is not None else None
        if self.thread is not None:
            self.thread.start()

    def result(self) -> None:
        if self.thread is not None:
            self.thread.join()
        if "error" in self.box:
            raise self.box["error"]


def run_blocks(client, task, problem, chip_width, spindle_speed, pending, writer, *, label: str,
               n_total: int, already: int, cost=None, args_of=None) -> dict:
    """Run ``task(problem, chip_widths, speeds, *args_of(rows, cols))`` on the
    pending blocks on ``client`` and write each as it arrives, most expensive
    first (``regions.run``)."""
    if cost is not None:
        pending = sorted(pending, key=lambda rc: -cost(*rc))

    def submit(block, priority):
        rows, cols = block
        extra = args_of(rows, cols) if args_of is not None else ()
        return client.submit(task, problem, chip_width[rows], spindle_speed[cols], *extra, retries=1, pure=False,
                             priority=priority)

    return regions.run(client, submit, pending, writer, label=label, unit="cut", total=n_total, already=already)


# ---------------------------------------------------------------------------
# a sweep stage, resumable
# ---------------------------------------------------------------------------
def run_stage(ctx, stage: str, *, variables: dict, task, problem, chip_width, spindle_speed, chunk: int,
              attrs: dict, flags: dict | None = None, warm=None, cost=None, args_of=None, preload=(),
              what: str = "a sweep") -> dict:
    """Run (or resume) the sweep of ``stage`` into its store: check the store
    (refusing one made from other inputs, marking damaged blocks not done),
    then under the store's lock write the template if new and compute the
    blocks not done. A scheduler at ``cluster.address`` is reached before the
    lock (one that does not answer fails before any file is made); a local
    cluster starts under the lock while the kernel loads and the template is
    written. ``attrs`` go on the template, ``flags``
    ({variable: (flag_values, flag_meanings)}) on its categorical variables.
    Returns the numbers of the run (``note``: what was found)."""
    from . import cost as costs, store
    from .cluster import connect
    from .config import ConfigError, feed_label
    from .context import differences

    path = ctx.output(stage)
    key = ctx.key(stage)
    n_total = chip_width.size * spindle_speed.size
    edge = max(chip_width.size, spindle_speed.size)
    chunk = block_edge(chunk, chip_width.size, spindle_speed.size)
    found = []  # the damage found: once repaired, the store reads clean the next time

    def read_state(chunk):
        for line in store.recover(path):
            ctx.notes.append(f"{path.name}: {line} (left by a run that died)")
        if not path.exists():
            return None, chunk, ""
        st = state(path, variables)
        if st.attrs.get("input_key") != key:
            try:
                stored = json.loads(st.attrs.get("input", "{}"))
            except ValueError:
                stored = {}
            diff = differences(stored, ctx.inputs(stage)) or ["the store records no readable inputs"]
            raise ConfigError(
                f"{path} was computed from other inputs; refusing to mix results ({'; '.join(diff)}). "
                f"Delete {path} to recompute it, or use another store.root.")
        note = ""
        if found:  # what this run found first (a repaired block reads as "not done" afterwards)
            note = found[0]
        elif st.damaged:
            (rows, cols), names = st.damaged[0]
            note = (f" ({len(st.damaged)} damaged block(s), e.g. {', '.join(names)} of the block at chip_width "
                    f"{chip_width[rows.start]:g} mm, spindle_speed {spindle_speed[cols.start]:g} rpm: marked not "
                    "done and recomputed)")
            found.append(note)
        if min(st.chunks[0], edge) != chunk:
            note += f" (the store's chunk {st.chunks[0]} kept; its chunk setting shapes new stores only)"
        return st.done, st.chunks[0], note

    def pending_of(done, chunk_):
        return [(r, c) for r, c in blocks(chip_width.size, spindle_speed.size, chunk_)
                if done is None or not done[r, c].all()]

    stats = {"computed": 0, "steps": 0, "workers": "no workers needed"}
    old = store.root_attrs(path)
    pending = None
    if old.get("complete") is True and old.get("input_key") == key:  # finished before: no cluster needed
        with store.lock(path, what=f" ({what})"):  # another run holds it only to check it: waited for
            done, chunk, note = read_state(chunk)
            pending = pending_of(done, chunk)
            already = int(done.sum())
    if pending is None or pending:
        def make_template():  # the files of template(...) stamped (Context.stamp), made without xarray
            stamped, feed = ctx.stamp_attrs(stage)
            return template_files(variables, chip_width, spindle_speed, chunk, flags=flags, feed=feed,
                                  attrs={**attrs, "chunk": int(chunk), "complete": False, **stamped})

        # A scheduler at cluster.address is reached first (one that does not answer fails before any file,
        # the lock's included, is made); a local cluster cannot fail so, and starts while the kernel loads.
        # A new store's template is written before the first task: written meanwhile, it would take turns
        # with the tasks for the cores (about 0.4 s of CPU, most of it xarray's import of dask.array)
        local = not ctx.cfg.cluster.address
        with contextlib.ExitStack() as running:
            client = None if local else running.enter_context(connect(ctx.cfg, preload=list(preload), echo=ctx.echo))
            regions.enter_lock(running, path, what=f" ({what})")
            done, chunk, note = read_state(chunk)
            pending = pending_of(done, chunk)
            already = 0 if done is None else int(done.sum())
            if pending:
                fresh = done is None
                background = Background(warm=warm)
                if local:
                    client = running.enter_context(connect(ctx.cfg, preload=list(preload), echo=ctx.echo))
                if fresh:
                    write_files(make_template(), path)
                    ctx.record_started(stage, path)  # `list` shows it incomplete if this run is killed
                background.result()
                stats = run_blocks(client, task, problem, chip_width, spindle_speed, pending,
                                   regions.RegionWriter(path, variables), label=f"{stage} {feed_label(ctx.feed)}",
                                   n_total=n_total, already=already, cost=cost, args_of=args_of)
                costs.record_rate(ctx.root, stats["steps"], stats["sweep_s"], stats["n_workers"])
    with store.lock(path, what=f" ({what})"):  # another run of it holds it now only to check the finished blocks
        # the blocks were checked when this run read the store, or written by it since: the done flags suffice
        done_now = state(path, variables, data=False).done
        n_done = int(done_now.sum())
        complete = n_done == n_total
    return {"path": path, "done": done_now, "already": already, "pending": len(pending), "note": note,
            "chunk": chunk, "complete": complete, "n_done": n_done, "n_total": n_total,
            "n_blocks": len(blocks(chip_width.size, spindle_speed.size, chunk)), **stats}


def finish_stage(path, headline: dict) -> None:
    """Consolidate a complete sweep store once, with its headline numbers."""
    from . import store

    with store.lock(path):  # another run holds it only to check or consolidate the finished store: waited for
        if not store.root_attrs(path).get("complete"):
            finish(path, complete=True, headline=json.dumps(headline))
