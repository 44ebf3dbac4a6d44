"""Stage `linearize`: static nonlinear analysis at every load of the cache grid
-> joint deflections, forces, tangent stiffnesses, modes (linearization.zarr).

The store is a cache keyed by structure, joint law and load step: a run needing
loads up to F computes only the grid loads above the cached maximum."""
from __future__ import annotations

import math

import numpy as np
import xarray as xr

from pipeline import store
from pipeline.config import grid_values, linearization_key
from pipeline.physics.cutting import cut_load
from pipeline.physics.joints import make_joint
from pipeline.physics.static import solve_static
from pipeline.physics.structure import make_structure, modes

from . import StageResult


def max_load(cfg, feeds=None) -> float:
    """Largest tool X-force (N) the run needs linearized: every cut of the SLOP grid
    at the feeds, and, for the configured feed, every cut of the time-domain grid
    (compared with SLOP) and the linear baseline's load."""
    b_max = float(grid_values(cfg.grid.chip_width).max())
    if feeds is not None:
        return float(max(cut_load(b_max, float(h), cfg.cutting.ks, cfg.cutting.angle) for h in feeds))
    b_max = max(b_max, float(grid_values(cfg.timedomain.chip_width).max()))
    return max(float(cut_load(b_max, float(cfg.feed), cfg.cutting.ks, cfg.cutting.angle)),
               float(cfg.slop.baseline_load))


def load_grid(cfg, f_max: float) -> np.ndarray:
    """Cache loads 0, step, 2 step, ... up to the first multiple >= f_max (N)."""
    step = float(cfg.lobes.load_step)
    n = int(math.ceil(f_max / step - 1e-9))
    return np.round(np.arange(n + 1) * step, 9)


def with_branch(ds: xr.Dataset) -> xr.Dataset:
    """The dataset with an explicit ``branch`` dim (stores omit it when there is one branch)."""
    if "branch" in ds.dims:
        return ds
    return ds.expand_dims(branch=[0]).transpose("branch", ...)


def without_single_branch(ds: xr.Dataset) -> xr.Dataset:
    if ds.sizes.get("branch", 0) == 1:
        return ds.isel(branch=0, drop=True)
    return ds


def compute(cfg, loads: np.ndarray) -> xr.Dataset:
    """Linearizations at ``loads`` (N) as a dataset with a ``branch`` dim."""
    structure, law = make_structure(cfg.structure), make_joint(cfg.joint)
    sol = solve_static(structure, law, loads)
    k = sol.stiffness
    good = ~np.isnan(k).any(axis=-1)
    fn = np.full(k.shape[:-1] + (2,), np.nan)
    zeta = np.full_like(fn, np.nan)
    fn[good], zeta[good] = modes(structure, k[good])
    v = store.variable
    dims_j, dims_m = ("branch", "load", "joint"), ("branch", "load", "mode")
    return xr.Dataset(
        {
            "joint_force": v(dims_j, sol.joint_force, "N", "joint restoring force at the static equilibrium"),
            "deflection": v(dims_j, sol.deflection, "m", "joint deflection at the static equilibrium"),
            "stiffness": v(dims_j, k, "N/m", "joint tangent stiffness dF/dd (the linearization)"),
            "natural_frequency": v(dims_m, fn, "Hz", "undamped natural frequency of the linearized structure"),
            "damping_ratio": v(dims_m, zeta, "1", "modal damping ratio of the linearized structure"),
            "tool_deflection": v(("branch", "load"), sol.q @ structure.tool_vector, "m",
                                 "static tool-point deflection x_P"),
        },
        coords={
            "branch": v("branch", sol.branch, "1",
                        "stable static solution branch (stable stretch of the equilibrium path, from the unloaded state)"),
            "load": v("load", loads, "N", "tool X-force (static operating point)"),
            "joint": v("joint", np.array([1, 2]), "1", "guideway (1 at -l1, 2 at +l2)"),
            "mode": v("mode", np.array([1, 2]), "1", "mode number, by frequency"),
        },
    )


def cached(cfg) -> xr.Dataset | None:
    """The linearization cache if it exists and was made with this configuration's key."""
    ds = store.open_dataset(store.path_of(cfg, "linearization"))
    if ds is None or ds.attrs.get("cache_key") != linearization_key(cfg):
        return None
    return with_branch(ds)


def run(cfg, f_max: float | None = None) -> StageResult:
    path = store.path_of(cfg, "linearization")
    key = linearization_key(cfg)
    needed = load_grid(cfg, max_load(cfg) if f_max is None else f_max)
    old = store.open_dataset(path)
    note = ""
    if old is not None and old.attrs.get("cache_key") != key:
        note = f" (cache key changed {old.attrs.get('cache_key')} -> {key}: old cache replaced)"
        old = None
    old = with_branch(old) if old is not None else None
    top = float(old["load"].max()) if old is not None else -np.inf
    new_loads = needed[needed > top + 1e-9]
    reused = int(old.sizes["load"]) if old is not None else 0
    if new_loads.size == 0:
        return StageResult(f"0 loads computed, {reused} reused (cache covers 0..{top:g} N)", [path],
                           {"computed": 0, "reused": reused})
    fresh = compute(cfg, new_loads)
    if old is not None:
        # branch ids are path-order numbers from the unloaded state: they line up by value
        full = xr.concat([old.load(), fresh], dim="load", join="outer", data_vars="all", coords="minimal")
        full = full.transpose("branch", "load", ...)
    else:
        full = fresh
    for name in full.variables:
        src = fresh if name in fresh.variables else old
        full[name].attrs = dict(src[name].attrs)
    store.stamp(full, cfg, per_feed=False, cache_key=key, load_step=float(cfg.lobes.load_step))
    store.write_atomic(without_single_branch(full), path)
    return StageResult(
        f"{new_loads.size} loads computed ({new_loads[0]:g}..{new_loads[-1]:g} N), {reused} reused{note}",
        [path], {"computed": int(new_loads.size), "reused": reused})
