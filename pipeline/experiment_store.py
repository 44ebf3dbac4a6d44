"""The experiment store: every configuration's results side by side, found by
its parameters, never overwritten.

Identity
--------
An experiment is the set of results of one configuration. Its identity is
the values of every configuration key a stage's result depends on (the union
of the stages' declared ``params``, the joint law by its identity), except
the feed: the feeds of one experiment live side by side in its folder, as
``feed-<h>/``. Two runs with the same identity are the same experiment and
reuse what exists; a new identity adds an experiment and never touches
another one's results. ``figures.*`` keys are not part of it (they shape
only the pictures, which are redrawn when they change).

Layout (see ``docs/contract.md``)
---------------------------------
::

    <root>/catalog.json               the catalogue (rebuilt from the stores when missing or damaged)
    <root>/index.html                 every experiment with its parameters and numbers (and each damaged record)
    <root>/cache/linearization/<key>.zarr   shared by every experiment with that structure and joint law
    <root>/cache/lobes/<key>.zarr           ... and those cutting coefficients and grids
    <root>/experiment.json, feed-<h>/, impact.zarr    the experiment of the defaults in conf/
    <root>/experiments/<name>/...                     every other experiment, named by what differs

An experiment's folder is chosen once, when it is created: the root for the
first experiment whose parameters are conf/'s defaults, else
``experiments/<key=value+key=value>`` of the parameters that differ from the
defaults (with ``-<id>`` when that name is taken).

Catalogue
---------
``catalog.json`` lists every experiment: identity, folder, parameters, and per
feed which stages are complete with their headline numbers and sizes. It is
written atomically under its lock after each stage; listing reads only it.
An experiment a run created is removed again when that run fails before
anything was written into it (``Catalog.discard``), so a refusal leaves no
empty experiment listed.
If it is missing or damaged it is rebuilt from the experiments' own
``experiment.json`` and their stores' attributes. A record is trusted only
when its parameters give its id and its stores were computed with them
(``record_problem``); one that is not is kept under ``damaged``, and nothing
opens it or writes into it.
"""
from __future__ import annotations

import json
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from . import store
from .config import ConfigError, feed_label, feed_of_label, key_domain, key_units, stored_feeds

CATALOG = "catalog.json"
EXPERIMENT = "experiment.json"
FORMAT = 1
ENV_ROOT = "SLOP_STORE"


# ---------------------------------------------------------------------------
# identity
# ---------------------------------------------------------------------------
def identity_keys() -> list[str]:
    """Configuration keys of the identity: every stage's params but the feed."""
    from stages import registry

    keys = {p for st in registry().values() for p in st.params}
    return sorted(keys - {"feed"})


def identity_params(cfg, value=None) -> dict:
    """The flat {dotted key: value} identity of a configuration; ``value``: the
    function giving a key's value (default ``context.param_value`` on ``cfg``)."""
    from .context import flat, param_value

    value = value or (lambda key: param_value(cfg, key))
    values = {}
    for key in identity_keys():
        v = value(key)
        if isinstance(v, dict):
            values.update(flat(v, f"{key}."))
        else:
            values[key] = v
    return dict(sorted(values.items()))


def experiment_id(params: dict) -> str:
    from .context import digest

    return digest(params)[:12]


def experiment_stores(folder: Path) -> list[Path]:
    """The stores of an experiment's own folder (not the shared caches, not its studies)."""
    folder = Path(folder)
    return sorted(folder.glob("*.zarr")) + sorted(folder.glob("feed-*/*.zarr"))


def config_mismatch(params: dict, attrs: dict) -> list[tuple[str, object, object]]:
    """(key, value in ``params``, value in the store) of every identity key on
    which a store's ``config`` attribute (the resolved configuration it was
    computed with, YAML) disagrees with an experiment's parameters; keys the
    configuration does not hold as such (a table's content hash) are not
    compared."""
    import yaml

    from .context import flat

    text = attrs.get("config")
    if not isinstance(text, str) or not isinstance(params, dict):
        return []
    try:
        tree = yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except yaml.YAMLError:
        return []
    if not isinstance(tree, dict):
        return []
    config = flat(tree)
    return [(k, v, config[k]) for k, v in params.items() if k in config and not _same(v, config[k])]


def record_problem(info, stores=()) -> str | None:
    """Why an experiment's record (``experiment.json``, ``{"id", "params"}``)
    cannot be trusted, or None: its id is the hash of its parameters
    (``experiment_id``), so parameters that do not give it were changed after
    the experiment was made; and every store of its folder (``stores``: (path
    relative to the folder, root attributes)) was computed with those
    parameters (its ``config``). The keys that disagree are named."""
    if not isinstance(info, dict) or not isinstance(info.get("params"), dict) or not isinstance(info.get("id"), str):
        return "not an experiment's record ({\"id\", \"params\", \"created\"})"
    params, problems = info["params"], []
    derived = experiment_id(params)
    if derived != info["id"]:
        problems.append(f"its parameters give the id {derived}, not its recorded id {info['id']}")
    for rel, attrs in stores:
        for key, mine, theirs in config_mismatch(params, attrs):
            problems.append(f"{key} is {_text(mine)} in it, {_text(theirs)} in the configuration {rel} was "
                            "computed with")
    if not problems:
        return None
    return ("; ".join(problems) + ": the record was changed or copied from another experiment, so this "
            "experiment's results are neither opened nor written to; restore its experiment.json (or remove "
            "the folder: python -m pipeline gc --remove FOLDER)")


def _damaged_error(root: Path, rel: str, damaged: dict) -> "store.DamagedStore":
    return store.DamagedStore(Path(root) / rel, EXPERIMENT, damaged["problem"])


_DEFAULTS: dict = {}


_CONF_DIGEST: dict = {}


def conf_digest() -> str:
    """A hash of every file of conf/ (what the defaults are made of); read again
    only when a file's size or modification time changed."""
    import hashlib

    from . import __version__
    from .config import CONF_DIR

    files = sorted(CONF_DIR.rglob("*.yaml"))
    stats = tuple((p, p.stat().st_size, p.stat().st_mtime_ns) for p in files)
    if _CONF_DIGEST.get("stats") != stats:
        h = hashlib.sha256(__version__.encode())
        for p in files:
            h.update(p.relative_to(CONF_DIR).as_posix().encode())
            h.update(p.read_bytes())
        _CONF_DIGEST.update(stats=stats, digest=h.hexdigest()[:16])
    return _CONF_DIGEST["digest"]


def default_params(cat: dict | None = None, run_params: dict | None = None) -> dict:
    """The identity of conf/'s defaults: composed once per process, or taken from
    the catalogue ``cat`` when it recorded them for the same conf/ files (so a
    listing needs neither Hydra nor the stage modules), or ``run_params``: the
    identity of a run its caller knows to be the defaults' (a command line
    that changes no identity key, ``overrides_keep_identity``)."""
    digest = conf_digest()
    if _DEFAULTS.get("conf") == digest:
        return _DEFAULTS["params"]
    recorded = (cat or {}).get("defaults") or {}
    if recorded.get("conf") == digest:
        params = recorded["params"]
    elif run_params is not None:
        params = run_params
    else:
        from .config import compose

        params = identity_params(compose())
    _DEFAULTS.update(conf=digest, params=params)
    return params


def overrides_keep_identity(hydra_cfg) -> bool:
    """A Hydra run (``hydra_cfg``: its ``hydra`` node) composed conf/config.yaml,
    from conf/ alone, with overrides that name no identity key, no group of one
    and no key inside one (``feed``, ``stage``, ``store.*``, ``cluster.*`` keep
    it; ``joint=linear``, ``joint.preload=...``, ``timedomain.dt=...``, another
    primary config (``-cn``, ``-cd``) or search path do not): its identity is
    the defaults' (``run.run(..., own_defaults=True)``)."""
    from .config import from_conf_alone

    sources = [(src.provider, src.schema, src.path) for src in hydra_cfg.runtime.config_sources]
    if hydra_cfg.job.config_name != "config" or not from_conf_alone(sources) or list(hydra_cfg.searchpath):
        return False
    keys = identity_keys()
    for item in hydra_cfg.overrides.task:
        key = item.split("=", 1)[0].lstrip("+~").strip()
        group, _, package = key.partition("@")
        for part in (group, package):
            if part and any(k == part or k.startswith(part + ".") or part.startswith(k + ".") for k in keys):
                return False
        if not group:
            return False
    return True


def _same(a, b) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return a == b or abs(a - b) <= 1e-12 * max(abs(a), abs(b))
    return a == b


def differing(params: dict, reference: dict) -> dict:
    """The parameters of ``params`` that differ from ``reference``."""
    return {k: v for k, v in params.items() if k not in reference or not _same(v, reference[k])}


def _text(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value):
        return value[:8]  # a content hash
    return str(value)


def describe(diff: dict) -> str:
    """``cutting.ks=2000, joint.preload=105`` (or ``defaults``)."""
    return ", ".join(f"{k}={_text(v)}" for k, v in diff.items()) or "defaults"


def _folder_name(diff: dict) -> tuple[str, bool]:
    """(folder name, complete): the differing parameters; cut at 64 characters."""
    name = "+".join(f"{k}={_text(v)}" for k, v in diff.items()) or "defaults"
    safe = "".join(c if c.isalnum() or c in "=.+-_" else "_" for c in name)
    return (safe, True) if len(safe) <= 64 else (safe[:64], False)


# ---------------------------------------------------------------------------
# the store root
# ---------------------------------------------------------------------------
def find_root(root=None) -> Path:
    """The store root: ``root`` if given, else the environment variable
    ``SLOP_STORE``, else ``data/`` of the project folder found upward from the
    current directory (the one with ``conf/config.yaml``), else ``./data``."""
    import os

    if root is not None:
        return _local(root)
    if os.environ.get(ENV_ROOT):
        return _local(os.environ[ENV_ROOT])
    here = Path.cwd().resolve()
    for d in (here, *here.parents):
        if (d / "conf" / "config.yaml").is_file() and (d / "pipeline").is_dir():
            return d / "data"
    return here / "data"


def _local(root) -> Path:
    """A local path from a path or a ``file://`` URL; other URLs are refused
    here (the store writes with renames and file locks, which object stores do
    not have: see README, "Object storage")."""
    text = str(root)
    if text.startswith("file://"):
        return Path(text[len("file://"):])
    if "://" in text:
        raise ConfigError(f"store.root={text!r}: only local folders (or file:// URLs) can hold a store that "
                          "the pipeline writes; open stores on object storage read-only with "
                          "pipeline.open_remote(URL) (README, 'Object storage')")
    return Path(text)


def check_writable(root: Path) -> None:
    """Refuse (``ConfigError`` naming ``store.root``) a store root a run cannot
    write into: on a read-only file system, or a folder this user may not
    write (the root, or the nearest folder above it that exists, where the
    run would make it). A run writes its catalogue, locks and results there,
    and failed at the first lock with a traceback; a read-only store is read
    with ``pipeline.load``, ``list`` and ``check``."""
    import os

    root = Path(root)
    here = root
    while not here.exists() and here != here.parent:
        here = here.parent
    if not here.is_dir():
        raise ConfigError(f"store.root={root}: {here} is not a folder")
    try:
        read_only = bool(os.statvfs(here).f_flag & os.ST_RDONLY)
    except (OSError, AttributeError):  # no statvfs (Windows): the access check below
        read_only = False
    if read_only or not os.access(here, os.W_OK | os.X_OK):
        why = "is on a read-only file system" if read_only else "is not writable by this user"
        raise ConfigError(f"store.root={root}: {here} {why}, and a run writes its results, catalogue and locks "
                          "into the store root; use another store.root (a store there is read with "
                          "pipeline.load(..., root=...), `python -m pipeline list --root` and `check`)")


# ---------------------------------------------------------------------------
# the catalogue
# ---------------------------------------------------------------------------
class Catalog:
    """The experiments of one store root (``catalog.json``)."""

    def __init__(self, root):
        self.root = Path(root)
        self.path = self.root / CATALOG

    # -- reading ------------------------------------------------------------------
    def read(self) -> dict:
        """The catalogue; rebuilt in memory when missing or damaged (``rebuilt``
        is then set in it)."""
        try:
            cat = store.read_json(self.path)
            if cat is not None and (cat.get("format") != FORMAT or not isinstance(cat.get("experiments"), dict)
                                    or not self._holds(cat)):
                cat = None
        except store.DamagedStore:
            cat = None
        if cat is None:
            cat = self.rebuild()
            cat["rebuilt"] = True
        return cat

    def _holds(self, cat: dict) -> bool:
        """Every entry's parameters give its id (an entry edited by hand does
        not), and every record found damaged is as it was then (one restored
        since makes the catalogue be rebuilt, and it is listed again)."""
        from .context import digest

        for eid, entry in cat["experiments"].items():
            if not isinstance(entry, dict) or experiment_id(entry.get("params")) != eid:
                return False
        damaged = cat.get("damaged", {})
        if not isinstance(damaged, dict):
            return False
        for rel, d in damaged.items():
            try:
                info = store.read_json(self.root / rel / EXPERIMENT)
            except store.DamagedStore:
                info = "unreadable"
            if not isinstance(d, dict) or digest(info) != d.get("record"):
                return False
        return True

    def rebuild(self) -> dict:
        """The catalogue from the experiments' ``experiment.json`` and their stores'
        attributes. A record that cannot be trusted (``record_problem``: its
        parameters do not give its id, or its stores were computed with other
        values) is not an experiment of the catalogue: it is kept under
        ``damaged`` by its folder, so that no run writes into it and no lookup
        opens it (``_refuse_damaged``)."""
        from .context import digest

        exps, damaged = {}, {}
        candidates = [self.root / EXPERIMENT, *sorted((self.root / "experiments").glob(f"*/{EXPERIMENT}"))]
        for path in candidates:
            try:
                info = store.read_json(path)
            except store.DamagedStore:
                continue
            if not isinstance(info, dict) or "id" not in info:  # not a record (check says so): 5, "idle", []
                continue
            folder = path.parent
            rel = folder.relative_to(self.root).as_posix() or "."
            stores = [(zarr_dir, store.root_attrs(zarr_dir)) for zarr_dir in experiment_stores(folder)]
            problem = record_problem(info, [(z.relative_to(folder).as_posix(), a) for z, a in stores])
            if problem is not None:
                params = info.get("params") if isinstance(info.get("params"), dict) else {}
                damaged[rel] = {"id": str(info.get("id")), "derived": experiment_id(params), "params": params,
                                "problem": problem, "record": digest(info)}
                continue
            entry = {"dir": rel, "params": info["params"],
                     "created": info.get("created", ""), "updated": info.get("created", ""),
                     "feeds": {}, "stages": {}, "caches": {}}
            for zarr_dir, attrs in stores:
                if not attrs or "stage" not in attrs:
                    continue
                record = {"key": attrs.get("input_key"), "complete": bool(attrs.get("complete", True)),
                          "numbers": json.loads(attrs.get("headline", "{}")), "bytes": _size(zarr_dir)}
                entry["caches"].update(json.loads(attrs.get("caches", "{}")))
                if zarr_dir.parent.name.startswith("feed-"):
                    feed = zarr_dir.parent.name[len("feed-"):]
                    entry["feeds"].setdefault(feed, {})[attrs["stage"]] = record
                else:
                    entry["stages"][attrs["stage"]] = record
            exps[info["id"]] = entry
        caches = {p.relative_to(self.root).as_posix(): _size(p) for p in sorted(self.root.glob("cache/*/*.zarr"))}
        return {"format": FORMAT, "experiments": exps, "caches": caches, **({"damaged": damaged} if damaged else {})}

    def write(self, cat: dict) -> None:
        cat = {k: v for k, v in cat.items() if k != "rebuilt"}
        if "conf" in _DEFAULTS:  # what conf/'s defaults are, for listings without Hydra
            cat["defaults"] = {"conf": _DEFAULTS["conf"], "params": _DEFAULTS["params"]}
        # one line: json's C encoder (an indented dump is made in Python, 4x slower at every run's record;
        # `python -m json.tool catalog.json` shows it indented)
        store.write_text(self.path, json.dumps(cat, sort_keys=True))

    @contextmanager
    def editing(self):
        """Read-modify-write under the catalogue's lock."""
        with store.lock(self.path, wait=60):
            cat = self.read()
            yield cat
            self.write(cat)

    # -- experiments --------------------------------------------------------------
    def ensure(self, cfg, params: dict | None = None, *,
               own_defaults: bool = False) -> tuple[str, Path, dict, bool]:
        """(id, folder, catalogue entry, new) of the experiment of ``cfg``
        (``params``: its identity, when the caller has it), created if new
        (``own_defaults``: the caller knows ``cfg``'s identity to be the
        defaults', see ``default_params``). ``new``: this call created it, which
        only the call itself can tell (under the catalogue's lock), so that a run
        that then fails before writing into it can take it back (``discard``)."""
        params = identity_params(cfg) if params is None else params
        eid = experiment_id(params)
        with store.lock(self.path, wait=60):  # read-modify-write (waits for a gc), written only when it changes
            cat = self.read()
            exps = cat["experiments"]
            if eid in exps:
                if cat.get("rebuilt"):
                    self.write(cat)
                return eid, self.root / exps[eid]["dir"], exps[eid], False
            _refuse_damaged(self.root, cat, eid)
            defaults = default_params(cat, run_params=params if own_defaults else None)
            adopted = self._adopt(exps, eid, params, defaults)
            if adopted is not None:
                self.write(cat)
                return eid, adopted, exps[eid], False
            diff = differing(params, defaults)
            taken = {e["dir"] for e in exps.values()} | set(cat.get("damaged", {}))

            def free(rel: str) -> bool:  # no record there, or this experiment's own that a killed run left
                return rel not in taken and (not (self.root / rel / EXPERIMENT).exists()
                                             or self._left_by_a_killed_run(rel, eid))

            if not diff and free("."):
                rel = "."
            else:
                name, whole = _folder_name(diff)
                rel = f"experiments/{name}"
                if not whole or not free(rel):
                    rel = f"{rel}-{eid}"
            folder = self.root / rel
            now = time.strftime("%Y-%m-%dT%H:%M:%S")
            store.write_text(folder / EXPERIMENT, json.dumps(
                {"id": eid, "params": params, "created": now}, indent=1, sort_keys=True))
            exps[eid] = {"dir": rel, "params": params, "created": now, "updated": now,
                         "feeds": {}, "stages": {}, "caches": {}}
            self.write(cat)
            return eid, folder, exps[eid], True

    def _left_by_a_killed_run(self, rel: str, eid: str) -> bool:
        """The folder ``rel`` holds this experiment's own record (``eid``, its
        parameters giving it) that the catalogue does not list, and no store:
        a run killed (or interrupted) between writing the record and the
        catalogue left it. ``ensure`` takes it as the experiment's folder again;
        it made another, ``<name>-<id>`` (the defaults' experiment left the
        root for ``experiments/defaults``), and the first stayed behind,
        unlisted, with the same id."""
        folder = self.root / rel
        try:
            info = store.read_json(folder / EXPERIMENT)
        except store.DamagedStore:
            return False
        return (isinstance(info, dict) and info.get("id") == eid and isinstance(info.get("params"), dict)
                and experiment_id(info["params"]) == eid and not experiment_stores(folder))

    def discard(self, eid: str, made: dict) -> bool:
        """Remove the experiment ``eid`` again, which a run created (``made``: its
        catalogue entry as created) and which ended in an error before anything
        was written into it: a refusal that can only come once the experiment is
        placed (an unreachable cluster.address of a study, a stage run alone
        without its inputs) otherwise left an empty experiment behind, listed with
        nothing complete. Removed only when it is still the entry that run made
        (the same folder and creation time: not one made again since), records no
        stage and no cache, its folder holds nothing but its ``experiment.json``,
        lock files and empty folders (never a store, nor any other file), and no
        other run uses it: under the catalogue's lock and then the experiment's
        in-use lock taken exclusively without waiting, in ``gc``'s order, so a run
        of the same experiment that found it meanwhile either holds it (and it is
        kept) or, on taking it, finds it gone and makes it again
        (``run._still_there``). Returns whether it was removed."""
        from filelock import Timeout

        with store.lock(self.path, wait=60):
            cat = self.read()
            entry = cat["experiments"].get(eid)
            if (entry is None or entry.get("dir") != made.get("dir") or entry.get("created") != made.get("created")
                    or entry.get("stages") or any(entry.get("feeds", {}).values()) or entry.get("caches")):
                return False
            locks = self.root / ".locks"
            if locks.is_symlink() or (locks / f"{eid}.db").is_symlink():  # as in_use: never a lock through a link
                return False
            try:
                with _held_alone(self.root, [eid]):
                    left = _unwritten(self.root, entry["dir"])
                    if left is None:
                        return False
                    files, folders = left
                    for path in files:
                        path.unlink()
                    for folder in folders:  # the deepest first; one that is not empty is kept
                        try:
                            folder.rmdir()
                        except OSError:
                            pass
                    del cat["experiments"][eid]
                    self.write(cat)
            except Timeout:  # another run of this experiment holds it
                return False
        return True

    def _adopt(self, exps: dict, eid: str, params: dict, defaults: dict) -> Path | None:
        """An experiment recorded before some identity keys existed (a stage added
        since) is this one when it agrees on every key it records and ours are
        the defaults on the keys it lacks (the defaults are what the new stages
        would have run with there): it is re-keyed in place, its folder and
        results kept (every store checks its own inputs anyway)."""
        for old_id, entry in list(exps.items()):
            old = entry["params"]
            missing = set(params) - set(old)
            if not missing or set(old) - set(params):
                continue
            if all(_same(old[k], params[k]) for k in old) and all(_same(params[k], defaults.get(k)) for k in missing):
                entry = exps.pop(old_id)
                entry["params"] = params
                exps[eid] = entry
                folder = self.root / entry["dir"]
                store.write_text(folder / EXPERIMENT, json.dumps(
                    {"id": eid, "params": params, "created": entry.get("created"), "was": old_id}, indent=1,
                    sort_keys=True))
                return folder
        return None

    def record(self, eid: str, records: list[tuple[str, float | None, dict, dict | None]]) -> None:
        """Note finished stages of an experiment, in one edit: (stage, feed or None
        when not per feed, what the catalogue keeps of its store, {name: path} of
        the shared caches it used)."""
        with self.editing() as cat:
            entry = cat["experiments"].get(eid)
            if entry is None:
                return
            for stage, feed, info, caches in records:
                if feed is None:
                    entry["stages"][stage] = info
                else:
                    entry["feeds"].setdefault(repr(float(feed)), {})[stage] = info
                for name, path in (caches or {}).items():
                    rel = Path(path).relative_to(self.root).as_posix()
                    entry["caches"][name] = rel
                    cat.setdefault("caches", {})[rel] = _size(Path(path)) if Path(path).exists() else 0
            entry["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")


def _refuse_damaged(root: Path, cat: dict, eid: str | None = None, params: dict | None = None) -> None:
    """Refuse (``store.DamagedStore`` naming the folder and what is wrong) when
    a record the catalogue found damaged may be the experiment ``eid`` (its
    recorded id or the one its parameters give) or match ``params``."""
    for rel, d in sorted(cat.get("damaged", {}).items()):
        recorded = d.get("params") or {}
        if eid is not None and eid in (d.get("id"), d.get("derived")):
            raise _damaged_error(root, rel, d)
        if params is not None and all(_same(recorded.get(k), v) for k, v in params.items()):
            raise _damaged_error(root, rel, d)


def _unwritten(root: Path, rel: str) -> tuple[list[Path], list[Path]] | None:
    """What a run leaves in the experiment folder ``rel`` before any stage writes
    into it: (its ``experiment.json`` and lock files, its folders deepest
    first, ``experiments/`` last), or None when it holds anything else (a
    store, a figure, a link) or no record. Of the root experiment, its own
    paths only (record, ``feed-*``, ``studies``, stores and their locks),
    never the rest of the store root."""
    import os

    folder = root / rel
    tops = [folder] if rel != "." else [folder / EXPERIMENT, folder / "studies", *folder.glob("feed-*"),
                                        *folder.glob("*.zarr"), *folder.glob("*.zarr.lock")]
    paths = []
    for top in tops:
        if top.is_dir() and not top.is_symlink():
            for here, dirs, names in os.walk(top):  # links are not followed: they are listed, and refused below
                here = Path(here)
                paths += [here, *(here / n for n in names), *(here / d for d in dirs if (here / d).is_symlink())]
        elif top.exists() or top.is_symlink():
            paths.append(top)
    files, folders = [], []
    for path in paths:
        if path.is_symlink() or path.name.endswith(".zarr"):
            return None
        if path.is_dir():
            folders.append(path)
        elif path == folder / EXPERIMENT or path.name.endswith(".lock"):
            files.append(path)
        else:
            return None
    if folder / EXPERIMENT not in files:
        return None
    if rel != ".":
        folders.append(folder.parent)  # experiments/, removed only when no other experiment is in it
    return files, sorted(folders, key=lambda p: len(p.parts), reverse=True)


def _size(path: Path) -> int:
    """Bytes of a store: from its manifest's [size, hash] entries, or from the
    files on disk when it has none or an entry lists the alternatives a study
    template allows (a file still at its fill value or written)."""
    try:
        entries = list(store.read_manifest(path)["files"].values())
    except store.DamagedStore:
        entries = None
    if entries is not None and all(isinstance(e[0], int) for e in entries):
        return int(sum(size for size, _ in entries))
    return int(sum(p.stat().st_size for p in path.rglob("*") if p.is_file()))


def store_record(path: Path, key: str, numbers: dict, complete: bool = True) -> dict:
    """What the catalogue keeps of one store."""
    return {"key": key, "complete": complete, "numbers": numbers, "bytes": _size(path) if path.exists() else 0}


@contextmanager
def in_use(root: Path, eid: str):
    """Held by every run of the experiment (shared); ``gc`` needs it exclusively."""
    from filelock import ReadWriteLock

    locks = Path(root) / ".locks"
    locks.mkdir(parents=True, exist_ok=True)
    db = locks / f"{eid}.db"
    if db.is_symlink() or locks.is_symlink():
        raise store.StoreBusy(f"{db} is a symbolic link; refusing to use it as a lock (remove it)")
    with ReadWriteLock(db, is_singleton=False).read_lock():
        yield


# ---------------------------------------------------------------------------
# finding experiments (notebooks, command line)
# ---------------------------------------------------------------------------
def table(root=None):
    """Every experiment and feed of the store as a pandas DataFrame (one row per
    experiment and feed): identity, folder, the parameters that differ from
    the defaults (one column each and ``differs``), the complete and the
    incomplete stages, headline numbers and size. Reads only the catalogue."""
    import pandas as pd

    rows, attrs = listing(root)
    df = pd.DataFrame(rows)
    df.attrs.update(attrs)
    return df


def listing(root=None) -> tuple[list[dict], dict]:
    """The rows of ``table`` (dicts) and its attributes (``root``, ``rebuilt``,
    ``total_bytes``, ``damaged``: {folder: problem} of the records that cannot
    be trusted, ``record_problem``), without pandas (the index a run writes at its end)."""
    root = find_root(root)
    cat = Catalog(root).read()
    defaults = default_params(cat)
    rows = []
    for eid, e in sorted(cat["experiments"].items(), key=lambda kv: (kv[1]["dir"] != ".", kv[1]["dir"])):
        diff = differing(e["params"], defaults)
        shared = {name: rec for name, rec in e.get("stages", {}).items()}
        feeds = e.get("feeds") or {"": {}}
        for feed, stages in sorted(feeds.items()):
            allst = {**shared, **stages}
            nums = {}
            for rec in allst.values():
                nums.update(rec.get("numbers", {}))
            rows.append({
                "experiment": eid, "path": str(root / e["dir"] / (feed_label(float(feed)) if feed else "")),
                "feed": float(feed) if feed else np.nan, "differs": describe(diff), **diff,
                "complete": " ".join(s for s, r in allst.items() if r.get("complete")),
                "incomplete": " ".join(s for s, r in allst.items() if not r.get("complete")),
                "unstable_share": nums.get("unstable_share", np.nan),
                "min_b_crit_mm": nums.get("min_b_crit_mm", np.nan),
                "agreement": nums.get("agreement", np.nan),
                "unsafe_share": nums.get("unsafe_share", np.nan),
                "size_mb": sum(r.get("bytes", 0) for r in stages.values()) / 1e6,
                "updated": e.get("updated", ""),
            })
    damaged = {str(root / rel): d["problem"] for rel, d in sorted(cat.get("damaged", {}).items())}
    return rows, {"root": str(root), "rebuilt": bool(cat.get("rebuilt")), "total_bytes": total_size(root, cat),
                  "damaged": damaged}


def total_size(root: Path, cat: dict) -> int:
    """Bytes of every store in the catalogue, caches included (from the catalogue)."""
    n = 0
    for e in cat["experiments"].values():
        n += sum(r.get("bytes", 0) for r in e.get("stages", {}).values())
        n += sum(r.get("bytes", 0) for st in e.get("feeds", {}).values() for r in st.values())
    return n + sum(cat.get("caches", {}).values())


def select(root, params: dict) -> tuple[str, dict]:
    """(id, entry) of the one experiment matching ``params`` ({dotted key:
    value}): the experiment of the defaults with those values if it exists,
    else the only one whose parameters match them; refuses naming the
    parameters that tell several matches apart, or listing what exists; refuses
    naming the folder when a record that cannot be trusted may be the one
    (``_refuse_damaged``)."""
    cat = Catalog(root).read()
    exps = cat["experiments"]
    if not exps and not cat.get("damaged"):
        raise FileNotFoundError(f"no experiment in the store {root}: run `python -m pipeline` first")
    defaults = default_params(cat)
    unknown = [k for k in params if k not in defaults]
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown}: an experiment is found by its configuration keys, "
                         f"e.g. {', '.join(list(defaults)[:4])}, ...")
    # a whole number given for a float key (cutting.ks=2000) is that float, as the configuration reads it:
    # the id hashes the values' JSON, in which 2000 and 2000.0 differ
    params = {k: float(v) if isinstance(defaults[k], float) and isinstance(v, int) and not isinstance(v, bool)
              else v for k, v in params.items()}
    target = {**defaults, **params}
    eid = experiment_id(target)
    if eid in exps:
        return eid, exps[eid]
    _refuse_damaged(root, cat, eid, params)
    matches = {i: e for i, e in exps.items() if all(_same(e["params"].get(k), v) for k, v in params.items())}
    if len(matches) == 1:  # no experiment has the defaults for the keys not given: the only one that matches
        import warnings

        eid, entry = next(iter(matches.items()))
        other = {k: v for k, v in differing(entry["params"], defaults).items() if k not in params}
        wanted = f"{describe(params)} with the defaults for the keys not given" if params else "the defaults"
        differs = f"differs from the defaults in {describe(other)}" if other else "has the defaults otherwise"
        warnings.warn(f"no experiment of {root} has {wanted}; opening the only one that matches, {eid}, "
                      f"which {differs} (give those keys to make this explicit)",
                      UserWarning, stacklevel=4)
        return eid, entry
    if not matches:
        listing = "; ".join(f"{i}: {describe(differing(e['params'], defaults))}" for i, e in exps.items())
        raise FileNotFoundError(f"no experiment with {describe(params)} in {root}; the store has: {listing}")
    keys = sorted({k for e in matches.values() for k, v in e["params"].items()
                   if any(not _same(v, o["params"].get(k)) for o in matches.values())})
    raise ValueError(f"{len(matches)} experiments match {describe(params)}; they differ in {', '.join(keys)}: "
                     f"give those too (e.g. **{{{keys[0]!r}: ...}})")


def path_in(root: Path, entry: dict, name: str, feed: float | None, study: str | None = None) -> Path:
    """Path of the dataset ``name`` of an experiment entry (``study``: the study's name)."""
    from stages import registry

    # the stage that writes the dataset: by its store's name (a study's stores are named by the study)
    writers = {st.store: st for st in registry().values() if st.store} | {"study": registry()["study"]}
    stage = writers.get(name)
    if stage is None:
        raise ValueError(f"unknown dataset {name!r}: allowed are {', '.join(writers)}")
    if feed is not None and not stage.per_feed:
        # the same dataset whatever the feed: a feed= that chose nothing would read as "at that feed"
        raise ValueError(f"load({name!r}, feed={feed:g}): {name} does not depend on the feed (one dataset "
                         f"{'shared by the experiments' if stage.scope == 'cache' else 'per experiment'}); "
                         "call it without feed=")
    if name == "study":  # <experiment>/studies/<study>.zarr
        folder = root / entry["dir"] / "studies"
        have = sorted(p.name[:-len(".zarr")] for p in folder.glob("*.zarr")) if folder.is_dir() else []
        if study is None or not (folder / f"{study}.zarr").is_dir():
            raise FileNotFoundError(f"load('study', name=...): {'no study ' + repr(study) if study else 'name it'}; "
                                    f"this experiment has {', '.join(have) or 'no studies yet'} (run `python -m "
                                    "pipeline stage=study study=NAME`)")
        return folder / f"{study}.zarr"
    if stage.scope == "cache":
        rel = entry.get("caches", {}).get(name)
        if rel is None:
            raise FileNotFoundError(f"the experiment has no {name} cache yet: run its stages first")
        return root / rel
    folder = root / entry["dir"]
    if not stage.per_feed:
        return folder / f"{name}.zarr"
    feeds = sorted(float(f) for f in entry.get("feeds", {}))
    if feed is None:
        raise ValueError(f"load({name!r}) needs the feed, e.g. feed={feeds[0] if feeds else 0.04}"
                         + (f" (this experiment has feeds {', '.join(f'{f:g}' for f in feeds)} mm/rev)"
                            if feeds else ""))
    feeds_allowed = key_domain("feed")
    low, high = feeds_allowed.lo, feeds_allowed.hi
    if not low <= float(feed) <= high:  # a feed no run makes: the run it would suggest is refused
        h = float(feed)
        in_mm = f"; {h:g} m/rev is feed={h * 1000:g} mm/rev" if low <= h * 1000 <= high else ""
        raise ValueError(f"load({name!r}, feed={h:g}): the feed is in mm/rev, from {low:g} to {high:g} "
                         f"(as the run's feed){in_mm}; this experiment has feeds "
                         f"{', '.join(f'{f:g}' for f in feeds) or 'none yet'} mm/rev")
    path = folder / feed_label(feed) / f"{name}.zarr"
    if not path.exists():
        # the feeds as their folders name them (shortest repr): with %g, feed=0.040000001 read
        # "the experiment has feeds 0.04; run feed=0.04"
        raise FileNotFoundError(f"{path} does not exist: the experiment has feeds "
                                f"{', '.join(repr(f) for f in feeds) or 'none yet'} mm/rev; run "
                                f"`python -m pipeline feed={float(feed)!r}` with its parameters")
    return path


def load(dataset: str, /, feed: float | None = None, root=None, name: str | None = None, incomplete: bool = False,
         **params):
    """Open one dataset of one experiment (lazily, after checking the store is whole);
    ``load("study", name=...)``: a study of the experiment. A store still being
    filled (a sweep or a study interrupted, ``complete`` false) is refused,
    unless ``incomplete``: then what is not done yet is NaN (``_open``)."""
    root = find_root(root)
    _, entry = select(root, params)
    path = path_in(root, entry, dataset, feed, study=name)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: run `python -m pipeline` first")
    return _open(root, entry, path, incomplete=incomplete)


def _open(root: Path, entry: dict, path: Path, *, incomplete: bool = False):
    """A store of an experiment, verified whole; one of its own folder
    (``experiment_stores``: not a shared cache) also computed with the
    experiment's parameters (its ``config``), else ``store.DamagedStore``
    naming the keys. A store whose ``complete`` attribute is false (its
    ``done`` says which cuts or points are) is refused, since what is not done
    reads as a plausible value (a sweep's cut not yet run reads unstable);
    ``incomplete``: opened with every variable that spans ``done``'s dims NaN
    where it is not done."""
    man = store.verify(path)
    ds = store.open_zarr(path, man)  # every chunk checked as it is read, also at a later .load()
    if Path(path) in experiment_stores(root / entry["dir"]):
        wrong = config_mismatch(entry["params"], ds.attrs)
        if wrong:
            raise store.DamagedStore(path, "zarr.json", "computed with " + ", ".join(
                f"{k}={_text(theirs)}" for k, _, theirs in wrong) + f", but its experiment ({root / entry['dir']}) "
                "records " + ", ".join(f"{k}={_text(mine)}" for k, mine, _ in wrong) + "; not opened")
    folder = Path(path).parent.name
    labelled = feed_of_label(folder)
    if labelled is not None and Path(path).parent.parent == root / entry["dir"]:
        # a store copied or moved into another feed's folder: never its results as this feed's
        held = set(stored_feeds(ds).values())
        if held != {labelled}:
            raise store.DamagedStore(path, "zarr.json", f"holds the results of feed {', '.join(map(repr, held)) or 'none'}"
                                     f" mm/rev, but is in {folder}: copied or moved from another feed's folder; "
                                     "not opened (remove it; a run of this feed computes it again)")
    if ds.attrs.get("complete", True) is False:
        # `done` read now, the data later: a block's chunks are written before its done chunk, so every cut
        # done by now has its data by the time it is read; read lazily together, a still-running sweep could
        # give a cut's data chunk from before its block was written (`stable` False: unstable) and its done
        # chunk from after
        if "done" in ds:
            ds["done"] = ds["done"].load()  # the dataset's done is the one its data are masked by
        done = ds["done"].astype(bool) if "done" in ds else None
        count = f" ({int(done.sum())} of {done.size} done)" if done is not None else ""
        if not incomplete:
            raise store.IncompleteStore(
                f"{path} is incomplete{count}: a run was interrupted or is still going; rerun it to finish "
                "(the same command resumes), or load(..., incomplete=True) to open it with what is not done as NaN")
        if done is not None:
            for name in list(ds.data_vars):
                var = ds[name]
                if name != "done" and set(done.dims) <= set(var.dims):
                    ds[name] = var.where(done).assign_attrs(var.attrs)
    return ds


def stack(name: str, along: str, feed: float | None = None, root=None, variables=None, **params):
    """One dataset of every experiment matching ``params`` that differ in
    ``along`` (a configuration key), stacked along it as a labelled coordinate
    (named by its last part, e.g. ``ks`` for ``cutting.ks``, with units)."""
    import xarray as xr

    root = find_root(root)
    cat = Catalog(root).read()
    defaults = default_params(cat)
    if along not in defaults:
        raise ValueError(f"along={along!r}: not a parameter of the experiments (e.g. cutting.ks, joint.preload)")
    members = [(e["params"][along], e) for e in cat["experiments"].values()
               if all(_same(e["params"].get(k), v) for k, v in params.items())]
    _refuse_damaged(root, cat, params=params)
    if not members:
        raise FileNotFoundError(f"no experiments with {describe(params)} in {root}")
    varying = sorted({k for _, e in members for k, v in e["params"].items() if k != along
                      and any(not _same(v, o["params"].get(k)) for _, o in members)})
    if varying:
        raise ValueError(f"the experiments with {describe(params) if params else 'any parameters'} also differ in "
                         f"{', '.join(varying)}: fix those too (e.g. **{{{varying[0]!r}: ...}})")
    values = [v for v, _ in members]
    kinds = {"list" if isinstance(v, (list, tuple, dict)) else "null" if v is None else
             "text" if isinstance(v, str) else "number" for v in values}
    if "list" in kinds:
        raise ValueError(f"along={along!r}: a list-valued key ({_text(values[0])}); a stack's coordinate holds one "
                         f"number or name per experiment: stack along a scalar key, or load(...) each experiment")
    if len(kinds) > 1:
        raise ValueError(f"along={along!r}: the experiments hold {' and '.join(sorted(kinds))} values of it "
                         f"({', '.join(sorted(map(_text, values)))}): a coordinate of one kind only; "
                         "select them with the other parameters")
    if len(set(values)) != len(values):
        raise ValueError(f"several experiments have the same {along}; fix the parameters that tell them apart")
    members.sort(key=lambda m: m[0])
    parts, labels = [], []
    for value, entry in members:
        ds = _open(root, entry, path_in(root, entry, name, feed))
        if variables is not None:
            ds = ds[list(variables)]
        parts.append(ds)
        labels.append(f"{along}={_text(value)} ({root / entry['dir']})")
    parts = _same_grids(parts, labels, name, along)
    coord = along.split(".")[-1]
    parts = [ds.expand_dims({coord: [value]}) for ds, (value, _) in zip(parts, members)]
    out = xr.concat(parts, dim=coord, combine_attrs="drop_conflicts", join="exact")
    law = members[0][1]["params"].get("joint.law")  # one law: experiments that differ in it are refused above
    out[coord].attrs.update({"units": key_units(along, law=law if along.startswith("joint.") else None),
                             "long_name": f"configuration key {along}"})
    return out


def _same_grids(parts: list, labels: list[str], name: str, along: str) -> list:
    """The datasets ``parts`` of ``stack``, on one grid: every dimension the
    same coordinates in each, else ``ValueError`` naming the dimension and
    each experiment's grid. Stacking them as they are would align the grids
    (xarray's outer join) and fill the cells one lacks with NaN, which reads as
    a result (``b_crit`` NaN: no unstable chip width in range; ``stable``
    turned to floats). The one exception is ``load`` of the caches, which
    reach the largest cut load of their experiment (a smaller ``cutting.ks``,
    fewer loads) on the same load step: they are cut to the loads all of them
    hold, with a ``UserWarning`` saying so."""
    import warnings

    from functools import reduce

    dims = sorted({d for ds in parts for d in ds.dims})
    for dim in dims:
        idx = [ds.indexes.get(dim) if dim in ds.dims else None for ds in parts]
        sizes = [ds.sizes.get(dim) for ds in parts]
        if all(i is not None for i in idx) and all(i.equals(idx[0]) for i in idx):
            continue
        if all(i is None for i in idx) and all(s is not None and s == sizes[0] for s in sizes):
            continue
        if dim == "load" and all(i is not None for i in idx):
            common = reduce(lambda a, b: a.intersection(b), idx)
            if len(common):
                parts = [ds.sel(load=common.sort_values()) for ds in parts]
                warnings.warn(f"stack({name!r}, along={along!r}): the experiments' caches reach different loads; "
                              f"stacked on the {len(common)} loads all of them hold, {common.min():g} to "
                              f"{common.max():g} N", UserWarning, stacklevel=4)
                continue

        def grid(i, s):
            if s is None:
                return f"no {dim}"
            if i is None or not len(i):
                return f"{s} values"
            step = f", step {i[1] - i[0]:g}" if len(i) > 1 and np.issubdtype(i.dtype, np.number) else ""
            return f"{len(i)} values from {i[0]:g} to {i[-1]:g}{step}" if np.issubdtype(i.dtype, np.number) \
                else f"{len(i)} values"
        grids = "; ".join(f"{lab}: {grid(i, s)}" for lab, i, s in zip(labels, idx, sizes))
        raise ValueError(f"stack({name!r}, along={along!r}): the experiments' {dim} grids differ ({grids}); "
                         f"stacked, the cells one of them lacks would be NaN, which reads as a result (b_crit NaN: "
                         f"no unstable chip width in range), so they are not stacked: compare experiments with "
                         f"the same grid, or load them one by one (pipeline.load)")
    return parts


# ---------------------------------------------------------------------------
# housekeeping
# ---------------------------------------------------------------------------
def gc(root=None, *, remove=(), older_than_days: float | None = None, dry_run: bool = False,
       echo=print, missed: list | None = None) -> list[str]:
    """Remove the experiments named in ``remove`` (ids, folder names, or
    folders as paths, as ``list`` prints them) and those not updated for
    ``older_than_days``; never one being written (its in-use lock is held).
    Caches no remaining experiment uses are removed with them, but for one a
    run holds (its lock: a run whose entry does not record it yet), which is
    kept: refused there, gc had removed the folders and then failed with a
    traceback before writing the catalogue, which kept listing them. Returns the ids
    removed, and the folders (relative to the root) of the damaged records
    removed (``python -m pipeline gc`` then writes the store's index anew).
    It also removes, anywhere under the root, the temporary files of writes
    killed before their rename (``store.leftovers_under``; a write in progress
    keeps its own), and says so.

    A damaged record (under ``damaged``: ``record_problem``) is removed only
    when its folder is named: what cannot be trusted is its record, so neither
    its id (it may be another experiment's, copied) nor its dates say which
    experiment it is or how old; naming its id or an age says so, naming the
    folder and what to type, and removes nothing of it. It is removed under
    the in-use locks of its recorded id and of the id its parameters give
    (a run that took one before the record was edited may still be writing it).
    ``missed``: a list to which each name of ``remove`` that removed nothing is
    appended (matched nothing, a run held it, a damaged record's id), so that
    the command line can exit 1 rather than 0 for a removal that did not
    happen."""
    from filelock import Timeout

    root = find_root(root)
    catalog = Catalog(root)
    removed, names = [], list(remove)
    with catalog.editing() as cat:
        exps = cat["experiments"]
        damaged = cat.get("damaged", {})
        found = set()  # the names that meant something
        done = set()  # the names that removed something (or would, dry_run)
        now = time.time()
        for eid, e in list(exps.items()):
            named = [n for n in names if n == eid or _names_folder(root, e["dir"], n)]
            found.update(named)
            old = False
            if older_than_days is not None and e.get("updated"):
                age = now - time.mktime(time.strptime(e["updated"], "%Y-%m-%dT%H:%M:%S"))
                old = age > older_than_days * 86400
            if not (named or old):
                continue
            try:
                with _held_alone(root, [eid]):
                    if not dry_run:
                        _remove_experiment(root, e)
                        del exps[eid]
            except Timeout:
                echo(f"skipped {eid} ({e['dir']}): a run is writing it")
                continue
            removed.append(eid)
            done.update(named)
            echo(f"{'would remove' if dry_run else 'removed'} {eid} ({e['dir']})")
        for rel, d in sorted(damaged.items()):
            where, ids = root / rel, [i for i in (d.get("id"), d.get("derived")) if _an_id(i)]
            named = [n for n in names if _names_folder(root, rel, n)]
            found.update(named)
            if not named:
                for n in names:
                    if n in (d.get("id"), d.get("derived")):
                        found.add(n)
                        echo(f"not removed by the id {n}: the damaged record {where} (whose record gives that id, "
                             "recorded or derived from its parameters), since a damaged record's id cannot be "
                             "trusted (it may be another experiment's, copied); to remove that folder, name it: "
                             f"{gc_command(root, rel)}")
                if older_than_days is not None:
                    echo(f"skipped the damaged record {where}: its dates are its record's, which cannot be trusted "
                         f"({d['problem']}); to remove that folder, name it: {gc_command(root, rel)}")
                continue
            what = _what_is_removed(where, rel)
            try:
                with _held_alone(root, ids):
                    if not dry_run:
                        _remove_experiment(root, {"dir": rel})
                        del damaged[rel]
            except Timeout:
                echo(f"skipped the damaged record {where}: a run is writing it (the in-use lock of "
                     f"{' or '.join(ids)} is held)")
                continue
            removed.append(rel)
            done.update(named)
            echo(f"{'would remove' if dry_run else 'removed'} the damaged record {where} (recorded id "
                 f"{d.get('id')}): {what}")
        if not damaged:
            cat.pop("damaged", None)
        for n in names:
            if n not in found:
                echo(_unknown_name(root, n))
        if missed is not None:
            missed.extend(n for n in dict.fromkeys(names) if n not in done)
        used = {rel for e in exps.values() for rel in e.get("caches", {}).values()}
        for kind in ("linearization", "lobes"):
            for p in sorted((root / "cache" / kind).glob("*.zarr")):
                rel = p.relative_to(root).as_posix()
                if removed and rel not in used and not dry_run:
                    try:  # a run that holds it (it found the cache before its entry records it) keeps it
                        with store.lock(p, wait=0):
                            shutil.rmtree(p)
                    except store.StoreBusy:
                        echo(f"kept the cache {rel}: a run is using it (a later gc removes it if no experiment "
                             "records it by then)")
                        continue
                    cat.get("caches", {}).pop(rel, None)
                    echo(f"removed unused cache {rel}")
    sweep_leftovers(root, dry_run=dry_run, echo=echo)
    return removed


def sweep_leftovers(root, *, dry_run: bool = False, echo=print) -> list[Path]:
    """Remove (``dry_run``: only name) the temporary files of writes killed
    before their rename anywhere under the store root (``store.leftovers_under``;
    a write in progress keeps its own, and a dry run does not name it: its
    writer's lock is tried as the real gc tries it), saying so for each."""
    found = store.leftovers_under(find_root(root), remove=True, dry_run=dry_run)
    for path in found:
        echo(f"{'would remove' if dry_run else 'removed'} {path}: the temporary file of a write killed before its "
             "rename (never read as data)")
    return found


def gc_command(root: Path, name: str) -> str:
    """The command that removes ``name`` (an id or a folder) from the store
    ``root``, ready to paste into a shell: a root or folder with a space (or
    another character a shell splits or expands at) is quoted."""
    import shlex

    return f"python -m pipeline gc --root {shlex.quote(str(root))} --remove {shlex.quote(str(name))}"


def _names_folder(root: Path, rel: str, name: str) -> bool:
    """``name``, as a user gives it, is the experiment folder ``rel`` (relative
    to ``root``, ``.`` for the root's own): as the catalogue records it
    (``experiments/<name>``), by its last part, or as a path (absolute, or
    relative to the current directory: what ``list`` prints). A plain word is
    never taken for the root's experiment, which has no name of its own."""
    if name == rel or (rel != "." and name == Path(rel).name):
        return True
    if not name or ("/" not in name and name != "."):
        return False
    return Path(name).resolve() == (Path(root) / rel).resolve()


def _unknown_name(root: Path, name: str) -> str:
    """What gc says of a name that is neither an experiment's id or folder nor
    a damaged record's folder. A folder with an ``experiment.json`` that the
    catalogue does not know (one that is no record at all, not a JSON object
    with an id, is left out of it) is named as such, with where to see why,
    rather than said not to be there."""
    candidates = [root / "experiments" / name, root / name] + ([Path(name)] if "/" in name else [])
    for folder in candidates if name else []:
        if (folder / EXPERIMENT).is_file() and folder.resolve().is_relative_to(Path(root).resolve()):
            return (f"{folder} holds an {EXPERIMENT} that the catalogue does not know (`python -m pipeline check "
                    f"{root}` says why), so gc does not remove it; restore the record, or remove the folder by hand")
    return (f"nothing named {name} in {root}: name an experiment by its id or its folder (`python -m pipeline "
            "list` shows both, and the folders of the records it does not list)")


def _an_id(eid) -> bool:
    """An id as ``experiment_id`` makes them (12 hex digits): the only ones a
    run's in-use lock is named by; a damaged record's id may be anything, and
    is never made into a lock's path."""
    return isinstance(eid, str) and len(eid) == 12 and all(c in "0123456789abcdef" for c in eid)


@contextmanager
def _held_alone(root: Path, ids):
    """The in-use locks of ``ids`` (``in_use``), each held exclusively for the
    block; ``filelock.Timeout`` at once when a run holds one."""
    from contextlib import ExitStack

    from filelock import ReadWriteLock

    (root / ".locks").mkdir(parents=True, exist_ok=True)
    with ExitStack() as held:
        for eid in dict.fromkeys(ids):
            held.enter_context(ReadWriteLock(root / ".locks" / f"{eid}.db", is_singleton=False).write_lock(
                timeout=0, blocking=False))
        yield


def _what_is_removed(folder: Path, rel: str) -> str:
    """What removing an experiment's folder takes, in words: the folder, or
    for the root's experiment its own files (the root holds the others)."""
    stores = experiment_stores(folder)
    what = f"{EXPERIMENT} and {len(stores)} store{'s' if len(stores) != 1 else ''}"
    if (folder / "studies").is_dir():
        what += " and its studies"
    return f"its folder ({what})" if rel != "." else f"its {what} at the root"


def _remove_experiment(root: Path, entry: dict) -> None:
    folder = root / entry["dir"]
    if entry["dir"] == ".":
        for p in [*folder.glob("feed-*"), *folder.glob("*.zarr"), folder / EXPERIMENT, folder / "studies"]:
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    else:
        shutil.rmtree(folder, ignore_errors=True)
