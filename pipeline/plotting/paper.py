"""The paper's figures of one feed drawn by the ``figures`` stage: Fig. 5
(linear lobes at one load), 6 (joint stiffness and force), 10 (per-load lobe
diagrams and the SLOP synthesis), 16 (the surface b_lim(load, n)), 17 (SLOP
for several feeds), 18 (SLOP vs linear lobes over a wide speed range)."""
from __future__ import annotations

from dataclasses import dataclass, field

from typing import TYPE_CHECKING

import numpy as np

from ..model import load_per_chip_width, mm
from ..physics.lobes import individual_lobes, resolving_grid
from ..physics.structure import modes, receptance
from . import (STABLE_C, STRIPE_STABLE, STRIPE_UNSTABLE, UNSTABLE_C, cell_edges, chip_ylim, feed_text, figure,
               map_legend_handles, mpl, shade_map)

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@dataclass
class PaperInputs:
    model: object  # pipeline.model.Model
    surf: object  # pipeline.surface.LobeSurface (the caches, grown in memory where a figure needs more)
    slop: object  # this feed's SLOP map (xr.Dataset)
    feed: float  # mm/rev
    f_max: float  # N, largest cut load of this feed
    fig5_load: float  # N
    fig10_chip_widths: list  # mm
    wide_slop: object  # SLOP map of this feed over the wide speed range (xr.Dataset)
    baseline_load: float  # N
    maps: dict = field(default_factory=dict)  # feed -> (SLOP map, "store" | "memory"), Fig. 17


def _stiffness_at(inp: PaperInputs, load: float) -> np.ndarray:
    """Joint tangent stiffnesses (N/m) of the first static branch at ``load``."""
    from ..surface import linearize

    step = inp.surf.load_step
    if abs(load / step - round(load / step)) < 1e-9:
        lin = inp.surf.linearization(load)
        i = int(np.argmin(np.abs(lin["load"].values - load)))
        k = lin.stiffness.isel(load=i).transpose("branch", "joint").values
    else:
        k = linearize(inp.model, np.array([load])).stiffness.isel(load=0).transpose("branch", "joint").values
    return k[np.flatnonzero(~np.isnan(k).any(axis=-1))[0]]


@figure("fig05_linear_lobes", "Fig. 5: linear lobe diagram at one load", "figures")
def fig05(inp: PaperInputs) -> Figure:
    load = inp.fig5_load
    at = inp.surf.lobes_at(load).isel(load=0)
    present = np.flatnonzero(~np.isnan(at.unconditional_b_lim.values))
    lob = at.isel(branch=int(present[0]))  # the first static branch at this load
    branch_note = f", static branch {int(present[0])} of {present.size}" if present.size > 1 else ""
    speeds = lob.spindle_speed.values
    b = lob.b_lim.values
    finite = b[np.isfinite(b)]
    chip = inp.slop.chip_width.values
    b_top = float(chip[-1]) * 1.2
    if finite.size and finite.max() < 4 * b_top:  # show the cusps where neighbouring lobes meet
        b_top = max(b_top, float(finite.max()) * 1.1)
    cut = inp.model.cutting
    chip_eq = load / load_per_chip_width(inp.model, float(mm(inp.feed)))  # mm of chip width at this load
    k = _stiffness_at(inp, load)
    f = inp.surf.frequencies
    fine = resolving_grid(np.linspace(f[0], f[-1], (f.size - 1) * 4 + 1), *modes(inp.model.structure, k))
    G = cut.direction * receptance(inp.model.structure, k[None], 2 * np.pi * fine)[0]

    fig = mpl().Figure(figsize=(9, 5.2), layout="constrained")
    ax = fig.add_subplot()
    ax.fill_between(speeds, 0, np.minimum(b, b_top), color=STABLE_C, zorder=0, label="stable (below the envelope)")
    ax.fill_between(speeds, np.minimum(b, b_top), b_top, color=UNSTABLE_C, zorder=0, label="unstable")
    for _lobe, n, bl in individual_lobes(G, fine, cut.ks, (speeds[0], speeds[-1])):
        ax.plot(n, bl * 1e3, color="0.45", lw=0.8, ls="--", zorder=1)
    ax.plot([], [], color="0.45", lw=0.8, ls="--", label="individual lobes N = 0, 1, 2, ...")
    numbers = lob.lobe_number.values
    for lobe in np.unique(numbers[numbers >= 0]):  # name each lobe where it is the critical one
        idx = np.flatnonzero(numbers == lobe)
        j = idx[idx.size // 2]
        if np.isfinite(b[j]) and b[j] < b_top:
            rising = j + 1 < b.size and b[j + 1] > b[j]  # the label above the curve, away from it
            ax.annotate(f"lobe N={int(lobe)}", (speeds[j], b[j]), xytext=(-8 if rising else 8, 8),
                        textcoords="offset points", ha="right" if rising else "left", va="bottom",
                        fontsize=9, color="0.15", bbox=dict(boxstyle="round,pad=0.2", fc="w", ec="0.6", alpha=0.8))
    ax.plot(speeds, b, color="#1f4e9c", lw=2, zorder=2, label="lobe diagram b_lim (lower envelope)")
    b_min = float(lob.unconditional_b_lim)
    ax.axhline(b_min, color="k", lw=0.8, ls=":", zorder=2, label=f"unconditional limit {b_min:.2f} mm")
    ax.set(xlim=(speeds[0], speeds[-1]), ylim=(0, b_top), xlabel="spindle speed n [rpm]",
           ylabel="limiting chip width b_lim [mm]",
           title=f"Fig. 5  Linear stability lobes of the structure linearized at tool X-force {load:g} N"
                 f"{branch_note}\n(static operating point; at feed {feed_text(inp.feed)} this is the cut "
                 f"b = {chip_eq:.2f} mm)")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    return fig


@figure("fig06_joint_stiffness", "Fig. 6: joint stiffness vs deflection", "figures")
def fig06(inp: PaperInputs) -> Figure:
    law, structure = inp.model.law, inp.model.structure
    lin = inp.surf.linearization(inp.f_max)
    i = int(np.argmin(np.abs(lin["load"].values - inp.f_max)))
    op = lin.isel(load=i)
    d_op = op.deflection.transpose("branch", "joint").values  # m
    span = law.plot_half_span(d_op[np.isfinite(d_op)])
    d = np.linspace(-span, span, 1201)
    marks = [x for x, _ in law.landmarks()]
    for x in marks:  # resolve kinks at the landmarks (the Hertz stiffness has a vertical tangent at +-x0)
        near = x - np.sign(x) * abs(x) * np.geomspace(1e-6, 0.05, 200) if x else np.array([])
        d = np.r_[d, near, x]
    d = np.unique(d)
    k_d, f_d = law.stiffness(d) / 1e6, law.force(d)  # N/µm, N
    k0 = float(law.stiffness(0.0)) / 1e6

    fig = mpl().Figure(figsize=(10, 7.8), layout="constrained")
    ax_k, ax_f = fig.subplots(2, 1, sharex=True)
    ax_k.plot(d * 1e6, k_d, color="#1f4e9c", lw=2, label="tangent stiffness dF/dd")
    ax_f.plot(d * 1e6, f_d, color="#1f4e9c", lw=2, label="restoring force F(d)")
    points = law.table_points()
    if points is not None:
        ax_f.plot(points[0] * 1e6, points[1], "o", ms=3, color="k", label=f"table points ({len(points[0])})")
    ax_k.plot([0], [k0], "o", color="k", ms=6, zorder=3, label=f"zero deflection: {k0:.2f} N/µm")
    ax_k.axhline(k0, color="k", lw=0.6, ls=":")
    for x, label in law.landmarks():
        for ax in (ax_k, ax_f):
            ax.axvline(x * 1e6, color="#b22222", lw=1, ls="--", label=label if (label and ax is ax_k) else None)
        if x > 0:
            kx = float(law.stiffness(x)) / 1e6
            ax_k.annotate(f"{kx:.2f} N/µm at d = {x * 1e6:.2f} µm\n({(1 - kx / k0):.0%} below zero deflection)",
                          (x * 1e6, kx), xytext=(12, -4), textcoords="offset points", fontsize=8, va="top")
    for fl, label in law.landmark_forces():
        for s in (1, -1):
            ax_f.axhline(s * fl, color="#b22222", lw=0.6, ls=":")
        ax_f.annotate(f"±{fl:.0f} N: {label}", (d[0] * 1e6, fl), xytext=(4, 3), textcoords="offset points",
                      fontsize=8, color="#b22222")
    markers, colors = ("s", "^", "D", "v"), ("#2a9d2a", "#e07b00", "#7b2ae0", "#e02a7b")
    for b_i in range(d_op.shape[0]):
        for j in range(d_op.shape[1]):
            dj = d_op[b_i, j]
            if np.isnan(dj):
                continue
            lab = (f"joint {j + 1} at F_x = {inp.f_max:g} N: d = {dj * 1e6:.2f} µm, "
                   f"k = {float(law.stiffness(dj)) / 1e6:.1f} N/µm, F = {float(law.force(dj)):.0f} N"
                   + (f" (branch {b_i})" if d_op.shape[0] > 1 else ""))
            ax_k.plot(dj * 1e6, float(law.stiffness(dj)) / 1e6, markers[j % 4], color=colors[j % 4], ms=8,
                      mec="k", zorder=4, label=lab)
            ax_f.plot(dj * 1e6, float(law.force(dj)), markers[j % 4], color=colors[j % 4], ms=8, mec="k", zorder=4)
    forces = op.joint_force.transpose("branch", "joint").values[0]
    k_low = float(np.nanmin(k_d))
    ax_k.set(ylabel="joint tangent stiffness dF/dd [N/µm]", ylim=(min(0.0, 1.1 * k_low), 1.08 * float(np.nanmax(k_d))))
    if k_low < 0:
        ax_k.axhline(0, color="k", lw=0.8)
        ax_k.axhspan(min(0.0, 1.1 * k_low), 0, color="#f4cccc", alpha=0.5, zorder=0,
                     label="negative stiffness: statically unstable")
    ax_f.set(xlabel="joint deflection d [µm] (from the preloaded equilibrium)", ylabel="joint force F(d) [N]")
    ax_k.set_title(f"Fig. 6  Joint tangent stiffness and force vs deflection of one joint\n{law.describe()}\n"
                   f"markers: static operating points at the largest load of feed {feed_text(inp.feed)} "
                   f"(F_x = {inp.f_max:g} N; joint forces "
                   + ", ".join(f"{x:.0f} N" for x in forces if np.isfinite(x)) + ")", fontsize=10)
    ax_k.legend(loc="lower left", fontsize=8, framealpha=0.9)
    ax_f.legend(loc="upper left", fontsize=8)
    for ax in (ax_k, ax_f):
        ax.grid(alpha=0.3)
        ax.set_xlim(d[0] * 1e6, d[-1] * 1e6)
    return fig


@figure("fig10_slop_synthesis", "Fig. 10: per-load lobe diagrams and the synthesized SLOP map", "figures")
def fig10(inp: PaperInputs) -> Figure:
    slop_ds = inp.slop
    widths = np.sort(np.asarray(list(inp.fig10_chip_widths), dtype=float))
    c = load_per_chip_width(inp.model, float(mm(inp.feed)))  # N per mm of chip width
    step = inp.surf.load_step
    chip = slop_ds.chip_width.values
    speeds = slop_ds.spindle_speed.values
    half = 0.25 * float(np.min(np.diff(widths))) if widths.size > 1 else 0.1 * (chip[-1] - chip[0])
    y_lo, y_hi = chip_ylim(chip)
    palette = ["#c0392b", "#27ae60", "#8e44ad", "#d35400", "#16a085", "#2c3e50"]

    fig = mpl().Figure(figsize=(10, 6), layout="constrained")
    ax = fig.add_subplot()
    shade_map(ax, slop_ds, alpha=0.55)
    handles = map_legend_handles()
    for i, b in enumerate(widths):
        load = round(b * c / step) * step  # nearest cache-grid load
        lob = inp.surf.lobes([load]).isel(load=0)
        with np.errstate(all="ignore"):  # with several static branches SLOP takes the most critical one
            b_lim = np.nanmin(np.where(np.isnan(lob.b_lim.values), np.inf, lob.b_lim.values), axis=0)
        n_br = int((~np.isnan(lob.unconditional_b_lim.values)).sum())
        col = palette[i % len(palette)]
        lo, hi = max(b - half, y_lo), min(b + half, y_hi)  # band, inside the SLOP grid
        if hi <= lo:
            continue
        band = np.linspace(lo, hi, 25)  # this diagram's verdict inside its band of chip widths
        verdict = (band[:, None] < b_lim[None, :]).astype(float)
        ax.pcolormesh(cell_edges(speeds), np.linspace(lo, hi, 26), verdict,
                      cmap=mpl().ListedColormap([STRIPE_UNSTABLE, STRIPE_STABLE]), vmin=0, vmax=1, shading="flat",
                      zorder=1, rasterized=True)
        ax.axhline(lo, color=col, lw=0.6, zorder=2)
        ax.axhline(hi, color=col, lw=0.6, zorder=2)
        h, = ax.plot(speeds, b_lim, color=col, lw=1.6, ls="--", zorder=3,
                     label=f"lobes at {load:g} N (cut b = {b:g} mm); band {lo:.2f}-{hi:.2f} mm "
                           f"= {lo * c:.0f}-{hi * c:.0f} N" + (f"; min over {n_br} branches" if n_br > 1 else ""))
        handles.append(h)
        ax.annotate(f"{load:g} N", (speeds[-1], b), xytext=(4, 0), textcoords="offset points",
                    va="center", fontsize=9, color=col, fontweight="bold", annotation_clip=False)
    handles += [mpl().Patch(facecolor=STRIPE_STABLE, label="per-load diagram stable in its band"),
                mpl().Patch(facecolor=STRIPE_UNSTABLE, label="per-load diagram unstable in its band")]
    h, = ax.plot(speeds, slop_ds.b_crit.values, color="k", lw=2.2, zorder=4,
                 label="SLOP boundary b_crit (smallest unstable b)")
    handles.append(h)
    ax.set(xlim=(speeds[0], speeds[-1]), ylim=(y_lo, y_hi), xlabel="spindle speed n [rpm]",
           ylabel="chip width b [mm]",
           title=f"Fig. 10  SLOP synthesis at feed {feed_text(inp.feed)}: per-load linearized lobe diagrams, "
                 f"each valid in its own band of chip widths\n(load of a cut F_x = Ks b h sin(beta) = "
                 f"{c:.0f} N per mm of chip width), and the synthesized SLOP map")
    ax.title.set_fontsize(10)
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=8)
    return fig


@figure("fig16_blim_surface", "Fig. 16: surface b_lim(load, spindle speed)", "figures")
def fig16(inp: PaperInputs) -> Figure:
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the 3d projection)

    lob = inp.surf.lob
    n_branch = int(lob.sizes["branch"])
    ds = lob.isel(branch=0)
    b = ds.b_lim.values  # (load, speed)
    loads, speeds = ds["load"].values, ds.spindle_speed.values
    finite = b[np.isfinite(b)]
    chip_stop = float(inp.slop.chip_width.values[-1])
    vmax = float(np.ceil(min(np.percentile(finite, 98), 3 * chip_stop))) if finite.size else chip_stop
    cmap = mpl().colormaps["viridis"].with_extremes(over="#f4a6a6", bad="white")
    branch_note = f" - branch 0 of {n_branch} static branches" if n_branch > 1 else ""
    fig = mpl().Figure(figsize=(15, 6.2), layout="constrained")
    ax = fig.add_subplot(1, 2, 1)
    mesh = ax.pcolormesh(cell_edges(speeds), cell_edges(loads),
                         np.ma.masked_invalid(np.where(np.isinf(b), vmax * 10, b)),
                         cmap=cmap, vmin=0, vmax=vmax, shading="flat", rasterized=True)
    cb = fig.colorbar(mesh, ax=ax, extend="max", pad=0.01)
    cb.set_label(f"b_lim [mm] (above {vmax:g} mm: pink; none: white)")
    c = load_per_chip_width(inp.model, float(mm(inp.feed)))  # N per mm: SLOP reads b_lim(F, n) at b = F / c
    with np.errstate(invalid="ignore"):
        margin = np.where(np.isfinite(b), b - loads[:, None] / c, 1.0)
    if np.nanmin(margin) < 0 < np.nanmax(margin):
        ax.contour(speeds, loads, margin, levels=[0.0], colors="w", linewidths=1.2, linestyles="--")
        ax.plot([], [], color="w", ls="--",
                label=f"SLOP boundary of {feed_text(inp.feed)}: b_lim(F_x, n) = F_x / (Ks h sin beta)")
    split = np.abs(inp.model.structure.load_split(1.0)) if hasattr(inp.model.structure, "load_split") else []
    for force, label in inp.model.law.landmark_forces():
        for j, s in enumerate(split):
            f_at = force / s
            if f_at <= loads[-1]:
                ax.axhline(f_at, color="#ff7f0e", lw=1.2, ls=":")
                ax.annotate(f"joint {j + 1} {label} (F_x = {f_at:.0f} N)", (speeds[0], f_at), xytext=(4, 3),
                            textcoords="offset points", color="#ff7f0e", fontsize=8,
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
    fig.suptitle(f"Fig. 16  Surface of the per-load lobe diagrams b_lim(F_x, n) from the lobe cache "
                 f"(loads 0-{loads[-1]:g} N, step {inp.surf.load_step:g} N){branch_note}; "
                 f"overlay for feed {feed_text(inp.feed)}")
    return fig


@figure("fig17_feeds", "Fig. 17: SLOP for several feeds", "figures")
def fig17(inp: PaperInputs) -> Figure:
    """Top: b_crit of every feed on one plot. Bottom: each feed's full SLOP
    map (b_crit alone hides the stable islands above it)."""
    maps = inp.maps
    feed = inp.feed
    hs = sorted(maps)
    cmap = mpl().colormaps["plasma"]
    colors = {h: cmap(0.85 * i / max(len(hs) - 1, 1)) for i, h in enumerate(hs)}
    n_cols = min(len(hs), 4)
    n_rows = int(np.ceil(len(hs) / n_cols))
    fig = mpl().Figure(figsize=(12, 6.2 + 2.6 * n_rows), layout="constrained")
    grid = fig.add_gridspec(1 + n_rows, n_cols, height_ratios=[2.4] + [1.0] * n_rows)
    ax = fig.add_subplot(grid[0, :])
    chip = maps[hs[0]][0].chip_width.values
    speeds = maps[hs[0]][0].spindle_speed.values
    for h in hs:
        ds = maps[h][0]
        ax.plot(ds.spindle_speed.values, ds.b_crit.values, lw=2.6 if h == feed else 1.8, color=colors[h],
                label=f"h = {feed_text(h)}" + (" (this feed)" if h == feed else ""))
    ax.set(xlim=(speeds[0], speeds[-1]), ylim=chip_ylim(chip), xlabel="spindle speed n [rpm]",
           ylabel="SLOP boundary b_crit [mm]")
    ax.grid(alpha=0.3)
    ax.set_title("SLOP boundaries b_crit (smallest unstable chip width per speed; a gap: every chip width "
                 f"{chip[0]:g}-{chip[-1]:g} mm is stable there)", fontsize=10)
    ax.legend(title="feed per revolution", loc="upper right", fontsize=9, framealpha=0.9)
    for i, h in enumerate(hs):
        ds = maps[h][0]
        sub = fig.add_subplot(grid[1 + i // n_cols, i % n_cols], sharex=ax)
        shade_map(sub, ds)
        sub.plot(ds.spindle_speed.values, ds.b_crit.values, color=colors[h], lw=1.4)
        sub.set(ylim=chip_ylim(ds.chip_width.values), xlabel="spindle speed n [rpm]")
        sub.set_title(f"SLOP map, h = {feed_text(h)}", fontsize=9)
        sub.tick_params(labelsize=8)
        if i % n_cols == 0:
            sub.set_ylabel("chip width b [mm]")
    fig.legend(handles=map_legend_handles() + [mpl().Line2D([], [], color="0.3", label="b_crit (lowest unstable b); "
                                                      "stable cells above it are islands")],
               loc="outside lower center", ncol=3, fontsize=8)
    fig.suptitle("Fig. 17  SLOP lobe diagrams for different feeds (same structure, joint law and lobe cache)")
    return fig


@figure("fig18_wide_range", "Fig. 18: SLOP vs linear lobes over a wide speed range", "figures")
def fig18(inp: PaperInputs) -> Figure:
    ds = inp.wide_slop
    wide = ds.spindle_speed.values
    fig = mpl().Figure(figsize=(12, 5.5), layout="constrained")
    ax = fig.add_subplot()
    shade_map(ax, ds)
    chip = ds.chip_width.values
    handles = map_legend_handles()
    handles += ax.plot(wide, ds.b_crit.values, color="k", lw=1.6, label="SLOP boundary b_crit")
    handles += ax.plot(wide, ds.linear_b_lim.values, color="#d62728", lw=1.6,
                       label=f"linear lobes (linearization at F_x = {inp.baseline_load:g} N)")
    step = float(wide[1] - wide[0]) if wide.size > 1 else 0.0
    ax.set(xlim=(wide[0], wide[-1]), ylim=chip_ylim(chip), xlabel="spindle speed n [rpm]",
           ylabel="chip width b [mm]",
           title=f"Fig. 18  SLOP at feed {feed_text(inp.feed)} vs linear stability lobes, "
                 f"{wide[0]:g}-{wide[-1]:g} rpm (step {step:g} rpm)")
    ax.legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.9)
    return fig


__all__ = ["PaperInputs", "UNSTABLE_C"]
