"""Store I/O: paths of the contract's datasets, atomic writes, attributes.

Every dataset carries ``config`` (the resolved configuration as YAML),
``pipeline_version`` and, for the cache, the key it was made with. Small
stores are written whole to a temporary directory beside the target and moved
into place, so a crash never leaves a half-written store under the real name.
"""
from __future__ import annotations

import os
import shutil
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import xarray as xr
from omegaconf import OmegaConf

from . import __version__
from .config import feed_label, to_yaml

# zarr 3 warns on every consolidated write that consolidation is not yet in the
# v3 spec; the stores are read by this package and xarray, which support it
warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part", category=UserWarning)

LINEARIZATION = "linearization.zarr"
LOBES = "lobes.zarr"
PER_FEED = {"slop": "slop.zarr", "timedomain": "timedomain.zarr", "comparison": "comparison.zarr"}


def root(cfg) -> Path:
    return Path(str(cfg.store.root))


def feed_dir(cfg, feed: float | None = None) -> Path:
    return root(cfg) / feed_label(cfg.feed if feed is None else feed)


def path_of(cfg, name: str, feed: float | None = None) -> Path:
    """Path of a dataset by contract name: linearization, lobes, impact, slop,
    timedomain, comparison (the last three per feed)."""
    if name in PER_FEED:
        return feed_dir(cfg, feed) / PER_FEED[name]
    return root(cfg) / f"{name}.zarr"


def variable(dims, data, units: str, long_name: str, **attrs) -> xr.Variable:
    return xr.Variable(dims, np.asarray(data), attrs={"units": units, "long_name": long_name, **attrs})


def stamp(ds: xr.Dataset, cfg, *, per_feed: bool = True, **attrs) -> xr.Dataset:
    """Attach the resolved configuration, the package version and extra attributes.
    Stores that do not depend on the feed (``per_feed=False``: the caches, the
    impact test) get the configuration without ``feed`` and ``stage``, which
    would only name whichever run wrote them last."""
    config = cfg
    if not per_feed:
        config = OmegaConf.masked_copy(cfg, [k for k in cfg.keys() if k not in ("feed", "stage")])
    ds.attrs.update({"config": to_yaml(config), "pipeline_version": __version__, **attrs})
    return ds


def write_atomic(ds: xr.Dataset, path: Path) -> Path:
    """Write ``ds`` as a complete zarr v3 store at ``path``, replacing any old one
    only once the new one is complete."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recover(path)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    old = path.with_name(f"{path.name}.old-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    for name in ds.variables:  # strings of coordinates etc. are fine; drop stale encodings
        ds[name].encoding = {}
    ds.to_zarr(tmp, mode="w", zarr_format=3, consolidated=True)
    if path.exists():
        path.rename(old)
    tmp.rename(path)
    shutil.rmtree(old, ignore_errors=True)
    return path


@contextmanager
def exclusive(path: Path):
    """Hold an advisory lock beside ``path`` for the block; a second process
    asking for the same store is refused at once (the lock dies with its holder,
    SIGKILL included)."""
    import fcntl

    from .config import ConfigError

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            raise ConfigError(f"{path} is being written by another run (pid {fh.read().strip() or '?'}); "
                              "wait for it to finish or use another store.root") from None
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def recover(path: Path) -> None:
    """Clean up after a writer that died between its two renames: put a complete
    old store back if the real name is missing, and remove the leftovers
    (``.tmp-PID``: incomplete; ``.old-PID``: replaced) of dead processes."""
    path = Path(path)
    for kind in ("old", "tmp"):
        for p in sorted(path.parent.glob(f"{path.name}.{kind}-*")):
            pid = p.name.rsplit("-", 1)[-1]
            if not pid.isdigit() or _alive(int(pid)):
                continue
            if kind == "old" and not path.exists():
                p.rename(path)
            else:
                shutil.rmtree(p, ignore_errors=True)


def open_dataset(path: Path) -> xr.Dataset | None:
    """Open a store if it exists (lazily, without dask: the stages read whole
    variables, and dask's scheduling would cost more than the reads), else None."""
    path = Path(path)
    recover(path)
    if not path.exists():
        return None
    return xr.open_zarr(path, consolidated=None, chunks=None)


def load(name: str, feed: float | None = None, root: str | Path = "data") -> xr.Dataset:
    """One-line loader for notebooks: ``pipeline.load("slop", feed=0.04)``.

    ``name`` is one of linearization, lobes, impact (no feed) or slop,
    timedomain, comparison (per feed).
    """
    root = Path(root)
    if name in PER_FEED:
        if feed is None:
            raise ValueError(f"load({name!r}) needs the feed, e.g. feed=0.04")
        path = root / feed_label(feed) / PER_FEED[name]
    elif name in ("linearization", "lobes", "impact"):
        path = root / f"{name}.zarr"
    else:
        raise ValueError(f"unknown dataset {name!r}: allowed are linearization, lobes, impact, "
                         + ", ".join(PER_FEED))
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: run `python -m pipeline` first")
    return xr.open_zarr(path, consolidated=None)


def feeds_in_store(root_dir: str | Path) -> list[float]:
    """Feeds that have a SLOP store under the root, sorted."""
    out = []
    for p in Path(root_dir).glob("feed-*/slop.zarr"):
        try:
            out.append(float(p.parent.name[len("feed-"):]))
        except ValueError:
            continue
    return sorted(out)
