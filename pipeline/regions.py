"""Stores written region by region on a dask cluster, resumable after any
interruption: the time-domain sweeps (``pipeline/sweep.py``: blocks of
``chunk`` x ``chunk`` cuts of the (chip_width, spindle_speed) grid) and the
studies (``pipeline/study.py``: ``batch`` points of a study's first point dim).

A store has a boolean ``done`` array. A region is one zarr chunk of ``done``
(``regions``: its chunk grid) and one dask task; every other variable written
by regions has ``done``'s dims first (and may have more, whole in each chunk),
chunked like it, so that each region is exactly one chunk of each variable and
region writes never share a chunk.

1. The template (coordinates, attributes, every variable at its fill value,
   no data chunks) is written to a temporary directory with a manifest of its
   files and renamed into place: the store exists whole or not at all
   (``write_template``).
2. As each region's task finishes (``run``: ``distributed.as_completed``, a
   tqdm bar on stderr) the client writes it (``RegionWriter``): zarr encodes
   the chunks of every variable and of ``done`` into memory, then their
   files are written one by one, each atomically, the ``done`` chunk last.
   Every chunk of a finished region is written, also one equal to the fill
   value, and carries a CRC-32C checksum.
3. Resuming, ``state`` checks the store before trusting it: the files of its
   manifest (a damaged ``zarr.json`` is refused, naming it), and every region
   marked done: each variable's chunk file must exist and read back with a
   matching checksum. A damaged region is marked not done and computed again.
   In a finished store (``complete`` in its attributes) a region that is not
   done lost its data: it is damaged too.
4. The metadata are consolidated once at the end and the manifest updated
   (``consolidate``).

Each region's result depends on its own cells only, so a resumed store is
identical to one computed without interruption.
"""
from __future__ import annotations

import itertools
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .store import (DamagedStore, _files, check_file, encode, flush_files, fresh_dir, manifest_entries,
                    manifest_entry, read_manifest, write_manifest, write_text)


#: a variable up to this size is checked by one read of all its chunks, a larger one region by region
WHOLE_READ_BYTES = 64 * 2**20


class Interrupted(KeyboardInterrupt):
    """Ctrl-C while regions are computed: its message says what is done
    (printed once, by the command line)."""


def regions(shape: tuple, chunks: tuple) -> list[tuple[slice, ...]]:
    """Every region (a tuple of slices, one per dim) of an array of ``shape``
    in chunks of ``chunks``, row-major."""
    axes = [[slice(s, min(s + c, n)) for s in range(0, n, c)] for n, c in zip(shape, chunks)]
    return list(itertools.product(*axes))


def size(region) -> int:
    """Cells of a region."""
    return int(np.prod([s.stop - s.start for s in region]))


def chunk_file(name: str, region, chunks: tuple, ndim: int) -> str:
    """The chunk file (relative path) of variable ``name`` (``ndim`` dims) that
    holds ``region`` (its trailing dims, beyond ``done``'s, are one chunk)."""
    index = [s.start // c for s, c in zip(region, chunks)] + [0] * (ndim - len(region))
    return f"{name}/c/" + "/".join(map(str, index))


# ---------------------------------------------------------------------------
# the store
# ---------------------------------------------------------------------------
def write_template(ds, path: Path, chunks: dict, *, entries=None, **manifest) -> None:
    """The template, written atomically: ``ds`` (coordinates, attributes,
    every variable at its fill value) with the checksummed codecs and the zarr
    ``chunks`` of each variable named, floats filled with NaN and integers with
    -1 (the zarr fill value itself: a cell not computed reads -1). zarr writes
    no chunk equal to the fill value, so this writes the metadata and the
    coordinates. Its manifest records those files (they never change until
    ``consolidate``), marked with ``manifest``; ``entries(tmp, files) -> {path:
    entry}``: the entries instead, from the files of the temporary store."""
    write_files(path, encode(ds, template_encoding(ds, chunks), consolidated=False),  # to_zarr's bytes
                entries=entries, **manifest)


def write_files(path: Path, data: dict, *, entries=None, **manifest) -> None:
    """A template's files ``data`` ({relative path: bytes}: ``store.encode``'s
    or ``store.encode_arrays``') written atomically as the store ``path``, with
    their manifest (``write_template``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = fresh_dir(path, "tmp")
    files = []
    for rel, blob in data.items():
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp / rel).write_bytes(blob)
        files.append(tmp / rel)
    write_manifest(tmp, {rel: manifest_entry(blob) for rel, blob in data.items()} if entries is None
                   else entries(tmp, files), **manifest)
    # every file the manifest records (``entries`` may write more: a study's done chunks) on the disk before the
    # folder is renamed into place: one a power cut emptied would make the whole store refused by its manifest
    flush_files(_files(tmp))
    tmp.rename(path)


def template_encoding(ds, chunks: dict) -> dict:
    """The encoding a template adds to the checksummed codecs: the zarr
    ``chunks`` of each variable named, the fill value NaN for floats and -1
    for integers."""
    enc = {}
    for name, shape in chunks.items():
        enc[name] = {"chunks": tuple(shape)}
        if ds[name].dtype.kind == "f":
            enc[name]["_FillValue"] = np.nan
        elif ds[name].dtype.kind in "iu":
            enc[name]["fill_value"] = -1
    return enc


@dataclass
class RegionState:
    """What an existing store holds: its attributes, ``done`` per cell, the
    chunks of ``done``, the regions found damaged (already marked not done),
    and ``whole``: finished, with a manifest of every file."""
    attrs: dict
    done: np.ndarray
    chunks: tuple
    damaged: list = field(default_factory=list)  # [(region, [variables])]
    whole: bool = False
    ndims: dict = field(default_factory=dict)  # dims of each variable (done's and more)

    def damaged_file(self) -> str:
        """The chunk file (relative path) of the first damaged region."""
        region, names = self.damaged[0]
        return chunk_file(names[0], region, self.chunks, self.ndims.get(names[0], len(region)))


def data_variables(group) -> list[str]:
    """The variables written by regions of a sweep: every array shaped and
    chunked like ``done`` (but ``done``)."""
    done = group["done"]
    return sorted(name for name, arr in group.arrays()
                  if name != "done" and arr.shape == done.shape and arr.chunks == done.chunks)


def point_variables(group) -> list[str]:
    """The variables written by regions of a study (point by point): every array whose
    leading dims are shaped and chunked like ``done``, its trailing ones one chunk (but ``done``
    and the points' coordinates, written with the template: one equal to its fill value, as a
    single sample's 0, has no chunk file)."""
    done = group["done"]
    nd = len(done.shape)
    dims = set(done.metadata.dimension_names or ())
    return sorted(name for name, arr in group.arrays()
                  if name != "done" and name not in dims and tuple(arr.shape[:nd]) == tuple(done.shape)
                  and tuple(arr.chunks[:nd]) == tuple(done.chunks) and tuple(arr.chunks[nd:]) == tuple(arr.shape[nd:]))


def state(path: Path, variables=None, *, repair: bool = True, data: bool = True) -> RegionState:
    """Check an existing store and read its state (the module docstring, step
    3): ``DamagedStore`` for damaged metadata or coordinates (any file of the
    manifest); the regions found damaged come back not done (``repair``: and
    are marked so in the store, else only reported). ``variables``: those
    written by regions (None: ``data_variables``). ``data=False``: the
    manifest and the done flags only, no data chunk read (for a store this
    process has just written under its lock, or a finished one whose manifest
    covers every file)."""
    import zarr

    path = Path(path)
    man = read_manifest(path)
    for rel, entry in sorted(man["files"].items()):
        check_file(path, rel, entry)
    whole = bool(man.get("whole"))
    try:
        group = zarr.open_group(str(path), mode="r", zarr_format=3)
        done_arr = group["done"]
        chunks = tuple(int(c) for c in done_arr.chunks)
        names = data_variables(group) if variables is None else [n for n in variables if n in group]
        arrays = {name: group[name] for name in names}
    except (ValueError, KeyError, OSError) as exc:
        raise DamagedStore(path, "zarr.json", f"cannot be opened ({type(exc).__name__}: {exc})") from None
    done = np.zeros(tuple(int(n) for n in done_arr.shape), dtype=bool)
    every = regions(done.shape, chunks)
    damaged = []
    for region in every:
        try:
            done[region] = np.asarray(done_arr[region], dtype=bool)
        except Exception:  # noqa: BLE001 - a damaged done chunk: its region is not done
            damaged.append((region, ["done"]))
    ndims = {"done": done_arr.ndim, **{name: arrays[name].ndim for name in names}}
    if not data or whole:
        return RegionState(dict(group.attrs), done, chunks, damaged, whole, ndims)

    def missing(region, names_):
        return [n for n in names_ if not (path / chunk_file(n, region, chunks, ndims[n])).is_file()]

    if group.attrs.get("complete") is True:  # finished: every region was done, so one that is not lost its data
        seen = {tuple(s.start for s in r) for r, _ in damaged}  # (its chunk files gone, or marked not done by
        for region in every:                                     # a reader that found them damaged)
            if tuple(s.start for s in region) not in seen and not done[region].all():
                damaged.append((region, missing(region, ("done", *names)) or ["done"]))
    readable = set()  # variables whose every chunk decodes with a matching checksum (one read each,
    for name in names:  # of those small enough to read whole: a large study's are read region by region)
        if arrays[name].nbytes > WHOLE_READ_BYTES:
            continue
        try:
            arrays[name][...]
            readable.add(name)
        except Exception:  # noqa: BLE001 - some chunk is damaged: found region by region below
            pass
    for region in every:
        if not done[region].any():
            continue
        bad = missing(region, (*names, "done"))
        if not bad:
            for name in names:
                if name in readable:
                    continue
                try:
                    arrays[name][region]
                except Exception:  # noqa: BLE001 - checksum mismatch or undecodable chunk
                    bad.append(name)
        if bad or not done[region].all():
            damaged.append((region, bad or ["done"]))
            done[region] = False
    if damaged and repair:  # written as a region's chunks are (RegionWriter): never zarr's own unflushed
        writer = RegionWriter(path, ())  # ``<chunk>.<uuid>.partial``, which a killed write leaves where a study's
        for region, _ in damaged:        # manifest refuses an unlisted file; flushed where the manifest lists it
            writer.mark_not_done(region)
    return RegionState(dict(group.attrs), done, chunks, damaged, whole, ndims)


class RegionWriter:
    """Writes finished regions into the store: the chunks of every variable,
    then the region's ``done`` chunk, so a cell is never marked done without
    its data. Every chunk is written, also one equal to the fill value. A
    result's arrays may have the region's cells flattened (a study's points):
    they are reshaped to the region.

    zarr encodes the chunks, with the store's own metadata, into memory (a
    ``MemoryStore`` holding a copy of the arrays' ``zarr.json``), all in one
    trip to its event loop; the chunk files are then written here, each
    atomically (a temporary file, then a rename), the ``done`` chunk last. The
    bytes are those zarr writes to the store itself (tests/test_integrity.py
    compares them): what is saved is zarr's round trips through its thread
    pool for each file, a third to a half of the client's CPU per region
    (``benchmarks/bench_writes.py``), which takes turns with the tasks'
    threads for the cores. The chunk files are not flushed to the disk
    before their rename (``store.write_text(durable=False)``): each carries
    its CRC-32C, so one a power cut left empty or partial is found damaged
    (``state``) and its region computed again; but those the store's
    manifest records (a study's ``done`` chunks) are, since the manifest
    check would refuse the whole store instead."""

    def __init__(self, path: Path, variables):
        import zarr
        from zarr.core.buffer import default_buffer_prototype
        from zarr.storage import MemoryStore

        self.path = Path(path)
        self.names = list(variables)
        self.held: dict = {}
        buffer = default_buffer_prototype().buffer
        for name in ("", *self.names, "done"):  # the metadata the chunks are encoded with
            key = f"{name}/zarr.json" if name else "zarr.json"
            self.held[key] = buffer.from_bytes((self.path / key).read_bytes())
        self.metadata = set(self.held)
        # the chunk files the manifest records (a study's done chunks, with their two legal contents): a power cut
        # that empties one of those makes the whole store refused by its manifest check, so they are flushed
        self.listed = {rel for rel in read_manifest(self.path)["files"] if "/c/" in rel}
        group = zarr.open_group(MemoryStore(self.held), mode="r+", zarr_format=3)
        self.arrays = {name: group[name].with_config({"write_empty_chunks": True}) for name in (*self.names, "done")}
        self.chunks = tuple(self.arrays["done"].chunks)
        for name in self.names:
            if tuple(self.arrays[name].chunks[:len(self.chunks)]) != self.chunks:
                raise RuntimeError(f"{path}/{name}: zarr chunks {self.arrays[name].chunks}, expected "
                                   f"{self.chunks} first, like done")

    def write(self, res: dict, region) -> None:
        """Write the result ``res`` of ``region`` (one chunk of ``done``): its variables' chunks, then
        ``done`` true."""
        lead = self._lead(region)
        values = {name: self._shaped(name, res[name], lead) for name in self.names}
        values["done"] = np.ones(lead, dtype=bool)
        self._write(values, region)

    def mark_not_done(self, region) -> None:
        """Mark ``region`` not done (``state``'s repair of a damaged region): its ``done`` chunk all
        false, written as ``write`` writes chunks; its data chunks are left, to be computed again."""
        self._write({"done": np.zeros(self._lead(region), dtype=bool)}, region)

    def _lead(self, region) -> tuple:
        """The shape of ``region``, refused unless it is one chunk of ``done``."""
        shape = self.arrays["done"].shape
        if any(s.start % c or s.stop != min(s.start + c, n) for s, c, n in zip(region, self.chunks, shape)):
            raise ValueError(f"region {region} is not one chunk of the chunks {self.chunks} (a region is "
                             "written whole: its chunks are encoded from the region alone)")
        return tuple(s.stop - s.start for s in region)

    def _write(self, values: dict, region) -> None:
        """Encode ``values`` (by variable) of ``region`` into memory, then write their chunk files,
        ``done``'s last."""
        import asyncio

        from zarr.core.sync import sync

        async def encode():
            await asyncio.gather(*(self.arrays[name].async_array.setitem(region, value)
                                   for name, value in values.items()))

        for key in [k for k in self.held if k not in self.metadata]:  # what a failed write left
            del self.held[key]
        sync(encode())
        chunks = [key for key in self.held if key not in self.metadata]
        for key in sorted(chunks, key=lambda k: (k.startswith("done/"), k)):  # the done chunk last
            # checksummed chunks, checked at every read: renamed into place without a flush to the disk
            write_text(self.path / key, self.held.pop(key).to_bytes(), durable=key in self.listed)

    def _shaped(self, name: str, value, lead: tuple) -> np.ndarray:
        """``value`` in the region's shape: as it is, or with the region's cells
        flattened into its first dim (a study's points); any other shape (a
        block transposed, a point missing) is refused, never reshaped."""
        v = np.asarray(value)
        shape = lead + tuple(self.arrays[name].shape[len(lead):])
        if v.shape == shape:
            return v
        if v.ndim == len(shape) - len(lead) + 1 and v.shape == (int(np.prod(lead)), *shape[len(lead):]):
            return v.reshape(shape)
        raise ValueError(f"{name}: a result of shape {v.shape} for a region of shape {shape}")


def enter_lock(stack, path: Path, *, what: str = "") -> None:
    """Take the lock of the region store ``path`` (a sweep, a study) into
    ``stack`` to compute its regions: refused at once (``StoreBusy``) while
    another run holds it and regions are still to do (it is computing them:
    one computation per store at a time), but waited for when every region is
    done (``all_done``): the other run then holds it only for a moment, to
    check the regions or to consolidate the store, and this run finds nothing
    left to compute."""
    from . import store

    try:
        stack.enter_context(store.lock(path, wait=0, what=what))
    except store.StoreBusy:
        if not all_done(path):
            raise
        stack.enter_context(store.lock(path, what=what))


def all_done(path: Path) -> bool:
    """Every ``done`` flag of the region store ``path`` is set, read without its
    lock (each chunk file is replaced whole by a rename, so each reads as it
    was before or after its region's write; False when it cannot be read)."""
    import zarr

    try:
        return bool(np.all(np.asarray(zarr.open_array(str(Path(path) / "done"), mode="r", zarr_format=3)[...])))
    except Exception:  # noqa: BLE001 - missing, being made, damaged: not known to be done
        return False


def consolidate(path: Path, **attrs) -> None:
    """Set root attributes and consolidate the metadata, without a moment where
    the root ``zarr.json`` disagrees with the manifest: the new root file is
    made on a copy of the metadata (``<name>.meta-<random>``), the manifest
    first allows the old and the new root file, the new one replaces the old
    with a rename, then the manifest records the metadata as they are now (its
    other entries, the coordinates and what a study records of its ``done``
    chunks, as before)."""
    import zarr

    path = Path(path)
    tmp = fresh_dir(path, "meta")
    try:
        for meta in path.rglob("zarr.json"):
            target = tmp / meta.relative_to(path)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(meta, target)
        group = zarr.open_group(str(tmp), mode="r+", zarr_format=3)
        if attrs:
            group.attrs.update(attrs)
        zarr.consolidate_metadata(str(tmp))
        new_root = (tmp / "zarr.json").read_bytes()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    man = read_manifest(path)
    extra = {k: v for k, v in man.items() if k not in ("files", "format")}
    entries = man["files"]
    old_root = entries.get("zarr.json")
    entries["zarr.json"] = [old_root, manifest_entry(new_root)] if old_root else manifest_entry(new_root)
    write_manifest(path, entries, **extra)
    write_text(path / "zarr.json", new_root)
    kept = {rel: entry for rel, entry in entries.items() if not rel.endswith("zarr.json")}
    write_manifest(path, {**kept, **manifest_entries(path, list(path.rglob("zarr.json")))}, **extra)


# ---------------------------------------------------------------------------
# the cluster loop
# ---------------------------------------------------------------------------
def run(client, submit, pending: list, writer: RegionWriter, *, label: str, unit: str, cells=size,
        total: int | None = None, already: int = 0, counts=("steps",)) -> dict:
    """Submit every pending region (``submit(region, priority) -> future``;
    the first region first) and write each result as it arrives, with a
    progress bar of ``unit`` (``cells(region)`` per region; ``total`` and
    ``already``: the bar's whole and what was done before). Ctrl-C stops the
    cluster quietly and raises ``Interrupted`` saying what is done and kept.
    Returns what was computed, the sums of the results' ``counts``, the
    workers and the seconds."""
    from distributed import as_completed
    from tqdm import tqdm

    from .cluster import describe, quiet_shutdown

    t_go = time.perf_counter()
    futures = {submit(region, len(pending) - rank): region for rank, region in enumerate(pending)}
    total = sum(cells(r) for r in pending) + already if total is None else total
    out = {"computed": 0, **{k: 0 for k in counts}}
    bar = tqdm(total=total, initial=already, unit=unit, desc=label, file=sys.stderr, mininterval=0.5,
               dynamic_ncols=True)
    try:
        for fut, res in as_completed(futures, loop=client.loop, with_results=True):
            region = futures.pop(fut)
            writer.write(res, region)
            n = cells(region)
            out["computed"] += n
            for k in counts:
                out[k] += int(res.get(k, 0))
            bar.update(n)
    except KeyboardInterrupt:
        bar.close()
        quiet_shutdown()
        raise Interrupted(f"interrupted: {already + out['computed']} of {total} {unit}s are done and kept; rerun "
                          "the same command to compute the rest") from None
    finally:
        bar.close()
    return {**out, "workers": describe(client),
            "n_workers": sum(client.nthreads().values()),  # the threads that run tasks, over all workers
            "sweep_s": time.perf_counter() - t_go}
