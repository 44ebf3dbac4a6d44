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
from pathlib import Path

import numpy as np
import xarray as xr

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


def stamp(ds: xr.Dataset, cfg, **attrs) -> xr.Dataset:
    """Attach the resolved configuration, the package version and extra attributes."""
    ds.attrs.update({"config": to_yaml(cfg), "pipeline_version": __version__, **attrs})
    return ds


def write_atomic(ds: xr.Dataset, path: Path) -> Path:
    """Write ``ds`` as a complete zarr v3 store at ``path``, replacing any old one
    only once the new one is complete."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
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


def open_dataset(path: Path) -> xr.Dataset | None:
    """Open a store if it exists (lazily, without dask: the stages read whole
    variables, and dask's scheduling would cost more than the reads), else None."""
    path = Path(path)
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
