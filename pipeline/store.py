"""Store I/O: datasets that can prove they are whole, written atomically,
guarded by locks.

Integrity
---------
Every array chunk carries a CRC-32C checksum (zarr's ``crc32c`` codec after
``zstd``): a flipped bit makes the read fail instead of returning another
number. Every store written whole (``write_atomic``) carries
``manifest.json``: the size and BLAKE2b hash of every file it consists of,
written last. ``verify`` checks the manifest: a deleted chunk (which zarr would
silently read as the fill value), a truncated or garbage ``zarr.json`` and a
flipped bit anywhere are each reported as ``DamagedStore`` naming the store
and the file. The time-domain sweep, written region by region, keeps a
manifest of its metadata and coordinates and writes every chunk of a
finished block (``write_empty_chunks``), so that its stage (and ``verify``)
can check the blocks it marked done (``pipeline/sweep.py``). Every dataset is
opened through ``open_zarr`` (``CheckedStore``), which checks each chunk's
CRC-32C as zarr reads it: a chunk damaged after the store was verified (read
at a later ``.load()`` of a lazy dataset) raises ``DamagedStore`` naming the
store, the chunk and the variable, not zarr's bare checksum error.

Atomic writes
-------------
A store is written to ``<name>.tmp-<random>`` beside its target and moved into
place with renames (the old one to ``<name>.old-<random>`` first, removed last;
unpredictable names, so nothing planted there is followed),
so a store exists whole or not at all under its real name. Small files
(JSON, HTML) are written to a temporary file and renamed (``write_text``).

Locks
-----
``lock(path)`` holds ``<path>.lock`` (``filelock``: flock on POSIX, msvcrt on
Windows; a symlink there is refused; the lock file stays in place on release,
so that every waiter locks the same inode) while a
store is checked, computed and written; a reader that must not see a store
swapped under it loads it eagerly under the same lock. Leftovers of a writer
that died between its renames are cleaned up under the lock (``recover``).
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# zarr 3 warns on every consolidated write that consolidation is not yet in the
# v3 spec; the stores are read by this package and xarray, which support it
warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")
# ... and that manifest.json (ours, beside the zarr metadata) is not a zarr node
warnings.filterwarnings("ignore", message="Object at manifest.json is not recognized")

MANIFEST = "manifest.json"
#: 2: files hashed with BLAKE2b (a chunk ends with its own CRC-32C, so the CRC-32C of a whole
#: chunk file is the same constant for every intact chunk and cannot tell two chunks apart)
MANIFEST_FORMAT = 2


class DamagedStore(RuntimeError):
    """A store that cannot prove it is whole (names the store and the file)."""

    def __init__(self, path, file: str, reason: str):
        self.path, self.file, self.reason = Path(path), file, reason
        self.where = str(path)  # as given: a URL (s3://...) would lose a slash as a Path
        super().__init__(f"{path} is damaged: {file}: {reason}")

    def __reduce__(self):  # raised in a dask worker (a lazy dataset computed on a cluster): pickled whole
        return type(self), (self.where, self.file, self.reason)


class StoreBusy(RuntimeError):
    """Another run holds the lock of a store."""


class IncompleteStore(RuntimeError):
    """A store whose run has not finished (``complete`` false): opened only on request."""


# ---------------------------------------------------------------------------
# datasets
# ---------------------------------------------------------------------------
def variable(dims, data, units: str, long_name: str, **attrs):
    import xarray as xr

    return xr.Variable(dims, np.asarray(data), attrs={"units": units, "long_name": long_name, **attrs})


def checksummed_codecs() -> list:
    """The compressors of every stored array: zstd, then a CRC-32C checksum per
    chunk."""
    from zarr.codecs import Crc32cCodec, ZstdCodec

    return [ZstdCodec(level=0), Crc32cCodec()]


def checksummed_encoding(ds) -> dict:
    """zarr encoding of every numeric or boolean variable: ``checksummed_codecs``."""
    return {name: {"compressors": checksummed_codecs()} for name in ds.variables
            if ds[name].dtype.kind in "biuf"}


def file_hash(data: bytes) -> str:
    """The manifest's hash of a file's bytes (BLAKE2b, 64 bits)."""
    import hashlib

    return hashlib.blake2b(data, digest_size=8).hexdigest()


def manifest_entry(data: bytes) -> list:
    """The manifest's entry of a file: ``[size, hash]`` of its bytes."""
    return [len(data), file_hash(data)]


def _files(path: Path) -> list[Path]:
    """The files of a store: all but its manifest and the temporary files of
    killed writes (``is_temporary``: zarr never reads one, and a manifest that
    listed one would call the store damaged once it is cleaned up)."""
    return sorted(p for p in path.rglob("*") if p.is_file() and p.name != MANIFEST and not is_temporary(p.name))


def manifest_entries(path: Path, files=None) -> dict:
    """{relative path: [size, hash]} of the files of a store."""
    path = Path(path)
    return {p.relative_to(path).as_posix(): manifest_entry(p.read_bytes())
            for p in (_files(path) if files is None else files)}


def write_manifest(path: Path, entries: dict | None = None, **extra) -> None:
    entries = manifest_entries(path) if entries is None else entries
    write_text(Path(path) / MANIFEST, json.dumps({"format": MANIFEST_FORMAT, "files": entries, **extra},
                                                 sort_keys=True))


def read_manifest(path: Path) -> dict:
    path = Path(path)
    try:
        man = json.loads((path / MANIFEST).read_text())
        if not isinstance(man, dict) or not isinstance(man.get("files"), dict):
            raise ValueError("no file list")
        if man.get("format") != MANIFEST_FORMAT:
            raise DamagedStore(path, MANIFEST, f"format {man.get('format')!r}, written by another version of "
                                               f"the pipeline (this one reads format {MANIFEST_FORMAT})")
    except FileNotFoundError:
        raise DamagedStore(path, MANIFEST, "missing: the store was not written completely, or by an older "
                                           "version of the pipeline") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise DamagedStore(path, MANIFEST, f"unreadable ({exc})") from None
    return man


def verify(path: Path, *, only: list[str] | None = None) -> dict:
    """Check every file of the manifest (or the files ``only``); raise
    ``DamagedStore`` naming the first file that is missing, of another size or
    whose checksum differs, or, in a store written whole, a file the manifest
    does not list (a chunk planted where the store had none, at its fill
    value, would be read as data). A sweep store (written block by block, its data
    chunks not in the manifest: ``pipeline.regions``) is checked by its blocks
    marked done too (nothing is changed). Returns the manifest."""
    path = Path(path)
    man = read_manifest(path)
    for rel, entry in sorted(man["files"].items()):
        if only is None or rel in only:
            check_file(path, rel, entry)
    if only is None and not _is_sweep(man):  # every file of a store written whole (or a study's) is listed
        for p in _files(path):
            rel = p.relative_to(path).as_posix()
            if rel not in man["files"]:
                raise DamagedStore(path, rel, "not in the manifest: a file this pipeline did not write there "
                                              "(copied or planted into the store), whose data zarr would read")
    if only is None and _is_sweep(man):
        from . import regions

        st = regions.state(path, None, repair=False)
        if st.damaged:
            raise DamagedStore(path, st.damaged_file(), f"missing or unreadable chunk of a finished block "
                                                        f"({len(st.damaged)} damaged block(s); the next "
                                                        "run of its stage recomputes them)")
    return man


def _is_sweep(man: dict) -> bool:
    """A store written block by block: marked so, or (written before the mark)
    with a ``done`` array and none of its chunks in the manifest."""
    files = man["files"]
    return bool(man.get("sweep")) or ("done/zarr.json" in files and not any(r.startswith("done/c/") for r in files))


def check_file(path: Path, rel: str, entry) -> None:
    """One manifest entry: ``[size, hash]`` (``file_hash``), or a list of such pairs any of
    which may match (a file being replaced by a rename)."""
    options = entry if entry and isinstance(entry[0], list) else [entry]
    try:
        data = (Path(path) / rel).read_bytes()
    except FileNotFoundError:
        raise DamagedStore(path, rel, "missing") from None
    if not any(len(data) == size for size, _ in options):
        raise DamagedStore(path, rel, f"{len(data)} bytes, written with {options[-1][0]}")
    if not any(len(data) == size and file_hash(data) == h for size, h in options):
        raise DamagedStore(path, rel, "checksum differs from the one written (the file was changed)")


def open_url(url: str, *, check: bool = True):
    """Open a store at an fsspec URL (``s3://``, ``gs://``, ``memory://``,
    ``file://``...) read-only and lazily, after checking its manifest through
    the same filesystem (a whole store written by this pipeline and copied
    there). Every chunk read later (``.load()``, ``.values`` of the lazy
    dataset) is checked too, as ``open_zarr`` checks a local one: a chunk that
    no longer matches its CRC-32C, or one the store must hold that is gone,
    raises ``DamagedStore`` naming the URL, the chunk and the variable. Writing
    to object storage is not supported: see README."""
    import fsspec
    import xarray as xr

    fs, root = fsspec.core.url_to_fs(url)
    expected = set()
    if check:
        try:
            man = json.loads(fs.cat_file(f"{root}/{MANIFEST}"))
        except FileNotFoundError:
            raise DamagedStore(url, MANIFEST, "missing") from None
        except ValueError as exc:
            raise DamagedStore(url, MANIFEST, f"unreadable ({exc})") from None
        for rel, entry in sorted(man["files"].items()):
            options = entry if entry and isinstance(entry[0], list) else [entry]
            try:
                data = fs.cat_file(f"{root}/{rel}")
            except FileNotFoundError:
                raise DamagedStore(url, rel, "missing") from None
            if not any(len(data) == size and file_hash(data) == h for size, h in options):
                raise DamagedStore(url, rel, "size or checksum differs from the one written")
        expected.update(man["files"])
        sweep = _is_sweep(man)
        if sweep or (man.get("study_regions") and not man.get("whole")):
            # written region by region (a sweep, or a study copied before it finished): the data chunks of its
            # done regions are listed nowhere, but required (as open_zarr's); a sweep's also read here
            import zarr

            from .regions import chunk_file, point_variables, regions

            group = zarr.open_group(_checked_fsspec_store(url), mode="r", zarr_format=3)
            done = np.asarray(group["done"][...], dtype=bool)
            chunks = tuple(group["done"].chunks)
            names = ("done", *point_variables(group))  # (a sweep's: shaped like done)
            for region in regions(done.shape, chunks):
                if not done[region].any():
                    continue
                for name in names:
                    rel = chunk_file(name, region, chunks, group[name].ndim)
                    if not fs.exists(f"{root}/{rel}"):
                        raise DamagedStore(url, rel, f"missing chunk of a finished {'block' if sweep else 'region'}")
                    expected.add(rel)
                    if sweep:  # its CRC-32C checked as it is read (the checked store)
                        try:
                            group[name][region]
                        except ValueError as exc:
                            raise DamagedStore(url, rel, f"unreadable ({exc})") from None
    return xr.open_zarr(_checked_fsspec_store(url, expected=expected), consolidated=None)


def write_atomic(ds, path: Path) -> Path:
    """Write ``ds`` as a complete, checksummed zarr v3 store at ``path``,
    replacing any old one only once the new one is complete. Call it holding
    ``lock(path)``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recover(path)
    files = encode(ds)
    tmp = fresh_dir(path, "tmp")
    for rel, data in files.items():
        target = tmp / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
    write_manifest(tmp, {rel: manifest_entry(data) for rel, data in sorted(files.items())})
    old = None
    if path.exists():
        old = fresh_dir(path, "old")
        os.rmdir(old)
        path.rename(old)
    tmp.rename(path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return path


def encode(ds, encoding: dict | None = None, *, consolidated: bool = True) -> dict[str, bytes]:
    """The files of ``ds`` as a checksummed zarr v3 store: {relative path:
    bytes}, the bytes ``ds.to_zarr(folder, mode="w", zarr_format=3,
    consolidated=consolidated, encoding=...)`` writes, with the encoding
    ``checksummed_encoding(ds)`` updated per variable by ``encoding`` (chunks,
    fill values: a sweep's template). tests/test_integrity.py compares them
    for every kind of store the pipeline writes whole and for the templates;
    made in memory (a ``zarr.storage.MemoryStore``).

    xarray encodes the variables and attributes, with its own functions; zarr
    creates and fills the arrays, all at once on its event loop
    (``_encode_concurrently``), where ``to_zarr`` does them one after another,
    each a round trip to that loop and its codec threads: 13 ms instead of 27 ms
    for a SLOP map, most of what a new feed on a warm cache costs
    (docs/speed.md). A dataset that function does not cover (a variable that is not
    numeric or boolean), or an xarray whose encoding functions moved, is
    written by ``to_zarr`` itself (the test then fails: it checks which
    path a numeric dataset takes)."""
    from zarr.storage import MemoryStore

    full = checksummed_encoding(ds)
    for name, extra in (encoding or {}).items():
        full[name] = {**full.get(name, {}), **extra}
    held: dict = {}
    try:
        done = _encode_concurrently(_unencoded(ds), full, MemoryStore(held), consolidated=consolidated)
    except (ImportError, AttributeError, TypeError):  # xarray's encoding functions moved or changed: its own
        done = False                                   # to_zarr (tests/test_integrity.py fails on this)
    if not done:
        held = {}
        _unencoded(ds).to_zarr(MemoryStore(held), mode="w", zarr_format=3, consolidated=consolidated,
                               encoding=full)
    return {key: buf.to_bytes() for key, buf in held.items()}


def _unencoded(ds):
    """A shallow copy of ``ds`` (new variables sharing the data, so the caller's
    encodings stay) without the encodings inherited from a store the data came
    from."""
    ds = ds.copy(deep=False)
    for var in ds.variables.values():
        var.encoding = {}
    return ds


def _encode_concurrently(ds, encoding: dict, target, *, consolidated: bool = True) -> bool:
    """``ds`` into the empty zarr store ``target`` as ``to_zarr(mode="w",
    zarr_format=3, consolidated=consolidated, encoding=encoding)`` does (the steps of
    xarray's ``ZarrStore.store`` for new arrays), with every array created and
    written concurrently. False, and nothing written, when a variable is not
    numeric or boolean after xarray's encoding (then ``to_zarr`` writes it)."""
    from xarray.backends.zarr import (FillValueCoder, encode_zarr_attr_value, encode_zarr_variable,
                                      extract_zarr_variable_encoding)
    from xarray.conventions import encode_dataset_coordinates

    for name, var in ds.variables.items():  # as to_zarr(encoding=...) sets them
        var.encoding = dict(encoding.get(name, {}))
    variables, attributes = encode_dataset_coordinates(ds)
    arrays = []
    for name, var in variables.items():
        var = encode_zarr_variable(var, name=name, zarr_format=3)
        if var.dtype.kind not in "biuf":
            return False
        attrs = dict(var.attrs)
        fill_value = var.encoding.pop("fill_value", None)
        if fill_value is None and var.dtype.kind == "f":
            fill_value = np.nan  # xarray's default for floating point data
        if attrs.get("_FillValue") is not None:
            attrs["_FillValue"] = FillValueCoder.encode(attrs["_FillValue"], var.dtype)
        else:
            attrs.pop("_FillValue", None)
        kwargs = extract_zarr_variable_encoding(var, raise_on_invalid=name in encoding, name=name, zarr_format=3)
        kwargs.pop("fill_value", None)
        config = {c: kwargs.pop(c) for c in ("write_empty_chunks", "order") if c in kwargs}
        arrays.append(Array(name, np.asarray(var.values), fill_value,
                            {k: encode_zarr_attr_value(v) for k, v in attrs.items()},
                            dict(kwargs, config=config, dimension_names=var.dims)))
    write_arrays({k: encode_zarr_attr_value(v) for k, v in attributes.items()}, arrays, target,
                 consolidated=consolidated)
    return True


@dataclass(frozen=True)
class Array:
    """One array of a zarr group as zarr's ``create_array`` takes it, already
    encoded (attributes JSON-ready, the fill value zarr's): what
    ``_encode_concurrently`` makes of an xarray variable, and what a store
    written without xarray describes directly (``sweep.template_files``)."""
    name: str
    values: np.ndarray
    fill_value: object
    attrs: dict
    kwargs: dict  # chunks, compressors, config, dimension_names


def write_arrays(group_attrs: dict, arrays: list, target, *, consolidated: bool = True) -> None:
    """A zarr v3 group of ``group_attrs`` and the ``arrays`` (``Array``) into the
    empty store ``target``, every array created and written at once on
    zarr's event loop (``encode``); zarr writes no chunk that equals the
    fill value."""
    import asyncio

    from zarr.api import asynchronous as zarr_async
    from zarr.core.sync import sync

    async def write():
        group = await zarr_async.open_group(store=target, mode="w", zarr_format=3, attributes=group_attrs)

        async def one(a: Array):
            array = await group.create_array(a.name, shape=a.values.shape, dtype=a.values.dtype,
                                             fill_value=a.fill_value, attributes=a.attrs, overwrite=True,
                                             **a.kwargs)
            if array.config.write_empty_chunks or not _all_fill(a.values, array.metadata.fill_value):
                await array.setitem(..., a.values)  # (zarr writes no chunk equal to the fill value: a template's)

        await asyncio.gather(*(one(a) for a in arrays))
        if consolidated:
            await zarr_async.consolidate_metadata(target)

    sync(write())


def encode_arrays(group_attrs: dict, arrays: list, *, consolidated: bool = True) -> dict[str, bytes]:
    """The files of the group ``write_arrays`` writes: {relative path: bytes},
    made in memory."""
    from zarr.storage import MemoryStore

    held: dict = {}
    write_arrays(group_attrs, arrays, MemoryStore(held), consolidated=consolidated)
    return {key: buf.to_bytes() for key, buf in held.items()}


def _all_fill(values: np.ndarray, fill) -> bool:
    """Every value equals the fill value, by zarr's own comparison of a chunk
    with it before writing (NaN equal to NaN, -0.0 not equal to 0.0): then
    zarr writes no chunk of it."""
    from zarr.core.buffer import default_buffer_prototype

    return bool(default_buffer_prototype().nd_buffer.from_numpy_array(values).all_equal(fill))


def fresh_dir(path: Path, kind: str) -> Path:
    """A new empty folder ``<name>.<kind>-<random>`` beside ``path``, with the
    mode a plain ``mkdir`` gives (``0o777`` less the umask): it becomes the
    store, which others sharing the store root must be able to read."""
    return _create_new(Path(path).parent, f"{Path(path).name}.{kind}-", directory=True)[0]


def _create_new(parent: Path, prefix: str, *, directory: bool) -> tuple[Path, int | None]:
    """Create ``<parent>/<prefix><random>``, a new folder or a new file opened
    for writing (its descriptor returned), as ``tempfile.mkdtemp`` and
    ``mkstemp`` do (an unpredictable name, created exclusively: nothing
    already there, a planted symbolic link included, is followed or reused),
    but with the mode a plain ``open()`` / ``mkdir()`` gives: ``0o666`` /
    ``0o777`` less the process's umask, applied by the operating system itself
    (so the umask is never read or changed here, which would race with other
    threads, and a default ACL of the folder applies as usual). ``mkstemp``
    and ``mkdtemp`` create 0600 / 0700, which a rename keeps: a store root
    shared with a group would hold files only their writer can read."""
    import secrets

    flags = (os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0) | getattr(os, "O_NOINHERIT", 0)
             | getattr(os, "O_CLOEXEC", 0))
    for _ in range(100):
        candidate = Path(parent) / f"{prefix}{secrets.token_hex(6)}"
        try:
            if directory:
                os.mkdir(candidate, 0o777)
                return candidate, None
            return candidate, os.open(candidate, flags, 0o666)
        except FileExistsError:
            continue
    raise FileExistsError(f"no unused temporary name {prefix}* in {parent}")


def recover(path: Path) -> list[str]:
    """Clean up after a writer that died between its renames (call it holding
    the store's lock, so no live writer is between them): put a complete old
    store back if the real name is missing, and remove the leftovers
    (``.tmp-*``: incomplete; ``.old-*``: replaced; ``.meta-*``: a sweep's metadata
    being consolidated). Returns what it did."""
    path = Path(path)
    done = []
    for kind in ("old", "tmp", "meta"):
        for p in sorted(path.parent.glob(f"{path.name}.{kind}-*")):
            if kind == "old" and not path.exists():
                p.rename(path)
                done.append(f"restored {path.name} from {p.name}")
            else:
                shutil.rmtree(p, ignore_errors=True)
                done.append(f"removed {p.name}")
    return done


def checksummed_arrays(path: Path) -> frozenset[str]:
    """The arrays of a store whose chunks end with a CRC-32C (their codecs end
    with ``crc32c``: ``checksummed_codecs``), read from the root's consolidated
    metadata (what xarray reads), else from each array's ``zarr.json``."""
    path = Path(path)
    try:
        nodes = _consolidated_nodes((path / "zarr.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError):
        nodes = {}  # reported by verify, or by zarr when the store is opened
    if not nodes:
        for meta in path.glob("*/zarr.json"):  # the pipeline's stores are flat groups
            try:
                nodes[meta.parent.name] = json.loads(meta.read_text(encoding="utf-8"))
            except (OSError, ValueError, UnicodeDecodeError):
                continue
    return _crc_last(nodes)


def _consolidated_nodes(root_json: str | bytes) -> dict:
    """The nodes of a root ``zarr.json``'s consolidated metadata ({} when it has
    none or is not JSON)."""
    try:
        root = json.loads(root_json)
    except ValueError:
        return {}
    return ((root.get("consolidated_metadata") or {}).get("metadata") or {}) if isinstance(root, dict) else {}


def _crc_last(nodes: dict) -> frozenset[str]:
    """The arrays among metadata ``nodes`` whose codecs end with ``crc32c``."""
    def crc_last(node) -> bool:
        codecs = node.get("codecs") if isinstance(node, dict) and node.get("node_type") == "array" else None
        return (isinstance(codecs, list) and bool(codecs) and isinstance(codecs[-1], dict)
                and codecs[-1].get("name") == "crc32c")

    return frozenset(name for name, node in nodes.items() if crc_last(node))


def _checked_store_class():
    """``CheckedStore``, made on first use (zarr is imported only when a store is opened)."""
    global CheckedStore
    if CheckedStore is not None:
        return CheckedStore
    from zarr.storage import LocalStore

    class _CheckedStore(_Checking, LocalStore):
        """A local zarr store, read-only, that checks every chunk as zarr reads it:
        a chunk of a checksummed array (``checked``) whose CRC-32C does not match
        its bytes, or a chunk the store's manifest lists (``expected``) that is
        gone, raises ``DamagedStore`` naming the store, the chunk file, the
        variable and what to do, whenever it is read: also at a later
        ``.load()``, ``.values`` or ``compute()`` of a dataset opened lazily (a
        notebook's ``pipeline.load``, a stage's input), where zarr's own codec
        said only "Stored and computed checksum do not match" and a deleted
        chunk read as the fill value. ``stage``: the stage that writes the store
        (its attributes), named in the remedy."""

        def __init__(self, root, *, read_only: bool = True, checked=None, expected=(), stage=None):
            super().__init__(root, read_only=read_only)
            self.checked = checksummed_arrays(self.root) if checked is None else frozenset(checked)
            self.expected = frozenset(expected)
            self.stage = stage if stage is not None else root_attrs(self.root).get("stage")
            self.where, self.local = self.root, True

        def with_read_only(self, read_only: bool = False):
            return type(self)(self.root, read_only=read_only, checked=self.checked, expected=self.expected,
                              stage=self.stage)

        def __reduce__(self):  # a lazy dataset's tasks on a dask cluster carry it
            return _checked_store, (str(self.root), self.read_only, self.checked, self.expected, self.stage)

    CheckedStore = _CheckedStore
    return CheckedStore


class _Checking:
    """The check of ``CheckedStore`` and ``CheckedFsspecStore``, a mixin before
    their zarr store class: ``get`` of a chunk of an array in ``self.checked``
    verifies its CRC-32C, and a chunk in ``self.expected`` that is gone is
    refused, each as ``DamagedStore`` naming ``self.where`` (the store's folder
    or URL), the chunk and the variable, with the remedy for a local store
    (``self.local``: its stage computes it again) or a copy."""

    def _array_of(self, key: str) -> tuple[str, str] | None:
        parts = key.split("/")
        for i, part in enumerate(parts):
            if part == "c" and "/".join(parts[:i]) in self.checked:
                return "/".join(parts[:i]), ", ".join(parts[i + 1:]) or "0"
        return None

    def _damaged(self, key: str, array: str, chunk: str, what: str) -> DamagedStore:
        stage = f" ({self.stage})" if isinstance(self.stage, str) and self.stage else ""
        remedy = (f"the next run of its stage{stage} computes the store again (`python -m pipeline check` "
                  "names every damaged store)") if self.local else \
            "copy it there again from the whole store (`python -m pipeline check` checks the original)"
        return DamagedStore(self.where, key, f"chunk ({chunk}) of the variable {array!r} {what}, so its values "
                                             f"are not read; {remedy}")

    async def get(self, key, prototype=None, byte_range=None):
        buf = await super().get(key, prototype, byte_range)
        where = self._array_of(key)
        if where is None:
            return buf
        if buf is None:
            if key in self.expected:
                raise self._damaged(key, *where, "is missing (deleted since the store was written; zarr would "
                                                  "read it as the fill value)")
            return buf
        if byte_range is None:
            import google_crc32c

            data = buf.to_bytes()
            if len(data) < 4 or google_crc32c.value(data[:-4]) != int.from_bytes(data[-4:], "little"):
                raise self._damaged(key, *where, "does not match its CRC-32C checksum (the file was changed "
                                                  "after it was written: a flipped bit, a partial copy)")
        return buf


def _checked_fsspec_store(url: str, expected=(), checked=None, stage=None):
    """A read-only zarr ``FsspecStore`` of ``url`` that checks every chunk as
    ``CheckedStore`` does (``open_url``): the checksummed arrays from the
    store's consolidated metadata there, ``expected`` the chunks it must hold."""
    import fsspec
    from zarr.storage import FsspecStore

    class CheckedFsspecStore(_Checking, FsspecStore):
        def __init__(self, fs, read_only: bool = True, path: str = "/", *args, checked=frozenset(), expected=(),
                     stage=None, where=url, **kwargs):
            super().__init__(fs, read_only, path, *args, **kwargs)
            self.checked, self.expected, self.stage, self.where = frozenset(checked), frozenset(expected), stage, where
            self.local = False

        def with_read_only(self, read_only: bool = False):
            return type(self)(self.fs, read_only, self.path, allowed_exceptions=self.allowed_exceptions,
                              checked=self.checked, expected=self.expected, stage=self.stage, where=self.where)

        def __reduce__(self):  # a lazy dataset's tasks on a dask cluster carry it: made again there, with what
            # was checked here (not read again from the URL per task, where a failed read of an array's metadata
            # would leave its chunks unchecked)
            return _checked_fsspec_store, (self.where, self.expected, self.checked, self.stage)

    plain = FsspecStore.from_url(url, read_only=True)
    if checked is not None:  # unpickled: as checked where it was made
        return CheckedFsspecStore(plain.fs, True, plain.path, allowed_exceptions=plain.allowed_exceptions,
                                  checked=checked, expected=expected, stage=stage)
    sync_fs, root = fsspec.core.url_to_fs(url)
    try:
        root_json = sync_fs.cat_file(f"{root}/zarr.json")
    except FileNotFoundError:
        root_json = b""
    try:
        attrs = json.loads(root_json).get("attributes", {}) if root_json else {}
    except (ValueError, AttributeError):
        attrs = {}  # zarr refuses it when the store is opened
    nodes = _consolidated_nodes(root_json) if root_json else {}
    if not nodes:  # not consolidated (a sweep being written when it was copied): each array's own metadata
        for meta in sync_fs.glob(f"{root}/*/zarr.json"):
            try:
                nodes[meta.rstrip("/").split("/")[-2]] = json.loads(sync_fs.cat_file(meta))
            except (OSError, ValueError):
                continue
    return CheckedFsspecStore(plain.fs, True, plain.path, allowed_exceptions=plain.allowed_exceptions,
                              checked=_crc_last(nodes), expected=expected, stage=attrs.get("stage"))


CheckedStore = None


def _checked_store(root, read_only, checked, expected, stage):
    return _checked_store_class()(root, read_only=read_only, checked=checked, expected=expected, stage=stage)


def open_zarr(path: Path, manifest: dict | None = None, **kwargs):
    """``xr.open_zarr`` of a local store of this pipeline (``consolidated=None``
    unless given), through ``CheckedStore``: every chunk read, now or at a later
    ``.load()`` of the lazy dataset, is checked against its CRC-32C, and a
    chunk ``manifest`` (the store's, when it is written whole) lists but that is
    gone is refused, each naming the store, the variable and the chunk. Every
    dataset the pipeline opens goes through here."""
    import xarray as xr

    if manifest is None:
        expected = ()
    elif _is_sweep(manifest):
        expected = _done_chunks(Path(path))
    elif manifest.get("study_regions") and not manifest.get("whole"):  # a study's, written point by point: its
        expected = {*manifest.get("files", {}), *_done_chunks(Path(path), points=True)}  # no data chunk listed yet
    else:
        expected = manifest.get("files", {}).keys()
    kwargs.setdefault("consolidated", None)
    return xr.open_zarr(_checked_store_class()(Path(path), expected=expected), **kwargs)


def open_arrays(path: Path, names) -> dict:
    """Arrays ``names`` of a sweep store (zarr, no xarray) through one ``CheckedStore``, as
    ``open_zarr`` opens the store: each chunk checked against its CRC-32C as it is read,
    a chunk of a block marked done that is gone refused (``DamagedStore``)."""
    import zarr

    checked = _checked_store_class()(Path(path), expected=_done_chunks(Path(path)))
    return {name: zarr.open_array(checked, path=name, mode="r", zarr_format=3) for name in names}


def flush_files(paths) -> None:
    """Flush files to the disk (``fsync``): the chunk files ``RegionWriter`` renamed
    into place unflushed, before a manifest that records their hashes is written
    (a study made whole): a chunk a power cut then empties would make that store
    refused, never recomputed."""
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _done_chunks(path: Path, *, points: bool = False) -> frozenset[str]:
    """The chunk files a sweep store (written block by block, its data chunks
    not in its manifest; a study's until it is finished) must hold: every chunk, of ``done`` and of each
    variable written by regions, of the blocks marked done (a finished block
    writes all of them: ``write_empty_chunks``). One that is gone when it is
    read lost its data; zarr would read it as the fill value (``stable``
    False: unstable)."""
    from . import regions

    variables = None
    if points:  # a study's point variables carry the map's dims after the points'
        import zarr

        variables = regions.point_variables(zarr.open_group(str(path), mode="r", zarr_format=3))
    st = regions.state(path, variables, repair=False, data=False)
    out = set()
    for region in regions.regions(st.done.shape, st.chunks):
        if st.done[region].all():
            out.update(regions.chunk_file(name, region, st.chunks, ndim) for name, ndim in st.ndims.items())
    return frozenset(out)


#: stores this process has verified and loaded: path -> (what its files looked like, dataset)
_LOADED: dict[str, tuple[tuple, object]] = {}
_LOADED_MAX = 6


def _file_state(path: Path, man: dict) -> tuple:
    """Size and modification time of every file of a store (a change of any: read it again)."""
    out = []
    for rel in sorted(man["files"]):
        try:
            st = (path / rel).stat()
        except FileNotFoundError:
            return ()
        out.append((rel, st.st_size, st.st_mtime_ns))
    m = (path / MANIFEST).stat()
    return (m.st_size, m.st_mtime_ns, *out)


def open_dataset(path: Path, *, eager: bool = True, check: bool = True):
    """Open a store if it exists, else None; ``check``: verify it first
    (``DamagedStore`` if it cannot prove it is whole); ``eager``: load every
    variable into memory (the store may be replaced after this returns).

    A store written whole that this process verified and loaded before, and
    whose files have not changed since (size and modification time of each),
    is not read again (a second feed in one process, a multirun)."""
    path = Path(path)
    if not path.exists():
        return None
    state = None
    if check:
        man = read_manifest(path)
        state = _file_state(path, man) if eager and not _is_sweep(man) else None
        hit = _LOADED.get(str(path))
        if state and hit is not None and hit[0] == state:  # verified and loaded before, unchanged since
            return hit[1].copy(deep=False)
        man = verify(path)
    try:
        ds = open_zarr(path, man if check else None, chunks=None)
        if not eager:
            return ds
        ds = ds.load()
    except (ValueError, KeyError, OSError) as exc:
        raise DamagedStore(path, "zarr.json", f"cannot be opened as a zarr dataset ({type(exc).__name__}: "
                                              f"{exc})") from None
    if state:
        if len(_LOADED) >= _LOADED_MAX:
            _LOADED.pop(next(iter(_LOADED)))
        _LOADED[str(path)] = (state, ds)
        return ds.copy(deep=False)
    return ds


# ---------------------------------------------------------------------------
# small files
# ---------------------------------------------------------------------------
#: the mark of ``write_text``'s temporary files: ``.<name>.tmp-<random>``
TEMPORARY = ".tmp-"


def is_temporary(name: str) -> bool:
    """``name`` is a temporary file of an atomic write (``write_text``'s
    ``.<name>.tmp-<random>``, or a figure's ``.<stem>.tmp-<pid>.png`` of
    earlier versions): never data, never part of a store, never a record."""
    return name.startswith(".") and TEMPORARY in name


def leftover_note(path: Path) -> str:
    """What ``check`` says of a temporary file of an atomic write."""
    name = Path(path).name
    target = name[1:name.rindex(TEMPORARY)] if TEMPORARY in name else name
    return (f"{path}: the temporary file of a write of {target} killed before its rename, unless a run is writing "
            f"it now (never read as data; the next write of {target} or `python -m pipeline gc` removes it)")


def write_text(path: Path, text: str | bytes, *, durable: bool = True) -> Path:
    """Write a file atomically (temporary file ``.<name>.tmp-<random>`` beside
    it, flushed to the disk, then renamed over the old one: after a crash or
    a power cut the name holds the old text or the whole new one, never a
    part), with the mode a plain ``open()`` gives a new file (``0o666`` less
    the umask: 0644 under umask 022). The text files (catalogue, CSVs,
    reports, stage logs) carry no checksum, unlike the stores.

    ``durable=False``: not flushed to the disk before the rename, for a file
    whose every read checks its checksum, a chunk of a region store
    (``regions.RegionWriter``: CRC-32C per chunk). Readers still see the old
    file or the whole new one; after a power cut the name may hold an empty
    or partial file, which its checksum refuses: ``regions.state`` finds the
    region damaged and the next run computes it again, and a read of a
    finished store raises ``DamagedStore`` naming the chunk. The flush cost
    about 0.2 ms of CPU per file (the journal's commit), a sixth of the
    client's CPU per region written, which takes turns with the sweep's
    kernel threads for the cores (docs/speed.md).

    A writer killed (SIGKILL, a power cut) before its rename leaves its
    temporary file. The writer holds the temporary file's own lock
    (``filelock``, on the file itself: it neither truncates nor removes it)
    from its creation to its rename, which the system releases when the
    process dies, so a leftover is told from a write in progress by trying
    that lock (``remove_leftovers``): each write first removes the leftovers
    of its own file, ``gc`` those of the whole store root, and nothing reads
    one (``is_temporary``: not a store's file, not in a manifest, not a
    figure). On Windows (an open file cannot be renamed there) the file is
    closed before its rename and no leftover is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = text if isinstance(text, bytes) else text.encode("utf-8")
    remove_leftovers(path.parent, f".{path.name}{TEMPORARY}")
    while True:
        tmp, fd = _create_new(path.parent, f".{path.name}{TEMPORARY}", directory=False)
        if os.name == "nt":  # pragma: no cover - Windows
            try:
                with os.fdopen(fd, "wb") as fh:
                    fh.write(data)
                    fh.flush()
                    if durable:
                        os.fsync(fh.fileno())
                os.replace(tmp, path)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
            return path
        held = _temporary_lock(tmp)
        try:
            with os.fdopen(fd, "wb") as fh:
                held.acquire()  # (a cleaner holds it for a moment at most)
                mine = os.fstat(fh.fileno())
                try:
                    there = os.stat(tmp, follow_symlinks=False)
                except FileNotFoundError:
                    there = None
                if mine.st_nlink == 0 or there is None or there.st_ino != mine.st_ino:
                    # a cleaner took it for a leftover between its creation and the lock (the lock then made an
                    # empty file there, which goes too): start again with another
                    Path(tmp).unlink(missing_ok=True)
                    continue
                fh.write(data)
                fh.flush()
                if durable:
                    os.fsync(fh.fileno())
                os.replace(tmp, path)  # still locked: no cleaner takes it for a leftover until it is renamed
            return path
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        finally:
            if held.is_locked:
                held.release()


def _temporary_lock(path: Path):
    """The lock of a temporary file of ``write_text``: the file itself."""
    from filelock import FileLock

    return FileLock(str(path), thread_local=False)


def remove_leftovers(folder: Path, prefix: str = ".", *, dry_run: bool = False) -> list[Path]:
    """Remove the temporary files (``is_temporary``) in ``folder`` whose names
    start with ``prefix`` and whose writer is gone: their lock (``write_text``)
    is free, so the process that made them died before its rename. A write
    in progress keeps its own; on Windows nothing is removed. Returns the
    files removed; ``dry_run``: those it would remove, by the same test of
    their lock, removing none (``gc --dry-run`` says what ``gc`` would do)."""
    from filelock import Timeout

    removed = []
    if os.name == "nt":  # pragma: no cover - Windows
        return removed
    try:
        entries = list(os.scandir(folder))
    except (FileNotFoundError, NotADirectoryError):
        return removed
    for entry in entries:
        if not (entry.name.startswith(prefix) and is_temporary(entry.name)) or not entry.is_file(follow_symlinks=False):
            continue
        lock = _temporary_lock(Path(entry.path))
        try:
            lock.acquire(timeout=0)
        except (Timeout, OSError):
            continue  # a write in progress (or not ours to remove)
        try:
            leftover = os.stat(entry.path, follow_symlinks=False).st_ino == entry.inode()
            if not (dry_run and leftover):  # the leftover, or (renamed into place meanwhile) the empty file
                os.unlink(entry.path)  # the lock made: that one goes also in a dry run, it was never there
            if leftover:
                removed.append(Path(entry.path))
        except OSError:
            pass
        finally:
            lock.release()
    return removed


def leftovers_under(root: Path, *, remove: bool, dry_run: bool = False) -> list[Path]:
    """The temporary files of atomic writes under ``root`` (``is_temporary``);
    ``remove``: remove those whose writer is gone (``remove_leftovers``) and
    return them (``dry_run``: return those, removing none; a write in progress
    is left out as ``remove`` leaves it); else find them all, changing nothing
    (``check``, which may read a store it cannot write)."""
    found = []
    for here, dirs, names in os.walk(root):
        dirs[:] = [d for d in dirs if d != ".locks"]
        if not any(is_temporary(n) for n in names):
            continue
        if remove:
            found += remove_leftovers(Path(here), dry_run=dry_run)
        else:
            found += [Path(here) / n for n in names if is_temporary(n) and (Path(here) / n).is_file()]
    return sorted(found)


def root_attrs(path: Path) -> dict:
    """The root attributes of a zarr store, read from its ``zarr.json`` without
    opening it ({} when missing or unreadable: listings, reports and the
    sweeps' "finished before?" look, which never trust them as data)."""
    try:
        return json.loads((Path(path) / "zarr.json").read_text()).get("attributes", {})
    except (OSError, ValueError):
        return {}


def read_json(path: Path, default=None):
    """A JSON file, or ``default`` when it is missing; ``DamagedStore`` when it
    is not JSON (truncated, garbage)."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return default
    except (ValueError, UnicodeDecodeError) as exc:
        raise DamagedStore(path.parent, path.name, f"not readable JSON ({exc})") from None


# ---------------------------------------------------------------------------
# locks
# ---------------------------------------------------------------------------
def _lock_path(path: Path) -> Path:
    lock_file = Path(f"{path}.lock")
    if lock_file.is_symlink():
        raise StoreBusy(f"{lock_file} is a symbolic link; refusing to use it as a lock (remove it)")
    return lock_file


@contextmanager
def lock(path: Path, *, wait: float = 600.0, what: str = "", echo=None):
    """Hold the lock of the store at ``path`` for the block. ``wait``: seconds to
    wait for another holder (0: refuse at once with ``StoreBusy``); ``echo``
    says once that this run waits."""
    from filelock import FileLock, Timeout

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flock = FileLock(_lock_path(path), timeout=wait, thread_local=False)
    try:
        flock.acquire(timeout=0)
    except Timeout:
        if wait <= 0:
            raise StoreBusy(f"{path} is being written by another run{what}; wait for it to finish or use "
                            "another store.root") from None
        (echo or (lambda m: print(m, file=sys.stderr)))(f"waiting for {path} (held by another run)")
        try:
            flock.acquire(timeout=wait)
        except Timeout:
            raise StoreBusy(f"{path} stayed locked by another run for {wait:g} s") from None
    try:
        yield
    finally:
        flock.release()
