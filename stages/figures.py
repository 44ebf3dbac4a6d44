"""Stage `figures`: the paper's figures for one feed as PNG files in
``<store.root>/feed-<h>/figures/`` (SPEC 8).

Reads the caches (linearization.zarr, lobes.zarr) and the feed's slop.zarr and
never writes to any store: what a figure needs beyond the caches (another feed's
loads, the wide speed range of Fig. 18, a load off the cache grid) is computed
in memory by the same stage functions the pipeline uses (``linearize.compute``,
``lobes.compute``, ``slop.compute``).

In-memory SLOP maps evaluate the lobe surface only at the cache-grid loads that
bracket a cut's load: ``surface_at_loads`` interpolates between exactly those
two neighbours, so the map is identical to one made from the full surface, at a
fraction of the cost (a feed of 0.16 mm/rev needs about 180 of its 2801 grid
loads). The linearizations themselves are extended like ``stage=linearize``
does it (every grid load above the cached maximum, so static branches are
numbered as in the cache).

Figures: fig05 linear lobes at ``figures.fig5_load``; fig06 joint stiffness and
force vs deflection; fig10 per-load lobe diagrams and the SLOP synthesis; fig16
the surface b_lim(load, spindle speed); fig17 SLOP boundaries of several feeds;
fig18 SLOP vs linear lobes over ``figures.wide_speed``.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import xarray as xr
from omegaconf import OmegaConf
from matplotlib import colormaps
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from pipeline import store
from pipeline.config import grid_values
from pipeline.physics.cutting import cut_load, direction_factor
from pipeline.physics.joints import HertzJoint, LinearJoint, make_joint
from pipeline.physics.structure import make_structure, receptance

from . import StageResult
from . import linearize, lobes as lobes_stage, slop as slop_stage

#: file names, in the order they are made
NAMES = ("fig05_linear_lobes", "fig06_joint_stiffness", "fig10_slop_synthesis", "fig16_blim_surface",
         "fig17_feeds", "fig18_wide_range")

STABLE_C, UNSTABLE_C = "#cfe3f7", "#e6e6e6"   # light blue / light grey (paper: blue stable, grey unstable)
STRIPE_STABLE, STRIPE_UNSTABLE = "#7fb2e5", "#9a9a9a"
STABILITY_CMAP = ListedColormap([UNSTABLE_C, STABLE_C])


def _same(a, b) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.allclose(a, b, rtol=0, atol=1e-9)


class Surfaces:
    """The caches, read once, and extended in memory where a figure needs more
    (never written back). ``computed`` counts what had to be computed."""

    def __init__(self, cfg):
        self.cfg = cfg
        lin, lob = linearize.cached(cfg), lobes_stage.cached(cfg)
        self.lin = lin.load() if lin is not None else None
        self.lob = lob.load() if lob is not None else None
        self.speeds = grid_values(cfg.grid.spindle_speed)
        if self.lob is not None and not _same(self.lob.spindle_speed.values, self.speeds):
            self.lob = None  # cannot happen with a matching key; be safe
        self._memo: list[tuple[np.ndarray, xr.Dataset]] = []  # (speeds, lobes computed in memory)
        self.computed = {"linearizations": 0, "lobe_loads": 0}

    # -- linearizations -------------------------------------------------
    def linearization(self, f_max: float) -> xr.Dataset:
        """Linearizations on the cache grid up to ``f_max`` N (cache + in-memory
        extension, the way ``stage=linearize`` extends it)."""
        need = linearize.load_grid(self.cfg, f_max)
        top = float(self.lin["load"].max()) if self.lin is not None else -np.inf
        new = need[need > top + 1e-9]
        if new.size:
            fresh = linearize.compute(self.cfg, new)
            self.computed["linearizations"] += int(new.size)
            if self.lin is None:
                self.lin = fresh
            else:
                full = xr.concat([self.lin, fresh], dim="load", join="outer", data_vars="all", coords="minimal")
                self.lin = full.transpose("branch", "load", ...)
        return self.lin

    # -- lobe surfaces --------------------------------------------------
    def lobes(self, loads, speeds=None) -> xr.Dataset:
        """Lobe surface (branch, load, spindle_speed) at cache-grid ``loads`` (N)
        on ``speeds`` (rpm; default the SLOP grid), from lobes.zarr where it
        has them, else computed in memory (and kept for the next figure)."""
        speeds = self.speeds if speeds is None else np.asarray(speeds, dtype=float)
        loads = np.unique(np.round(np.asarray(loads, dtype=float), 9))
        pieces, todo = [], loads
        sources = ([self.lob] if self.lob is not None and _same(speeds, self.speeds) else [])
        sources += [ds for sp, ds in self._memo if _same(sp, speeds)]
        for src in sources:
            have = np.round(src["load"].values, 9)
            hit = np.isin(have, todo)
            if hit.any():
                pieces.append(src.isel(load=np.flatnonzero(hit)))
                todo = todo[~np.isin(todo, have)]
        if todo.size:
            lin = self.linearization(float(todo.max()))
            idx = np.flatnonzero(np.isin(np.round(lin["load"].values, 9), todo))
            if idx.size != todo.size:
                raise ValueError(f"loads {todo[:5]} N are not on the cache grid (step {self.cfg.lobes.load_step} N)")
            fresh = lobes_stage.compute(self.cfg, lin.isel(load=idx), speeds)
            self.computed["lobe_loads"] += int(idx.size)
            self._remember(speeds, fresh)
            pieces.append(fresh)
        if len(pieces) == 1:
            return pieces[0]
        out = xr.concat(pieces, dim="load", join="outer", data_vars="all", coords="minimal").sortby("load")
        return out.transpose("branch", "load", "spindle_speed", ...)

    def _remember(self, speeds, ds):
        for i, (sp, old) in enumerate(self._memo):
            if _same(sp, speeds):
                self._memo[i] = (sp, xr.concat([old, ds], dim="load", join="outer", data_vars="all",
                                               coords="minimal").sortby("load"))
                return
        self._memo.append((speeds, ds))

    def lobes_at(self, load: float, speeds=None) -> xr.Dataset:
        """Lobe diagram at one load (N), on the cache grid or not."""
        step = float(self.cfg.lobes.load_step)
        if abs(load / step - round(load / step)) < 1e-9:
            return self.lobes([round(load / step) * step], speeds)
        speeds = self.speeds if speeds is None else speeds
        self.computed["linearizations"] += 1
        self.computed["lobe_loads"] += 1
        return lobes_stage.compute(self.cfg, linearize.compute(self.cfg, np.array([float(load)])), speeds)

    # -- SLOP maps ------------------------------------------------------
    def bracketing_loads(self, at) -> np.ndarray:
        """The cache-grid loads that ``surface_at_loads`` interpolates between
        for the loads ``at`` (N)."""
        at = np.atleast_1d(np.asarray(at, dtype=float))
        grid = linearize.load_grid(self.cfg, float(at.max()))
        if grid.size == 1:
            return grid
        hi = np.clip(np.searchsorted(grid, at, side="left"), 1, grid.size - 1)
        return grid[np.unique(np.r_[hi - 1, hi])]

    def slop(self, feed: float, speeds=None, chip_width=None) -> xr.Dataset:
        """SLOP map of ``feed`` (mm/rev), computed in memory."""
        cfg = self.cfg
        chip = grid_values(cfg.grid.chip_width) if chip_width is None else np.asarray(chip_width, dtype=float)
        at = np.append(cut_load(chip, float(feed), cfg.cutting.ks, cfg.cutting.angle),
                       float(cfg.slop.baseline_load))
        lob = self.lobes(self.bracketing_loads(at), speeds)
        return slop_stage.compute(cfg, lob, float(feed), chip)


# ---------------------------------------------------------------------------
# helpers

def cell_edges(x) -> np.ndarray:
    """Cell edges of a grid of centres (for pcolormesh)."""
    x = np.asarray(x, dtype=float)
    if x.size == 1:
        return np.array([x[0] - 0.5, x[0] + 0.5])
    mid = 0.5 * (x[1:] + x[:-1])
    return np.r_[x[0] - (mid[0] - x[0]), mid, x[-1] + (x[-1] - mid[-1])]


def _shade_map(ax, slop_ds: xr.Dataset, alpha=1.0, zorder=0):
    """The SLOP stable/unstable map as background cells."""
    ax.pcolormesh(cell_edges(slop_ds.spindle_speed.values), cell_edges(slop_ds.chip_width.values),
                  slop_ds.stable.values.astype(float), cmap=STABILITY_CMAP, vmin=0, vmax=1,
                  alpha=alpha, shading="flat", zorder=zorder, rasterized=True)


def _chip_ylim(chip, top=None):
    """Chip-width axis over the SLOP grid cells (the map is not defined below its first width)."""
    e = cell_edges(chip)
    return (float(e[0]), float(e[-1]) if top is None else max(float(e[-1]), top))


def _map_legend_handles():
    return [Patch(facecolor=STABLE_C, edgecolor="none", label="SLOP stable"),
            Patch(facecolor=UNSTABLE_C, edgecolor="none", label="SLOP unstable")]


def _feed_text(h: float) -> str:
    return f"{float(h):g} mm/rev"


def save_figure(fig: Figure, path: Path, dpi: int) -> Path:
    """Write a PNG atomically (temporary file, then rename) and free the figure;
    every figure of the pipeline goes through here."""
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=dpi, format="png")
    os.replace(tmp, path)
    fig.clf()
    return path


def _individual_lobes(cfg, stiffness: np.ndarray, speed_range, refine: int = 4):
    """Lobes N = 0, 1, ... of one linearization (SPEC 4) as (N, speed rpm,
    b_lim mm) curves on the lobe frequency grid refined ``refine`` times, only
    those reaching the speed range; NaN where Re G >= 0 or the phase wraps."""
    structure = make_structure(cfg.structure)
    f_lo, f_hi = float(cfg.lobes.f_min), float(cfg.lobes.f_max)
    n_pts = int(round((f_hi - f_lo) / float(cfg.lobes.df))) * refine + 1
    freq = np.linspace(f_lo, f_hi, n_pts)
    G = direction_factor(cfg.cutting.angle) * receptance(structure, np.asarray(stiffness)[None], 2 * np.pi * freq)[0]
    ks = float(cfg.cutting.ks) * 1e6
    with np.errstate(divide="ignore"):
        b = np.where(G.real < 0, -1.0 / (2 * ks * G.real), np.nan) * 1e3
    frac = np.mod(2.0 * np.arctan2(G.imag, G.real) - np.pi, 2 * np.pi) / (2 * np.pi)
    wrap = np.r_[False, np.abs(np.diff(frac)) > 0.5]
    b[wrap] = np.nan
    lo, hi = speed_range
    out = []
    for lobe in range(0, int(60 * freq[-1] / lo) + 2):
        n = 60 * freq / (lobe + frac)
        inside = (n >= lo) & (n <= hi) & np.isfinite(b)
        if inside.any():
            out.append((lobe, n, b))
    return out


# ---------------------------------------------------------------------------
# the figures

def fig05(cfg, surf: Surfaces, path: Path, dpi: int) -> Path:
    load = float(cfg.figures.fig5_load)
    at = surf.lobes_at(load).isel(load=0)
    present = np.flatnonzero(~np.isnan(at.unconditional_b_lim.values))
    lob = at.isel(branch=int(present[0]))  # the first static branch at this load (as _stiffness_at)
    branch_note = f", static branch {int(present[0])} of {present.size}" if present.size > 1 else ""
    speeds = lob.spindle_speed.values
    b = lob.b_lim.values
    finite = b[np.isfinite(b)]
    b_top = float(cfg.grid.chip_width.stop) * 1.2
    if finite.size and finite.max() < 4 * b_top:  # show the cusps where neighbouring lobes meet
        b_top = max(b_top, float(finite.max()) * 1.1)
    chip_eq = load / (direction_factor(cfg.cutting.angle) * float(cfg.cutting.ks) * float(cfg.feed))
    k = _stiffness_at(cfg, surf, load)

    fig = Figure(figsize=(9, 5.2), layout="constrained")
    ax = fig.add_subplot()
    ax.fill_between(speeds, 0, np.minimum(b, b_top), color=STABLE_C, zorder=0, label="stable (below the envelope)")
    ax.fill_between(speeds, np.minimum(b, b_top), b_top, color=UNSTABLE_C, zorder=0, label="unstable")
    for lobe, n, bl in _individual_lobes(cfg, k, (speeds[0], speeds[-1])):
        ax.plot(n, bl, color="0.45", lw=0.8, ls="--", zorder=1)
    ax.plot([], [], color="0.45", lw=0.8, ls="--", label="individual lobes N = 0, 1, 2, ...")
    # name each lobe in the middle of the speed span where it is the critical one
    numbers = lob.lobe_number.values
    for lobe in np.unique(numbers[numbers >= 0]):
        idx = np.flatnonzero(numbers == lobe)
        j = idx[idx.size // 2]
        if np.isfinite(b[j]) and b[j] < b_top:
            rising = j + 1 < b.size and b[j + 1] > b[j]  # put the label above the curve, away from it
            ax.annotate(f"lobe N={int(lobe)}", (speeds[j], b[j]), xytext=(-8 if rising else 8, 8),
                        textcoords="offset points", ha="right" if rising else "left", va="bottom",
                        fontsize=9, color="0.15",
                        bbox=dict(boxstyle="round,pad=0.2", fc="w", ec="0.6", alpha=0.8))
    ax.plot(speeds, b, color="#1f4e9c", lw=2, zorder=2, label="lobe diagram b_lim (lower envelope)")
    b_min = float(lob.unconditional_b_lim)
    ax.axhline(b_min, color="k", lw=0.8, ls=":", zorder=2,
               label=f"unconditional limit {b_min:.2f} mm")
    ax.set(xlim=(speeds[0], speeds[-1]), ylim=(0, b_top), xlabel="spindle speed n [rpm]",
           ylabel="limiting chip width b_lim [mm]",
           title=f"Fig. 5  Linear stability lobes of the structure linearized at tool X-force {load:g} N"
                 f"{branch_note}\n"
                 f"(static operating point; at feed {_feed_text(cfg.feed)} this is the cut b = {chip_eq:.2f} mm)")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    return save_figure(fig, path, dpi)


def _stiffness_at(cfg, surf: Surfaces, load: float) -> np.ndarray:
    """Joint tangent stiffnesses (N/m) of branch 0 at ``load``."""
    step = float(cfg.lobes.load_step)
    if abs(load / step - round(load / step)) < 1e-9:
        lin = surf.linearization(load)
        i = int(np.argmin(np.abs(lin["load"].values - load)))
        k = lin.stiffness.isel(load=i).transpose("branch", "joint").values
    else:
        k = linearize.compute(cfg, np.array([load])).stiffness.isel(load=0).transpose("branch", "joint").values
    return k[np.flatnonzero(~np.isnan(k).any(axis=-1))[0]]


def fig06(cfg, surf: Surfaces, path: Path, dpi: int) -> Path:
    law = make_joint(cfg.joint)
    structure = make_structure(cfg.structure)
    f_max = linearize.max_load(cfg)
    lin = surf.linearization(f_max)
    i = int(np.argmin(np.abs(lin["load"].values - f_max)))
    op = lin.isel(load=i)
    d_op = op.deflection.transpose("branch", "joint").values  # m
    if isinstance(law, HertzJoint):
        x0 = law.x0
        d = np.linspace(-3 * x0, 3 * x0, 1201)
        # the stiffness has a vertical tangent at d = +-x0: resolve it (it is continuous)
        near = x0 * (1 - np.geomspace(1e-6, 0.05, 200))
        d = np.unique(np.r_[d, near, -near, x0, -x0])
        law_text = (f"Hertz guideway: k = {law.k:.3g} N/m^1.5, preload Fp = {law.preload:g} N, "
                    f"x0 = {x0 * 1e6:.2f} µm")
    elif isinstance(law, LinearJoint):
        span = max(1.5 * np.nanmax(np.abs(d_op)), 1e-6)
        d = np.linspace(-span, span, 401)
        law_text = f"linear joint: k = {law.k / 1e6:.4g} N/µm"
    else:
        d = np.linspace(law.deflection[0], law.deflection[-1], 1201)
        law_text = f"tabulated joint law ({Path(law.source).name})"
    k_d, f_d = law.stiffness(d) / 1e6, law.force(d)  # N/µm, N
    k0 = float(law.stiffness(0.0)) / 1e6

    fig = Figure(figsize=(10, 7.8), layout="constrained")
    ax_k, ax_f = fig.subplots(2, 1, sharex=True)
    ax_k.plot(d * 1e6, k_d, color="#1f4e9c", lw=2, label="tangent stiffness dF/dd")
    ax_f.plot(d * 1e6, f_d, color="#1f4e9c", lw=2, label="restoring force F(d)")
    if not isinstance(law, (HertzJoint, LinearJoint)):  # tabulated: show the points the curve goes through
        ax_f.plot(np.asarray(law.deflection) * 1e6, law.force_table, "o", ms=3, color="k",
                  label=f"table points ({len(law.deflection)})")
    ax_k.plot([0], [k0], "o", color="k", ms=6, zorder=3, label=f"zero deflection: {k0:.2f} N/µm")
    ax_k.axhline(k0, color="k", lw=0.6, ls=":")
    if isinstance(law, HertzJoint):
        k_x0 = float(law.stiffness(x0)) / 1e6
        for ax in (ax_k, ax_f):
            for s in (-1, 1):
                ax.axvline(s * x0 * 1e6, color="#b22222", lw=1, ls="--",
                           label=(f"d = ±x0 = ±{x0 * 1e6:.2f} µm: preload lost (one ball row unloaded)"
                                  if (s == 1 and ax is ax_k) else None))
        ax_k.annotate(f"{k_x0:.2f} N/µm at d = x0\n({(1 - k_x0 / k0):.0%} below zero deflection)",
                      (x0 * 1e6, k_x0), xytext=(12, -4), textcoords="offset points", fontsize=8, va="top")
        fl = law.preload_loss_force
        ax_f.axhline(fl, color="#b22222", lw=0.6, ls=":")
        ax_f.axhline(-fl, color="#b22222", lw=0.6, ls=":")
        ax_f.annotate(f"±2^1.5 Fp = ±{fl:.0f} N", (d[0] * 1e6, fl), xytext=(4, 3), textcoords="offset points",
                      fontsize=8, color="#b22222")
    # static operating points of the guideways at the largest load of this feed
    markers, colors = ("s", "^"), ("#2a9d2a", "#e07b00")
    for b_i in range(d_op.shape[0]):
        for j in range(d_op.shape[1]):
            dj = d_op[b_i, j]
            if np.isnan(dj):
                continue
            lab = (f"guideway {j + 1} at F_x = {f_max:g} N: d = {dj * 1e6:.2f} µm, "
                   f"k = {float(law.stiffness(dj)) / 1e6:.1f} N/µm, F = {float(law.force(dj)):.0f} N"
                   + (f" (branch {b_i})" if d_op.shape[0] > 1 else ""))
            ax_k.plot(dj * 1e6, float(law.stiffness(dj)) / 1e6, markers[j % 2], color=colors[j % 2], ms=8,
                      mec="k", zorder=4, label=lab)
            ax_f.plot(dj * 1e6, float(law.force(dj)), markers[j % 2], color=colors[j % 2], ms=8, mec="k", zorder=4)
    split = structure.load_split(1.0)
    k_low = float(np.nanmin(k_d))
    ax_k.set(ylabel="joint tangent stiffness dF/dd [N/µm]",
             ylim=(min(0.0, 1.1 * k_low), 1.08 * float(np.nanmax(k_d))))
    if k_low < 0:
        ax_k.axhline(0, color="k", lw=0.8)
        ax_k.axhspan(min(0.0, 1.1 * k_low), 0, color="#f4cccc", alpha=0.5, zorder=0,
                     label="negative stiffness: statically unstable")
    ax_f.set(xlabel="joint deflection d [µm] (from the preloaded equilibrium)", ylabel="joint force F(d) [N]")
    ax_k.set_title(f"Fig. 6  Joint tangent stiffness and force vs deflection of one guideway\n{law_text}\n"
                   f"markers: static operating points at the largest load of feed {_feed_text(cfg.feed)} "
                   f"(F_x = {f_max:g} N; joint forces {split[0] * f_max:.0f} N and {split[1] * f_max:.0f} N)",
                   fontsize=10)
    ax_k.legend(loc="lower left", fontsize=8, framealpha=0.9)
    ax_f.legend(loc="upper left", fontsize=8)
    for ax in (ax_k, ax_f):
        ax.grid(alpha=0.3)
        ax.set_xlim(d[0] * 1e6, d[-1] * 1e6)
    return save_figure(fig, path, dpi)


def fig10(cfg, surf: Surfaces, slop_ds: xr.Dataset, path: Path, dpi: int) -> Path:
    feed = float(cfg.feed)
    widths = np.sort(np.asarray(list(cfg.figures.fig10_chip_widths), dtype=float))
    c = direction_factor(cfg.cutting.angle) * float(cfg.cutting.ks) * feed  # N per mm of chip width
    step = float(cfg.lobes.load_step)
    chip = slop_ds.chip_width.values
    speeds = slop_ds.spindle_speed.values
    half = 0.25 * float(np.min(np.diff(widths))) if widths.size > 1 else 0.1 * (chip[-1] - chip[0])
    y_lo, y_hi = _chip_ylim(chip)
    palette = ["#c0392b", "#27ae60", "#8e44ad", "#d35400", "#16a085", "#2c3e50"]

    fig = Figure(figsize=(10, 6), layout="constrained")
    ax = fig.add_subplot()
    _shade_map(ax, slop_ds, alpha=0.55)
    handles = _map_legend_handles()
    for i, b in enumerate(widths):
        load = round(b * c / step) * step  # nearest cache-grid load
        lob = surf.lobes([load]).isel(load=0)
        # with several static branches SLOP takes the most critical one
        with np.errstate(all="ignore"):
            b_lim = np.nanmin(np.where(np.isnan(lob.b_lim.values), np.inf, lob.b_lim.values), axis=0)
        n_br = int((~np.isnan(lob.unconditional_b_lim.values)).sum())
        col = palette[i % len(palette)]
        lo, hi = max(b - half, y_lo), min(b + half, y_hi)  # band, inside the SLOP grid
        if hi <= lo:
            continue
        # the stripes: this diagram's stable/unstable verdict inside its band of chip widths
        band = np.linspace(lo, hi, 25)
        verdict = (band[:, None] < b_lim[None, :]).astype(float)
        ax.pcolormesh(cell_edges(speeds), np.linspace(lo, hi, 26), verdict,
                      cmap=ListedColormap([STRIPE_UNSTABLE, STRIPE_STABLE]), vmin=0, vmax=1, shading="flat",
                      zorder=1, rasterized=True)
        ax.axhline(lo, color=col, lw=0.6, zorder=2)
        ax.axhline(hi, color=col, lw=0.6, zorder=2)
        h, = ax.plot(speeds, b_lim, color=col, lw=1.6, ls="--", zorder=3,
                     label=f"lobes at {load:g} N (cut b = {b:g} mm); band {lo:.2f}-{hi:.2f} mm "
                           f"= {lo * c:.0f}-{hi * c:.0f} N" + (f"; min over {n_br} branches" if n_br > 1 else ""))
        handles.append(h)
        ax.annotate(f"{load:g} N", (speeds[-1], b), xytext=(4, 0), textcoords="offset points",
                    va="center", fontsize=9, color=col, fontweight="bold", annotation_clip=False)
    handles += [Patch(facecolor=STRIPE_STABLE, label="per-load diagram stable in its band"),
                Patch(facecolor=STRIPE_UNSTABLE, label="per-load diagram unstable in its band")]
    h, = ax.plot(speeds, slop_ds.b_crit.values, color="k", lw=2.2, zorder=4,
                 label="SLOP boundary b_crit (smallest unstable b)")
    handles.append(h)
    ax.set(xlim=(speeds[0], speeds[-1]), ylim=(y_lo, y_hi), xlabel="spindle speed n [rpm]",
           ylabel="chip width b [mm]",
           title=f"Fig. 10  SLOP synthesis at feed {_feed_text(feed)}: per-load linearized lobe diagrams, "
                 f"each valid in its own band of chip widths\n(load of a cut F_x = Ks b h sin(beta) = "
                 f"{c:.0f} N per mm of chip width), and the synthesized SLOP map")
    ax.title.set_fontsize(10)
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=8)
    return save_figure(fig, path, dpi)


def fig16(cfg, surf: Surfaces, path: Path, dpi: int) -> Path:
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the 3d projection)

    lob = surf.lob
    n_branch = int(lob.sizes["branch"])
    ds = lob.isel(branch=0)
    b = ds.b_lim.values  # (load, speed)
    loads, speeds = ds["load"].values, ds.spindle_speed.values
    finite = b[np.isfinite(b)]
    chip_stop = float(cfg.grid.chip_width.stop)
    vmax = float(np.ceil(min(np.percentile(finite, 98), 3 * chip_stop))) if finite.size else chip_stop
    cmap = colormaps["viridis"].with_extremes(over="#f4a6a6", bad="white")
    branch_note = f" - branch 0 of {n_branch} static branches" if n_branch > 1 else ""
    fig = Figure(figsize=(15, 6.2), layout="constrained")
    ax = fig.add_subplot(1, 2, 1)
    mesh = ax.pcolormesh(cell_edges(speeds), cell_edges(loads), np.ma.masked_invalid(np.where(np.isinf(b), vmax * 10, b)),
                         cmap=cmap, vmin=0, vmax=vmax, shading="flat", rasterized=True)
    cb = fig.colorbar(mesh, ax=ax, extend="max", pad=0.01)
    cb.set_label(f"b_lim [mm] (above {vmax:g} mm: pink; none: white)")
    # where SLOP reads the surface for this feed: b_lim(F, n) = F / (Ks h sin beta)
    c = direction_factor(cfg.cutting.angle) * float(cfg.cutting.ks) * float(cfg.feed)
    with np.errstate(invalid="ignore"):
        margin = np.where(np.isfinite(b), b - loads[:, None] / c, 1.0)
    if np.nanmin(margin) < 0 < np.nanmax(margin):
        ax.contour(speeds, loads, margin, levels=[0.0], colors="w", linewidths=1.2, linestyles="--")
        ax.plot([], [], color="w", ls="--",
                label=f"SLOP boundary of {_feed_text(cfg.feed)}: b_lim(F_x, n) = F_x / (Ks h sin beta)")
    law = make_joint(cfg.joint)
    if isinstance(law, HertzJoint):
        split = np.abs(make_structure(cfg.structure).load_split(1.0))
        for j, s in enumerate(split):
            f_loss = law.preload_loss_force / s
            if f_loss <= loads[-1]:
                ax.axhline(f_loss, color="#ff7f0e", lw=1.2, ls=":")
                ax.annotate(f"guideway {j + 1} loses preload (F_x = {f_loss:.0f} N)", (speeds[0], f_loss),
                            xytext=(4, 3), textcoords="offset points", color="#ff7f0e", fontsize=8,
                            bbox=dict(boxstyle="round,pad=0.2", fc="0.15", ec="none", alpha=0.7))
    ax.set(xlabel="spindle speed n [rpm]", ylabel="tool X-force (static load) F_x [N]",
           title="b_lim(load, n): linearized lobe diagram at every cached load")
    if ax.get_legend_handles_labels()[0]:
        leg = ax.legend(loc="upper right", fontsize=8, facecolor="0.3", framealpha=0.8)
        for t in leg.get_texts():
            t.set_color("w")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    rs, cs = max(1, loads.size // 120), max(1, speeds.size // 120)
    S, L = np.meshgrid(speeds[::cs], loads[::rs])
    Z = np.where(np.isnan(b), np.nan, np.minimum(b, vmax))[::rs, ::cs]  # inf -> top; NaN (no branch) -> hole
    ax3.plot_surface(S, L, Z, cmap=cmap, vmin=0, vmax=vmax, rstride=1, cstride=1, linewidth=0,
                     antialiased=False, rasterized=True)
    ax3.set(xlabel="spindle speed n [rpm]", ylabel="tool X-force F_x [N]", zlabel="b_lim [mm]",
            zlim=(0, vmax), title=f"3D view (b_lim clipped at {vmax:g} mm), as paper Fig. 16")
    ax3.view_init(elev=30, azim=-60)
    fig.suptitle(f"Fig. 16  Surface of the per-load lobe diagrams b_lim(F_x, n) from lobes.zarr "
                 f"(loads 0-{loads[-1]:g} N, step {float(cfg.lobes.load_step):g} N){branch_note}; "
                 f"overlay for feed {_feed_text(cfg.feed)}")
    return save_figure(fig, path, dpi)


def slop_key(cfg, feed: float) -> tuple[str, str]:
    """(attribute, value) a slop.zarr of ``feed`` made from this configuration
    carries: the slop stage's input key (lobes, feed, chip widths, baseline)."""
    return "input_key", slop_stage.input_key(OmegaConf.merge(cfg, {"feed": float(feed)}))


def feed_maps(cfg, surf: Surfaces, feeds) -> dict[float, tuple[xr.Dataset, str]]:
    """SLOP map per feed: from the store when its slop.zarr was made from this
    configuration, else computed in memory. Values: (dataset, "store"|"memory")."""
    out = {}
    for h in feeds:
        ds = store.open_dataset(store.path_of(cfg, "slop", h))
        attr, key = slop_key(cfg, h)
        if ds is not None and ds.attrs.get(attr) == key:
            out[h] = (ds.load(), "store")
        else:
            out[h] = (surf.slop(h), "memory")
    return out


def fig17(cfg, maps: dict, path: Path, dpi: int) -> Path:
    """Top: b_crit of every feed on one plot. Bottom: each feed's full SLOP
    map (b_crit alone hides the stable islands above it)."""
    feed = float(cfg.feed)
    hs = sorted(maps)
    cmap = colormaps["plasma"]
    colors = {h: cmap(0.85 * i / max(len(hs) - 1, 1)) for i, h in enumerate(hs)}
    n_cols = min(len(hs), 4)
    n_rows = int(np.ceil(len(hs) / n_cols))
    fig = Figure(figsize=(12, 6.2 + 2.6 * n_rows), layout="constrained")
    grid = fig.add_gridspec(1 + n_rows, n_cols, height_ratios=[2.4] + [1.0] * n_rows)
    ax = fig.add_subplot(grid[0, :])
    chip = maps[hs[0]][0].chip_width.values
    speeds = maps[hs[0]][0].spindle_speed.values
    for h in hs:
        ds = maps[h][0]
        ax.plot(ds.spindle_speed.values, ds.b_crit.values, lw=2.6 if h == feed else 1.8, color=colors[h],
                label=f"h = {_feed_text(h)}" + (" (this feed)" if h == feed else ""))
    ax.set(xlim=(speeds[0], speeds[-1]), ylim=_chip_ylim(chip), xlabel="spindle speed n [rpm]",
           ylabel="SLOP boundary b_crit [mm]")
    ax.grid(alpha=0.3)
    ax.set_title("SLOP boundaries b_crit (smallest unstable chip width per speed; a gap: every chip width "
                 f"{chip[0]:g}-{chip[-1]:g} mm is stable there)", fontsize=10)
    ax.legend(title="feed per revolution", loc="upper right", fontsize=9, framealpha=0.9)
    for i, h in enumerate(hs):
        ds = maps[h][0]
        sub = fig.add_subplot(grid[1 + i // n_cols, i % n_cols], sharex=ax)
        _shade_map(sub, ds)
        sub.plot(ds.spindle_speed.values, ds.b_crit.values, color=colors[h], lw=1.4)
        sub.set(ylim=_chip_ylim(ds.chip_width.values), xlabel="spindle speed n [rpm]")
        sub.set_title(f"SLOP map, h = {_feed_text(h)}", fontsize=9)
        sub.tick_params(labelsize=8)
        if i % n_cols == 0:
            sub.set_ylabel("chip width b [mm]")
    fig.legend(handles=_map_legend_handles() + [Line2D([], [], color="0.3", label="b_crit (lowest unstable b); "
                                                       "stable cells above it are islands")],
               loc="outside lower center", ncol=3, fontsize=8)
    fig.suptitle("Fig. 17  SLOP lobe diagrams for different feeds (same structure, joint law and lobe cache)")
    return save_figure(fig, path, dpi)


def fig18(cfg, surf: Surfaces, path: Path, dpi: int) -> Path:
    feed = float(cfg.feed)
    wide = grid_values(cfg.figures.wide_speed)
    ds = surf.slop(feed, wide)
    base = float(cfg.slop.baseline_load)
    fig = Figure(figsize=(12, 5.5), layout="constrained")
    ax = fig.add_subplot()
    _shade_map(ax, ds)
    chip = ds.chip_width.values
    handles = _map_legend_handles()
    handles += ax.plot(wide, ds.b_crit.values, color="k", lw=1.6, label="SLOP boundary b_crit")
    handles += ax.plot(wide, ds.linear_b_lim.values, color="#d62728", lw=1.6,
                       label=f"linear lobes (linearization at F_x = {base:g} N)")
    ax.set(xlim=(wide[0], wide[-1]), ylim=_chip_ylim(chip), xlabel="spindle speed n [rpm]",
           ylabel="chip width b [mm]",
           title=f"Fig. 18  SLOP at feed {_feed_text(feed)} vs linear stability lobes, "
                 f"{wide[0]:g}-{wide[-1]:g} rpm (step {float(cfg.figures.wide_speed.step):g} rpm)")
    ax.legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.9)
    return save_figure(fig, path, dpi)


# ---------------------------------------------------------------------------

def run(cfg) -> StageResult:
    out_dir = store.feed_dir(cfg) / "figures"
    out_dir.mkdir(parents=True, exist_ok=True)
    dpi = int(cfg.figures.dpi)
    surf = Surfaces(cfg)
    if surf.lob is None or surf.lin is None:
        raise RuntimeError("the linearization/lobe cache is missing or stale: run stage=lobes")
    slop_path = store.path_of(cfg, "slop")
    slop_ds = store.open_dataset(slop_path)
    if slop_ds is None:
        raise RuntimeError(f"{slop_path} is missing: run stage=slop")
    attr, key = slop_key(cfg, float(cfg.feed))
    if slop_ds.attrs.get(attr) != key:
        raise RuntimeError(f"{slop_path} was made from another configuration: run stage=slop")
    slop_ds = slop_ds.load()
    feed = float(cfg.feed)
    feeds = sorted(set(float(h) for h in cfg.figures.feeds) | set(store.feeds_in_store(store.root(cfg))) | {feed})
    maps = feed_maps(cfg, surf, [h for h in feeds if h != feed])
    maps[feed] = (slop_ds, "store")
    paths = [
        fig05(cfg, surf, out_dir / f"{NAMES[0]}.png", dpi),
        fig06(cfg, surf, out_dir / f"{NAMES[1]}.png", dpi),
        fig10(cfg, surf, slop_ds, out_dir / f"{NAMES[2]}.png", dpi),
        fig16(cfg, surf, out_dir / f"{NAMES[3]}.png", dpi),
        fig17(cfg, maps, out_dir / f"{NAMES[4]}.png", dpi),
        fig18(cfg, surf, out_dir / f"{NAMES[5]}.png", dpi),
    ]
    in_memory = [h for h, (_, src) in maps.items() if src == "memory"]
    note = (f"; in memory: {surf.computed['linearizations']} linearizations, "
            f"{surf.computed['lobe_loads']} lobe diagrams"
            + (f", SLOP of feeds {', '.join(f'{h:g}' for h in in_memory)} mm/rev" if in_memory else ""))
    return StageResult(f"{len(paths)} figures: {', '.join(p.stem for p in paths)}{note}", [out_dir],
                       {"figures": len(paths), "in_memory_feeds": len(in_memory), **surf.computed})
