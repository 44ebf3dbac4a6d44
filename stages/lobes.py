"""Stage `lobes`: the lobe diagram of every cached linearization, i.e. the
surface b_lim(load, spindle_speed) with its chatter frequency (lobes.zarr).

Cached like the linearizations (key: structure, joint law, cutting
coefficients, frequency and speed grids): only loads not yet in the store are
computed."""
from __future__ import annotations

import numpy as np
import xarray as xr

from pipeline import store
from pipeline.config import grid_values, lobes_key
from pipeline.physics.cutting import direction_factor
from pipeline.physics.lobes import lobe_envelope, unconditional_limit
from pipeline.physics.structure import make_structure, receptance

from . import StageResult
from . import linearize

#: loads per vectorized block (bounds the memory of the receptance grid)
BLOCK = 256


def frequency_grid(cfg) -> np.ndarray:
    f0, f1, df = float(cfg.lobes.f_min), float(cfg.lobes.f_max), float(cfg.lobes.df)
    return f0 + df * np.arange(int(np.floor((f1 - f0) / df + 1e-9)) + 1)


def compute(cfg, lin: xr.Dataset, speeds: np.ndarray) -> xr.Dataset:
    """Lobe surface over (branch, load, spindle_speed) from a linearization dataset."""
    lin = linearize.with_branch(lin)
    structure = make_structure(cfg.structure)
    freq = frequency_grid(cfg)
    omega = 2 * np.pi * freq
    u = direction_factor(cfg.cutting.angle)
    ks = float(cfg.cutting.ks) * 1e6  # MPa -> N/m^2
    k = np.asarray(lin.stiffness.transpose("branch", "load", "joint").values)
    n_b, n_l = k.shape[:2]
    b_lim = np.full((n_b, n_l, speeds.size), np.nan)
    f_ch = np.full_like(b_lim, np.nan)
    lobe = np.full(b_lim.shape, -1, dtype=np.int64)
    b_min = np.full((n_b, n_l), np.nan)
    flat_k = k.reshape(-1, k.shape[-1])
    present = np.flatnonzero(~np.isnan(flat_k).any(axis=-1))
    for start in range(0, present.size, BLOCK):
        rows = present[start:start + BLOCK]
        G = u * receptance(structure, flat_k[rows], omega)
        b, f, n = lobe_envelope(G, freq, ks, speeds)
        bi, li = np.unravel_index(rows, (n_b, n_l))
        b_lim[bi, li], f_ch[bi, li], lobe[bi, li] = b * 1e3, f, n
        b_min[bi, li] = unconditional_limit(G, ks) * 1e3
    v = store.variable
    dims = ("branch", "load", "spindle_speed")
    return xr.Dataset(
        {
            "b_lim": v(dims, b_lim, "mm", "limiting chip width of the linearization (lower lobe envelope)"),
            "chatter_frequency": v(dims, f_ch, "Hz", "chatter frequency of the critical lobe"),
            "lobe_number": v(dims, lobe, "1", "critical lobe number N (-1: none)"),
            "unconditional_b_lim": v(("branch", "load"), b_min, "mm",
                                     "unconditional stability limit (minimum of b_lim over frequency)"),
        },
        coords={
            "branch": lin.branch.variable,
            "load": lin["load"].variable,
            "spindle_speed": v("spindle_speed", speeds, "rpm", "spindle speed"),
        },
    )


def cached(cfg) -> xr.Dataset | None:
    ds = store.open_dataset(store.path_of(cfg, "lobes"))
    if ds is None or ds.attrs.get("cache_key") != lobes_key(cfg):
        return None
    return linearize.with_branch(ds)


def run(cfg) -> StageResult:
    path = store.path_of(cfg, "lobes")
    key = lobes_key(cfg)
    lin = linearize.cached(cfg)
    if lin is None:
        raise RuntimeError("the linearization cache is missing or stale: run stage=linearize")
    old = store.open_dataset(path)
    note = ""
    if old is not None and old.attrs.get("cache_key") != key:
        note = f" (cache key changed {old.attrs.get('cache_key')} -> {key}: old surface replaced)"
        old = None
    have = np.round(old["load"].values, 9) if old is not None else np.array([])
    todo = ~np.isin(np.round(lin["load"].values, 9), have)
    reused = int(have.size)
    if not todo.any():
        return StageResult(f"0 loads computed, {reused} reused", [path], {"computed": 0, "reused": reused})
    old = linearize.with_branch(old).load() if old is not None else None
    speeds = grid_values(cfg.grid.spindle_speed)
    fresh = compute(cfg, lin.isel(load=np.flatnonzero(todo)).load(), speeds)
    full = fresh if old is None else xr.concat([old, fresh], dim="load", join="outer", data_vars="all",
                                               coords="minimal").sortby("load")
    for name in full.variables:
        full[name].attrs = dict(fresh[name].attrs)
    full["lobe_number"] = full.lobe_number.fillna(-1).astype(np.int64)
    full["lobe_number"].attrs = dict(fresh.lobe_number.attrs)
    full = full.transpose("branch", "load", "spindle_speed")
    store.stamp(full, cfg, per_feed=False, cache_key=key, linearization_key=lin.attrs["cache_key"])
    store.write_atomic(linearize.without_single_branch(full), path)
    return StageResult(f"{int(todo.sum())} loads computed, {reused} reused{note}", [path],
                       {"computed": int(todo.sum()), "reused": reused})
