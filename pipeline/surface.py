"""The lobe surface: linearizations of the model at the loads of a grid, the
lobe diagram of each, and the SLOP map of a feed from them.

Every stage, figure, comparison and study gets its maps from here:

- ``linearize(model, loads)``: static equilibria and their linearizations;
- ``lobe_diagrams(model, lin, frequencies, speeds)``: b_lim(load, n) with its
  chatter frequency and lobe number;
- ``slop_map(model, lobes, feed, chip_width, baseline_load)``: the SLOP map;
- ``exact_slop(model, chip_width, feed, frequencies, speeds, baseline_load)``:
  the SLOP map at exactly the cut loads, without a cache (a study's point);
- ``LobeSurface``: the cached surface of one model, read once, grown in
  memory where a computation needs more (more loads, other speeds), with
  ``computed`` telling what had to be computed; ``grow`` is the one routine
  that extends a cache by new loads.

Loads are N, chip widths mm and speeds rpm (the coordinates as stored);
b_lim is stored in mm. The physics underneath works in SI.

SLOP maps of a feed need the surface only at the cache-grid loads that
bracket its cuts' loads (``bracketing_loads``): the interpolation reads
exactly those two neighbours, so the map equals one made from the full
surface (a test checks it), at a fraction of the cost.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from .model import Model, ModelError, cut_loads, frequency_band_error, to_mm
from .physics import SolverError
from .physics.lobes import band_problems, lobe_envelope, resolving_grid, unconditional_limit
from .physics.slop import stability_map, surface_at_loads
from .physics.static import solve_static
from .physics.structure import modes, receptance
from .declared import Var, coord, data_vars
from .store import variable

if TYPE_CHECKING:
    import xarray as xr

#: loads per vectorized block of the lobe computation (bounds the receptance grid's memory)
BLOCK = 256

#: the stores' variables (``pipeline.declared``): what ``linearize``, ``lobe_diagrams`` and ``slop_map`` write,
#: and what the contract checks. The caches' variables lead with ``branch`` (left out with one branch).
LINEARIZATION = {
    "joint_force": Var(("load", "joint"), "N", "joint restoring force at the static equilibrium"),
    "deflection": Var(("load", "joint"), "m", "joint deflection at the static equilibrium"),
    "stiffness": Var(("load", "joint"), "N/m", "joint tangent stiffness dF/dd (the linearization)"),
    "natural_frequency": Var(("load", "mode"), "Hz", "undamped natural frequency of the linearized structure"),
    "damping_ratio": Var(("load", "mode"), "1", "modal damping ratio of the linearized structure"),
    "tool_deflection": Var(("load",), "m", "static tool-point deflection x_P"),
}
LOBES = {
    "b_lim": Var(("load", "spindle_speed"), "mm", "limiting chip width of the linearization (lower lobe envelope)"),
    "chatter_frequency": Var(("load", "spindle_speed"), "Hz", "chatter frequency of the critical lobe"),
    "lobe_number": Var(("load", "spindle_speed"), "1", "critical lobe number N (-1: none)"),
    "unconditional_b_lim": Var(("load",), "mm", "unconditional stability limit (minimum of b_lim over frequency)"),
}
SLOP = {
    "stable": Var(("chip_width", "spindle_speed"), "1", "SLOP verdict: stable on every static branch"),
    "chatter_frequency": Var(("chip_width", "spindle_speed"), "Hz", "SLOP chatter frequency (NaN where stable)"),
    "b_crit": Var(("spindle_speed",), "mm", "smallest unstable chip width (NaN: none in range)"),
    "linear_b_lim": Var(("spindle_speed",), "mm", "linear lobes at the baseline load {baseline_load:g} N"),
    "cut_load": Var(("chip_width",), "N", "static tool X-force of the cut, Ks b h sin(beta)"),
}


def load_grid(step: float, f_max: float) -> np.ndarray:
    """Cache loads 0, step, 2 step, ... up to the first multiple >= f_max (N)."""
    n = int(math.ceil(f_max / step - 1e-9))
    return np.round(np.arange(n + 1) * step, 9)


def with_branch(ds: xr.Dataset) -> xr.Dataset:
    """The dataset with an explicit ``branch`` dim (stores omit it when there is one branch)."""
    if "branch" in ds.dims:
        return ds
    return ds.expand_dims(branch=[0])  # the first dim of every data variable


def without_single_branch(ds: xr.Dataset) -> xr.Dataset:
    if ds.sizes.get("branch", 0) == 1:
        return ds.isel(branch=0, drop=True)
    return ds


# ---------------------------------------------------------------------------
# the three computations
# ---------------------------------------------------------------------------
def linearize(model: Model, loads: np.ndarray) -> xr.Dataset:
    """Linearizations at ``loads`` (N) as a dataset with a ``branch`` dim."""
    import xarray as xr

    structure, law = model.structure, model.law
    try:
        sol = solve_static(structure, law, loads)
    except SolverError as exc:
        raise ModelError(f"static analysis at {np.min(loads):g}..{np.max(loads):g} N: {exc}") from None
    k = sol.stiffness
    good = ~np.isnan(k).any(axis=-1)
    n_modes = structure.n_dof
    fn = np.full(k.shape[:-1] + (n_modes,), np.nan)
    zeta = np.full_like(fn, np.nan)
    fn[good], zeta[good] = modes(structure, k[good])
    return xr.Dataset(
        data_vars(LINEARIZATION, {"joint_force": sol.joint_force, "deflection": sol.deflection, "stiffness": k,
                                  "natural_frequency": fn, "damping_ratio": zeta,
                                  "tool_deflection": sol.q @ structure.tool_vector}, lead=("branch",)),
        coords={
            "branch": variable("branch", sol.branch, "1", "stable static solution branch (stable stretch of "
                                                          "the equilibrium path, from the unloaded state)"),
            "load": coord("load", loads),
            "joint": variable("joint", np.arange(1, len(structure.joint_labels) + 1), "1",
                              "joint: " + "; ".join(f"{i} {lab}" for i, lab in
                                                    enumerate(structure.joint_labels, 1))),
            "mode": variable("mode", np.arange(1, n_modes + 1), "1", "mode number, by frequency"),
        },
    )


def lobe_diagrams(model: Model, lin: xr.Dataset, frequencies: np.ndarray, speeds: np.ndarray) -> xr.Dataset:
    """Lobe surface over (branch, load, spindle_speed) from a linearization dataset."""
    import xarray as xr

    lin = with_branch(lin)
    frequencies = np.asarray(frequencies, dtype=float)
    fn = lin.natural_frequency.transpose("branch", "load", "mode").values
    zeta = lin.damping_ratio.transpose("branch", "load", "mode").values
    problems = band_problems(fn, zeta, float(frequencies[0]), float(frequencies[-1]))
    if problems:
        loads = lin["load"].values
        raise ModelError(frequency_band_error(
            problems, lambda i: f"at the load {loads[np.unravel_index(i, fn.shape)[1]]:g} N"))
    u, ks = model.cutting.direction, model.cutting.ks
    k = np.asarray(lin.stiffness.transpose("branch", "load", "joint").values)
    n_b, n_l = k.shape[:2]
    b_lim = np.full((n_b, n_l, speeds.size), np.nan)
    f_ch = np.full_like(b_lim, np.nan)
    lobe = np.full(b_lim.shape, -1, dtype=np.int64)
    b_min = np.full((n_b, n_l), np.nan)
    flat_k = k.reshape(-1, k.shape[-1])
    flat_fn, flat_zeta = fn.reshape(-1, fn.shape[-1]), zeta.reshape(-1, zeta.shape[-1])
    present = np.flatnonzero(~np.isnan(flat_k).any(axis=-1))
    # each linearization on the grid refined around its own modes where the step is too coarse for them
    # (the grid itself where it is not: then rows share it, in blocks)
    try:
        grids = {r: resolving_grid(frequencies, flat_fn[r], flat_zeta[r]) for r in present}
    except ValueError as exc:
        raise ModelError(f"lobes: {exc}") from None
    shared = [r for r in present if grids[r] is frequencies]
    batches = [(np.asarray(shared[i:i + BLOCK], dtype=np.int64), frequencies) for i in range(0, len(shared), BLOCK)]
    batches += [(np.array([r]), grids[r]) for r in present if grids[r] is not frequencies]
    for rows, grid in batches:
        G = u * receptance(model.structure, flat_k[rows], 2 * np.pi * grid)
        b, f, n = lobe_envelope(G, grid, ks, speeds)
        bi, li = np.unravel_index(rows, (n_b, n_l))
        b_lim[bi, li], f_ch[bi, li], lobe[bi, li] = to_mm(b), f, n
        b_min[bi, li] = to_mm(unconditional_limit(G, ks))
    return xr.Dataset(
        data_vars(LOBES, {"b_lim": b_lim, "chatter_frequency": f_ch, "lobe_number": lobe,
                          "unconditional_b_lim": b_min}, lead=("branch",)),
        coords={
            "branch": lin.branch.variable,
            "load": lin["load"].variable,
            "spindle_speed": coord("spindle_speed", speeds),
        },
    )


def slop_map(model: Model, lob: xr.Dataset, feed: float, chip_width: np.ndarray,
             baseline_load: float) -> xr.Dataset:
    """SLOP map of ``feed`` (m/rev) over ``chip_width`` (mm) x the surface's speeds,
    with the linear baseline at ``baseline_load`` (N)."""
    import xarray as xr

    lob = with_branch(lob)
    b_lim = lob.b_lim.transpose("branch", "load", "spindle_speed").values
    f_ch = lob.chatter_frequency.transpose("branch", "load", "spindle_speed").values
    loads = lob["load"].values
    cut = cut_loads(model, chip_width, feed)
    b_at, f_at = surface_at_loads(b_lim, f_ch, loads, cut)
    stable, freq, b_crit = stability_map(chip_width, b_at, f_at)
    base_b, _ = surface_at_loads(b_lim, f_ch, loads, [float(baseline_load)])
    return xr.Dataset(
        data_vars(SLOP, {"stable": stable, "chatter_frequency": freq, "b_crit": b_crit, "linear_b_lim": base_b[0, 0],
                         "cut_load": cut}, baseline_load=float(baseline_load)),
        coords={"chip_width": coord("chip_width", chip_width),
                "spindle_speed": lob.spindle_speed.variable},
    )


def exact_slop(model: Model, chip_width, feed: float, frequencies, speeds, baseline_load: float) -> dict:
    """The SLOP map of one model without a cache: linearized at exactly the cut
    loads of ``chip_width`` (mm) at ``feed`` (m/rev) and at ``baseline_load`` (N),
    each chip width evaluated at its own load on every static branch (no
    interpolation in load). {"stable" (W, S), "b_crit" (S) mm, "linear_b_lim"
    (S) mm} on ``speeds`` (rpm). What a study point needs (``pipeline.study``)."""
    chip = np.asarray(chip_width, dtype=float)
    loads = cut_loads(model, chip, feed)
    at, where = np.unique(np.append(loads, float(baseline_load)), return_inverse=True)
    lob = with_branch(lobe_diagrams(model, linearize(model, at), frequencies, np.asarray(speeds, dtype=float)))
    b_lim = lob.b_lim.transpose("branch", "load", "spindle_speed").values
    f_ch = lob.chatter_frequency.transpose("branch", "load", "spindle_speed").values
    cut = where[:-1]
    stable, _, b_crit = stability_map(chip, b_lim[:, cut], f_ch[:, cut])
    return {"stable": stable, "b_crit": b_crit, "linear_b_lim": b_lim[0, where[-1]]}


def grow(old: xr.Dataset | None, fresh: xr.Dataset) -> xr.Dataset:
    """A cache (``branch``, ``load``, ...) extended by ``fresh`` loads: concatenated
    along ``load`` (branch ids are path-order numbers from the unloaded state,
    so they line up by value), sorted, attributes of the fresh data."""
    import xarray as xr

    if old is None:
        return fresh
    full = xr.concat([with_branch(old), fresh], dim="load", join="outer", data_vars="all",
                     coords="minimal").sortby("load")
    for name in full.variables:
        src = fresh if name in fresh.variables else old
        full[name].attrs = dict(src[name].attrs)
    if "lobe_number" in full:
        full["lobe_number"] = full.lobe_number.fillna(-1).astype(np.int64)
        full["lobe_number"].attrs = dict(fresh.lobe_number.attrs)
    order = [d for d in ("branch", "load") if d in full.dims]
    return full.transpose(*order, ...)


def _missing(stage: str, have: str, need: str):
    from .context import MissingInput

    return MissingInput(f"the {stage} cache holds {have}; this stage needs {need}. With alone=true a stage only "
                        f"reads what its input stages made: run stage={stage} first (dvc repro does), or run "
                        "without alone=true")


def _same(a, b) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.allclose(a, b, rtol=0, atol=1e-9)


class LobeSurface:
    """The linearizations and lobe diagrams of one model on its cache's load
    grid: from the caches where they have them, computed in memory where not
    (never written by this class). ``computed`` counts what had to be computed.

    ``lin`` and ``lobes``: the cache datasets (in memory) or None; ``speeds``:
    the speed grid of the lobe cache (rpm); ``frequencies`` Hz; ``load_step`` N.
    """

    def __init__(self, model: Model, *, load_step: float, frequencies: np.ndarray, speeds: np.ndarray,
                 lin: xr.Dataset | None = None, lobes: xr.Dataset | None = None, fixed: tuple = ()):
        self.model = model
        self.load_step = float(load_step)
        self.frequencies = np.asarray(frequencies, dtype=float)
        self.speeds = np.asarray(speeds, dtype=float)
        self.lin = with_branch(lin) if lin is not None else None
        self.lob = with_branch(lobes) if lobes is not None else None
        if self.lob is not None and not _same(self.lob.spindle_speed.values, self.speeds):
            raise ValueError("the lobe cache's speeds are not this surface's speed grid")
        self._memo: list[tuple[np.ndarray, xr.Dataset]] = []  # (speeds, lobes computed in memory)
        #: caches that must hold what is asked of them ("linearize", "lobes"): a stage run alone
        #: (alone=true, as DVC runs it) refuses rather than compute what its input stage makes
        self.fixed = tuple(fixed)
        self.computed = {"linearizations": 0, "lobe_loads": 0}

    # -- linearizations ---------------------------------------------------------
    def linearization(self, f_max: float) -> xr.Dataset:
        """Linearizations on the grid up to ``f_max`` N: every grid load above
        the cached maximum is computed (so static branches are numbered as in
        the cache)."""
        need = load_grid(self.load_step, f_max)
        top = float(self.lin["load"].max()) if self.lin is not None else -np.inf
        new = need[need > top + 1e-9]
        if new.size and "linearize" in self.fixed:
            raise _missing("linearize", f"loads up to {top:g} N" if self.lin is not None else "no loads",
                           f"loads up to {float(need[-1]):g} N")
        if new.size:
            fresh = linearize(self.model, new)
            self.computed["linearizations"] += int(new.size)
            self.lin = grow(self.lin, fresh)
        return self.lin

    # -- lobe diagrams ------------------------------------------------------------
    def lobes(self, loads, speeds=None) -> xr.Dataset:
        """Lobe surface (branch, load, spindle_speed) at grid ``loads`` (N) on
        ``speeds`` (rpm; default the cache's), from the cache where it has them,
        else computed (and kept for the next call)."""
        speeds = self.speeds if speeds is None else np.asarray(speeds, dtype=float)
        loads = np.unique(np.round(np.asarray(loads, dtype=float), 9))
        pieces, todo = [], loads
        sources = [self.lob] if self.lob is not None and _same(speeds, self.speeds) else []
        sources += [ds for sp, ds in self._memo if _same(sp, speeds)]
        for src in sources:
            have = np.round(src["load"].values, 9)
            hit = np.isin(have, todo)
            if hit.any():
                pieces.append(src.isel(load=np.flatnonzero(hit)))
                todo = todo[~np.isin(todo, have)]
        if todo.size and "lobes" in self.fixed and _same(speeds, self.speeds):
            have = f"loads {float(self.lob['load'].min()):g}..{float(self.lob['load'].max()):g} N" \
                if self.lob is not None else "no loads"
            raise _missing("lobes", have, f"loads {float(todo.min()):g}..{float(todo.max()):g} N")
        if todo.size:
            lin = self.linearization(float(todo.max()))
            idx = np.flatnonzero(np.isin(np.round(lin["load"].values, 9), todo))
            if idx.size != todo.size:
                raise ValueError(f"loads {todo[:5]} N are not on the cache grid (step {self.load_step:g} N)")
            fresh = lobe_diagrams(self.model, lin.isel(load=idx), self.frequencies, speeds)
            self.computed["lobe_loads"] += int(idx.size)
            self._remember(speeds, fresh)
            pieces.append(fresh)
        out = pieces[0]
        for piece in pieces[1:]:
            out = grow(out, piece)
        return out

    def _remember(self, speeds, ds):
        for i, (sp, old) in enumerate(self._memo):
            if _same(sp, speeds):
                self._memo[i] = (sp, grow(old, ds))
                return
        self._memo.append((speeds, ds))

    def lobes_at(self, load: float, speeds=None) -> xr.Dataset:
        """Lobe diagram at one load (N), on the grid or not."""
        if abs(load / self.load_step - round(load / self.load_step)) < 1e-9:
            return self.lobes([round(load / self.load_step) * self.load_step], speeds)
        speeds = self.speeds if speeds is None else np.asarray(speeds, dtype=float)
        self.computed["linearizations"] += 1
        self.computed["lobe_loads"] += 1
        return lobe_diagrams(self.model, linearize(self.model, np.array([float(load)])), self.frequencies, speeds)

    # -- SLOP maps ------------------------------------------------------------------
    def bracketing_loads(self, at) -> np.ndarray:
        """The grid loads that ``surface_at_loads`` interpolates between for the
        loads ``at`` (N)."""
        at = np.atleast_1d(np.asarray(at, dtype=float))
        grid = load_grid(self.load_step, float(at.max()))
        if grid.size == 1:
            return grid
        hi = np.clip(np.searchsorted(grid, at, side="left"), 1, grid.size - 1)
        return grid[np.unique(np.r_[hi - 1, hi])]

    def slop(self, feed: float, chip_width, baseline_load: float, speeds=None) -> xr.Dataset:
        """SLOP map of ``feed`` (m/rev) over ``chip_width`` (mm)."""
        chip = np.asarray(chip_width, dtype=float)
        at = np.append(cut_loads(self.model, chip, feed), float(baseline_load))
        lob = self.lobes(self.bracketing_loads(at), speeds)
        return slop_map(self.model, lob, feed, chip, baseline_load)


# ---------------------------------------------------------------------------
# the surface of a run: its caches and what it needs
# ---------------------------------------------------------------------------
def max_load(ctx, feeds=None) -> float:
    """Largest tool X-force (N) a run needs linearized: every cut of the SLOP grid
    at the feeds (mm/rev), and, for the configured feed, every cut of the
    time-domain grid (compared with SLOP) and the linear baseline's load."""
    from .config import grid_values
    from .model import feed

    cfg = ctx.cfg
    b_max = float(grid_values(cfg.grid.chip_width).max())
    if feeds is not None:
        return float(max(cut_loads(ctx.model, b_max, feed(cfg, h)) for h in feeds))
    b_max = max(b_max, float(grid_values(cfg.timedomain.chip_width).max()))
    return max(float(cut_loads(ctx.model, b_max, feed(cfg))), float(cfg.slop.baseline_load))


def cached(ctx, stage: str):
    """A cache of the run (``linearize`` or ``lobes``) in memory when it exists
    whole and with the run's key, else None (read under the cache's lock, so
    it is never seen half replaced)."""
    from . import store
    from .context import existing

    path = ctx.output(stage)
    with store.lock(path):
        ds, _ = existing(ctx, stage, path)
    return ds


def of_run(ctx, lin="cache", lobes="cache", reads=()) -> LobeSurface:
    """The lobe surface of a run: over its caches (``"cache"``), the datasets
    given, or none (None). Under ``alone=true`` the caches named in ``reads``
    ("linearize", "lobes": what the stage's input stages make) must hold what
    the stage asks of them (``LobeSurface.fixed``); the figures read beyond them
    by design (other feeds, other speeds) and name none."""
    from .config import grid_values
    from .model import frequencies

    cfg = ctx.cfg
    lin = cached(ctx, "linearize") if isinstance(lin, str) else lin
    lobes = cached(ctx, "lobes") if isinstance(lobes, str) else lobes
    fixed = tuple(reads) if bool(cfg.get("alone", False)) else ()
    return LobeSurface(ctx.model, load_step=float(cfg.lobes.load_step), frequencies=frequencies(cfg),
                       speeds=grid_values(cfg.grid.spindle_speed), lin=lin, lobes=lobes, fixed=fixed)


def critical_lobe_frequency(surf: LobeSurface, feed: float, chip_width, speeds) -> np.ndarray:
    """(chip_width, spindle_speed) Hz: the chatter frequency of the critical lobe
    of each cut's own linearization (its load, the most critical static branch),
    whether the cut is stable or not: the frequency chatter would have there."""
    chip = np.asarray(chip_width, dtype=float)
    loads = cut_loads(surf.model, chip, feed)
    lob = surf.lobes(surf.bracketing_loads(loads), speeds)
    lob = with_branch(lob)
    b_at, f_at = surface_at_loads(lob.b_lim.transpose("branch", "load", "spindle_speed").values,
                                  lob.chatter_frequency.transpose("branch", "load", "spindle_speed").values,
                                  lob["load"].values, loads)
    crit = np.nanargmin(np.where(np.isnan(b_at), np.inf, b_at), axis=0)
    return np.take_along_axis(f_at, crit[None], 0)[0]


def seed_frequencies(surf: LobeSurface, feed: float, chip_width, speeds) -> np.ndarray:
    """(chip_width, spindle_speed, seed) Hz: the seed frequencies of the robust
    family at each cut's load (``physics.robust.band_seeds``): first the
    critical lobe's (``critical_lobe_frequency``), then the own lobe of every
    other chatter band of the cut's linearization (the nearest load of the
    cache grid, its most critical branch, the frequency grid refined as the
    lobes refine it), by b_lim; NaN where a band has no lobe at the speed."""
    from .physics.lobes import lobe_crossings
    from .physics.robust import band_seeds

    chip = np.asarray(chip_width, dtype=float)
    speeds = np.asarray(speeds, dtype=float)
    first = critical_lobe_frequency(surf, feed, chip, speeds)
    loads = cut_loads(surf.model, chip, feed)
    near = np.round(loads / surf.load_step) * surf.load_step  # the nearest load of the cache grid
    lin = surf.linearization(float(near.max()))
    at = np.round(lin["load"].values, 9)
    per_width = []
    for load in near:
        one = lin.isel(load=int(np.argmin(np.abs(at - load))))
        best = None
        for k, fn, zeta in zip(one.stiffness.transpose("branch", "joint").values,
                               one.natural_frequency.transpose("branch", "mode").values,
                               one.damping_ratio.transpose("branch", "mode").values):
            if np.isnan(k).any():
                continue
            f_grid = resolving_grid(surf.frequencies, fn, zeta)
            G = surf.model.cutting.direction * receptance(surf.model.structure, k[None], 2 * np.pi * f_grid)[0]
            f, b = band_seeds(*lobe_crossings(G, f_grid, surf.model.cutting.ks, speeds))
            if best is None:
                best = (f, b)
            else:  # per speed, the branch whose critical lobe is lower
                lower = b[:, :1] < best[1][:, :1]
                width = max(f.shape[1], best[0].shape[1])
                pad = lambda x, v: np.pad(x, ((0, 0), (0, width - x.shape[1])), constant_values=v)  # noqa: E731
                best = (np.where(lower, pad(f, np.nan), pad(best[0], np.nan)),
                        np.where(lower, pad(b, np.inf), pad(best[1], np.inf)))
        per_width.append(best[0][:, 1:] if best is not None else np.empty((speeds.size, 0)))
    others = max(x.shape[1] for x in per_width)
    out = np.full((chip.size, speeds.size, 1 + others), np.nan)
    out[:, :, 0] = first
    for i, x in enumerate(per_width):
        out[i, :, 1:1 + x.shape[1]] = x
    return out
