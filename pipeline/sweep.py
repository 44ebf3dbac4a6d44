"""Sweeps over a (chip_width, spindle_speed) grid on a dask cluster, written
block by block into a zarr store that resumes after any interruption.

Blocks, regions, resume
-----------------------
The grid is cut into blocks of ``chunk`` x ``chunk`` cuts. A block is one
task on the cluster (``pipeline.cluster.connect``) and exactly one zarr chunk
of every variable, so region writes never share a chunk.

1. A new store's template (coordinates, attributes, every variable with fill
   values, no data chunks) is written to a temporary directory with a
   manifest of its metadata files and renamed into place: the store exists
   whole or not at all.
2. As each block finishes (``distributed.as_completed``, tqdm bar on stderr)
   the client writes it to its region of the zarr arrays, the data first and
   then, in a separate write, its ``done`` cells. Every chunk of a finished
   block is written, also one equal to the fill value (``write_empty_chunks``),
   and carries a CRC-32C checksum.
3. Resuming, ``state`` checks the store before trusting it: the metadata
   and coordinates against the manifest (a damaged ``zarr.json`` is refused,
   naming it), and
   every block marked done: each variable's chunk file must exist and read
   back with a matching checksum. A damaged block is marked not done and
   computed again.
4. Metadata are consolidated once at the end and the manifest updated
   (it keeps the coordinates' entries and the ``sweep`` mark, by which
   ``store.verify``, e.g. in ``pipeline.load``, checks the done blocks too).

The tasks run ``task(problem, chip_widths_mm, speeds_rpm) -> dict`` of 2-D
arrays; each cut's result depends on its own (n, b) only, so a resumed sweep
is identical to an uninterrupted one.
"""
from __future__ import annotations

import contextlib
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

DIMS = ("chip_width", "spindle_speed")
DONE = ("bool", "1", "the cut is computed and its values are written (elsewhere the variables hold "
                     "their fill values: NaN, False)")


def blocks(n_rows: int, n_cols: int, chunk: int) -> list[tuple[slice, slice]]:
    """(chip_width slice, spindle_speed slice) of every block, row-major."""
    return [(slice(r, min(r + chunk, n_rows)), slice(c, min(c + chunk, n_cols)))
            for r in range(0, n_rows, chunk) for c in range(0, n_cols, chunk)]


def template(variables: dict, chip_width, spindle_speed):
    """The store's dataset before any cut: fill values and coordinates
    (``variables``: name -> (dtype, units, long_name); ``done`` is added)."""
    import xarray as xr

    from .store import variable

    shape = (chip_width.size, spindle_speed.size)
    data = {}
    for name, (dtype, units, long_name) in {**variables, "done": DONE}.items():
        fill = np.nan if dtype == "f8" else (-1 if dtype.startswith("i") else False)
        data[name] = variable(DIMS, np.full(shape, fill, dtype=dtype), units, long_name)
    return xr.Dataset(data, coords={
        "chip_width": variable(("chip_width",), chip_width, "mm", "chip width"),
        "spindle_speed": variable(("spindle_speed",), spindle_speed, "rpm", "spindle speed"),
    })


def write_template(ds, path: Path, chunk: int) -> None:
    """Write the template (metadata, coordinates, fill values) atomically
    (``store.write_template``): every data variable in chunks of ``chunk`` x
    ``chunk`` cuts, its manifest marked ``sweep``, a store whose data chunks
    are checked block by block (``state``, ``store.verify``)."""
    from .store import write_template as write

    write(ds, Path(path), {name: (chunk, chunk) for name in ds.data_vars}, sweep=True)


def _chunk_file(path: Path, name: str, i: int, j: int) -> Path:
    return path / name / "c" / str(i) / str(j)


class SweepState:
    """What an existing sweep store holds: attributes, ``done`` per cut, chunk,
    and the blocks found damaged (already marked not done)."""

    def __init__(self, attrs, done, chunk, damaged):
        self.attrs, self.done, self.chunk, self.damaged = attrs, done, chunk, damaged


def data_variables(group) -> list[str]:
    """The variables of a sweep store written block by block: every array
    shaped and chunked like ``done`` (but ``done``)."""
    done = group["done"]
    return sorted(name for name, arr in group.arrays()
                  if name != "done" and arr.shape == done.shape and arr.chunks == done.chunks)


def damaged_file(st: SweepState) -> str:
    """The chunk file (relative path) of the first damaged block of ``st``."""
    (rows, cols), names = st.damaged[0]
    return f"{names[0]}/c/{rows.start // st.chunk}/{cols.start // st.chunk}"


def state(path: Path, variables, *, repair: bool = True, data: bool = True) -> SweepState:
    """Check an existing sweep store and read its state (see the module
    docstring, step 3); ``repair``: mark the damaged blocks not done in the
    store (else only report them). Raises ``DamagedStore`` for damaged
    metadata or coordinates. ``variables``: the data variables (None: every
    array shaped like ``done``). ``data=False``: the metadata and the done
    flags only, no data chunk read (for a store this process has just written
    under its lock)."""
    import zarr

    from .store import DamagedStore, check_file, read_manifest

    path = Path(path)
    man = read_manifest(path)
    for rel, entry in man["files"].items():  # metadata and coordinates (data chunks: below, by block)
        check_file(path, rel, entry)
    try:
        group = zarr.open_group(str(path), mode="r", zarr_format=3)
        done_arr = group["done"]
        chunk = int(done_arr.chunks[0])
        n_rows, n_cols = (int(x) for x in done_arr.shape)
        if variables is None:
            variables = data_variables(group)
    except (ValueError, KeyError, OSError) as exc:
        raise DamagedStore(path, "zarr.json", f"cannot be opened ({type(exc).__name__}: {exc})") from None
    done = np.zeros((n_rows, n_cols), dtype=bool)
    unreadable = []
    for rows, cols in blocks(n_rows, n_cols, chunk):
        try:
            done[rows, cols] = np.asarray(done_arr[rows, cols], dtype=bool)
        except Exception:  # noqa: BLE001 - a damaged done chunk: its block is not done
            unreadable.append(((rows, cols), ["done"]))
    damaged = list(unreadable)
    if not data:
        return SweepState(dict(group.attrs), done, chunk, damaged)
    if group.attrs.get("complete") is True:  # finished: every block was done, so one that is not lost its data
        seen = {(r.start, c.start) for (r, c), _ in damaged}  # (its chunk files gone, or marked not done by a
        for rows, cols in blocks(n_rows, n_cols, chunk):     # reader that found them damaged)
            if (rows.start, cols.start) not in seen and not done[rows, cols].all():
                i, j = rows.start // chunk, cols.start // chunk
                lost = [name for name in ("done", *variables) if not _chunk_file(path, name, i, j).is_file()]
                damaged.append(((rows, cols), lost or ["done"]))
    whole = set()  # variables whose every chunk decodes with a matching checksum (one read each)
    for name in variables:
        try:
            group[name][...]
            whole.add(name)
        except Exception:  # noqa: BLE001 - some chunk is damaged: found block by block below
            pass
    for rows, cols in blocks(n_rows, n_cols, chunk):
        if not done[rows, cols].any():
            continue
        i, j = rows.start // chunk, cols.start // chunk
        bad = [name for name in (*variables, "done") if not _chunk_file(path, name, i, j).is_file()]
        if not bad:
            for name in variables:
                if name in whole:
                    continue
                try:
                    group[name][rows, cols]
                except Exception:  # noqa: BLE001 - checksum mismatch or undecodable chunk
                    bad.append(name)
        if bad or not done[rows, cols].all():
            damaged.append(((rows, cols), bad or ["done"]))
            done[rows, cols] = False
    if damaged and repair:
        g = zarr.open_group(str(path), mode="r+", zarr_format=3)
        arr = g["done"].with_config({"write_empty_chunks": True})
        for (rows, cols), _ in damaged:
            arr[rows, cols] = np.zeros((rows.stop - rows.start, cols.stop - cols.start), dtype=bool)
    return SweepState(dict(group.attrs), done, chunk, damaged)


class BlockWriter:
    """Region writes of finished blocks into the store's zarr arrays (opened once).

    Each block is one zarr chunk of every variable (its start is a multiple of
    the chunk), so writes never share a chunk. The data variables are written
    first, then the block's ``done`` cells: a cut is never marked done without
    its data (zarr's local store writes each chunk file atomically). Every
    chunk is written, also one equal to the fill value."""

    def __init__(self, path: Path, variables, chunk: int):
        import zarr

        group = zarr.open_group(str(path), mode="r+", zarr_format=3)
        self.names = list(variables)
        self.arrays = {name: group[name].with_config({"write_empty_chunks": True}) for name in (*variables, "done")}
        self.chunk = chunk
        for name, arr in self.arrays.items():
            if tuple(arr.chunks) != (chunk, chunk):
                raise RuntimeError(f"{path}/{name}: zarr chunks {arr.chunks}, expected ({chunk}, {chunk})")

    def write(self, res: dict, rows: slice, cols: slice) -> None:
        """The block's chunks of every data variable at once (one trip to zarr's
        event loop: half the time of one region write after another, and the
        main thread's writes compete with the sweep's threads for the cores),
        then its ``done`` chunk."""
        import asyncio

        from zarr.core.sync import sync

        if rows.start % self.chunk or cols.start % self.chunk:
            raise ValueError(f"block {rows}, {cols} is not aligned to the chunk {self.chunk}")
        sel = (rows, cols)

        async def data():
            await asyncio.gather(*(self.arrays[name].async_array.setitem(sel, np.asarray(res[name]))
                                   for name in self.names))

        sync(data())
        shape = (rows.stop - rows.start, cols.stop - cols.start)
        self.arrays["done"][sel] = np.ones(shape, dtype=bool)  # after the data


def finish(path: Path, **attrs) -> None:
    """Set attributes and consolidate the metadata, once, at the end
    (``store.consolidate``)."""
    from .store import consolidate

    consolidate(path, **attrs)


def read(path: Path, name: str) -> np.ndarray:
    import zarr

    return np.asarray(zarr.open_array(str(path / name), mode="r", zarr_format=3)[...])


# ---------------------------------------------------------------------------
# the cluster loop
# ---------------------------------------------------------------------------
class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a sweep: its message says what is done (printed once, by the
    command line)."""


class Background:
    """Work of this process while the cluster starts: ``warm()`` loads (or
    compiles) the kernels once, so that the workers load them from the cache
    and never compile them; ``prepare()`` builds what the first write needs
    (its result is ``result()``)."""

    def __init__(self, warm=None, prepare=None):
        self.box: dict = {}

        def work(name, fn):
            try:
                self.box[name] = fn()
            except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
                self.box.setdefault("error", exc)

        # two threads: loading the kernel holds the GIL for most of its time, a write mostly waits on files
        self.threads = [(name, threading.Thread(target=work, args=(name, fn), daemon=True))
                        for name, fn in (("warmed", warm), ("prepared", prepare)) if fn is not None]
        for _, t in self.threads:
            t.start()

    def join(self, name: str | None = None) -> None:
        """Wait for the work ``name`` ("warmed", "prepared"; None: both)."""
        for t_name, t in self.threads:
            if name is None or t_name == name:
                t.join()

    def result(self):
        self.join()
        if "error" in self.box:
            raise self.box["error"]
        return self.box.get("prepared")


def run_blocks(client, task, problem, chip_width, spindle_speed, pending, writer, *, label: str,
               n_total: int, already: int, cost=None, args_of=None) -> dict:
    """Run ``task(problem, chip_widths, speeds, *args_of(rows, cols))`` on the
    pending blocks on ``client`` and ``writer.write`` each as it arrives (most
    expensive first)."""
    from distributed import as_completed
    from tqdm import tqdm

    from .cluster import describe

    if cost is not None:
        pending = sorted(pending, key=lambda rc: -cost(*rc))
    computed = steps = 0
    t_go = time.perf_counter()
    futures = {}
    for rank, (rows, cols) in enumerate(pending):
        extra = args_of(rows, cols) if args_of is not None else ()
        fut = client.submit(task, problem, chip_width[rows], spindle_speed[cols], *extra, retries=1, pure=False,
                            priority=len(pending) - rank)
        futures[fut] = (rows, cols)
    bar = tqdm(total=n_total, initial=already, unit="cut", desc=label, file=sys.stderr, mininterval=0.5,
               dynamic_ncols=True)
    try:
        for fut, res in as_completed(futures, loop=client.loop, with_results=True):
            rows, cols = futures.pop(fut)
            writer.write(res, rows, cols)
            n = (rows.stop - rows.start) * (cols.stop - cols.start)
            computed += n
            steps += int(res.get("steps", 0))
            bar.update(n)
    except KeyboardInterrupt:
        bar.close()
        from .cluster import quiet_shutdown

        quiet_shutdown()
        raise Interrupted(f"interrupted: {already + computed} of {n_total} cuts are done and kept; rerun the "
                          "same command to compute the rest") from None
    finally:
        bar.close()
    return {"computed": computed, "steps": steps, "workers": describe(client),
            "n_workers": sum(client.nthreads().values()),  # the threads that run tasks, over all workers
            "sweep_s": time.perf_counter() - t_go}


# ---------------------------------------------------------------------------
# a sweep stage, resumable
# ---------------------------------------------------------------------------
def root_attrs(path) -> dict:
    try:
        return json.loads((Path(path) / "zarr.json").read_text()).get("attributes", {})
    except (OSError, ValueError):
        return {}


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
        if st.chunk != chunk:
            note += f" (the store's chunk {st.chunk} kept; its chunk setting shapes new stores only)"
        return st.done, st.chunk, note

    def pending_of(done, chunk_):
        return [(r, c) for r, c in blocks(chip_width.size, spindle_speed.size, chunk_)
                if done is None or not done[r, c].all()]

    stats = {"computed": 0, "steps": 0, "workers": "no workers needed"}
    old = root_attrs(path)
    pending = None
    if old.get("complete") is True and old.get("input_key") == key:  # finished before: no cluster needed
        with store.lock(path, wait=0, what=f" ({what})"):
            done, chunk, note = read_state(chunk)
            pending = pending_of(done, chunk)
            already = int(done.sum())
    if pending is None or pending:
        def make_template():
            ds = template(variables, chip_width, spindle_speed)
            ds.attrs.update({**attrs, "chunk": int(chunk), "complete": False})
            for name, (values, meanings) in (flags or {}).items():
                ds[name].attrs.update({"flag_values": values, "flag_meanings": meanings})
            return ctx.stamp(ds, stage)

        # A scheduler at cluster.address is reached first (one that does not answer fails before any file,
        # the lock's included, is made); a local cluster cannot fail so, and starts while the kernel loads
        # and the template is written (under the lock, in the background)
        local = not ctx.cfg.cluster.address
        with contextlib.ExitStack() as running:
            client = None if local else running.enter_context(connect(ctx.cfg, preload=list(preload)))
            running.enter_context(store.lock(path, wait=0, what=f" ({what})"))
            done, chunk, note = read_state(chunk)
            pending = pending_of(done, chunk)
            already = 0 if done is None else int(done.sum())
            if pending:
                fresh = done is None
                background = Background(warm=warm, prepare=(lambda: write_template(make_template(), path, chunk))
                                        if fresh else None)
                try:
                    if local:
                        client = running.enter_context(connect(ctx.cfg, preload=list(preload)))
                finally:
                    background.join("prepared")  # never let go of the lock with the template being written
                background.result()
                stats = run_blocks(client, task, problem, chip_width, spindle_speed, pending,
                                   BlockWriter(path, variables, chunk), label=f"{stage} {feed_label(ctx.feed)}",
                                   n_total=n_total, already=already, cost=cost, args_of=args_of)
                costs.record_rate(ctx.root, stats["steps"], stats["sweep_s"], stats["n_workers"])
    with store.lock(path, wait=0, what=f" ({what})"):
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

    with store.lock(path, wait=0):
        if not root_attrs(path).get("complete"):
            finish(path, complete=True, headline=json.dumps(headline))
