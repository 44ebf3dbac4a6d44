"""Figures of the robust-stability stage: Fig. R1 (the zone map with the SLOP
boundary, the linear lobes, contours of the critical perturbation and the
recommended cuts) and Fig. R2 (the critical perturbation against the chip
width at a few speeds)."""
from __future__ import annotations

from dataclasses import dataclass

from typing import TYPE_CHECKING

import numpy as np

from ..model import mm, to_um
from . import cell_edges, chip_ylim, feed_text, figure, mpl

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@dataclass
class RobustInputs:
    robust: object  # robust.zarr (xr.Dataset)
    slop: object  # the SLOP map on the same grid (xr.Dataset)
    recommended: list  # rows of stages.robust.recommendations
    feed: float  # mm/rev


ZONE_COLOURS = ("#cfe8cf", "#ffd27f", "#e6e6e6")  # robust, unsafe, unstable


@figure("figR1_zones", "Fig. R1: robust stability: the unsafe zone under the SLOP boundary, its critical "
                       "perturbation and the recommended cuts", "robust")
def fig_r1(inp: RobustInputs) -> Figure:
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    ds, slop = inp.robust, inp.slop
    n, b = ds.spindle_speed.values, ds.chip_width.values
    zone = ds.zone.values.astype(float)
    crit_um = to_um(ds.critical_perturbation.values)
    fig = mpl().Figure(figsize=(11, 6.5), layout="constrained")
    ax = fig.add_subplot()
    ax.pcolormesh(cell_edges(n), cell_edges(b), zone, cmap=ListedColormap(ZONE_COLOURS), vmin=-0.5, vmax=2.5,
                  shading="flat", rasterized=True)
    from matplotlib.lines import Line2D

    if b.size > 1 and n.size > 1:  # the SLOP boundary: every edge of its stable region (islands too)
        ax.contour(n, b, slop.stable.values.astype(float), levels=[0.5], colors="k", linewidths=2)
    ax.plot(n, slop.linear_b_lim.values, color="#d62728", lw=1.4, ls="--", label="linear lobes")
    unsafe = zone == 1
    if unsafe.sum() >= 4 and np.isfinite(crit_um[unsafe]).any():
        vals = crit_um[unsafe & np.isfinite(crit_um)]
        levels = np.unique(np.round(np.percentile(vals, [20, 50, 80]), 2))
        if levels.size:
            field = np.where(unsafe, crit_um, np.nan)
            cs = ax.contour(n, b, field, levels=levels, colors="#7a4b00", linewidths=0.9)
            feed_um = float(to_um(mm(inp.feed)))
            ax.clabel(cs, fmt=lambda v: f"{v:.2g} um ({v / feed_um:.2f} h)", fontsize=7)
    for k, rec in enumerate(inp.recommended):
        ax.plot(rec["spindle_speed_rpm"], rec["chip_width_mm"], "*" if k == 0 else "o",
                ms=14 if k == 0 else 7, mfc="#1f77b4", mec="k", zorder=5)
    handles = [Patch(color=c, label=l) for c, l in zip(ZONE_COLOURS, (
        f"robustly stable ({np.mean(zone == 0):.1%})", f"unsafe: stable, but chatter coexists ({np.mean(unsafe):.1%})",
        f"unstable ({np.mean(zone == 2):.1%})"))]
    handles += [Line2D([], [], color="k", lw=2, label="SLOP boundary"), *ax.get_legend_handles_labels()[0]]
    if inp.recommended:
        handles.append(Line2D([], [], ls="", marker="*", ms=12, mfc="#1f77b4", mec="k",
                              label="recommended: best cut (star), best of each pocket (dots)"))
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.9)
    ax.set(xlim=(n[0], n[-1]), ylim=chip_ylim(b), xlabel="spindle speed n [rpm]", ylabel="chip width b [mm]",
           title=f"Fig. R1  Robust stability at feed {feed_text(inp.feed)}: contours of the critical perturbation "
                 "(the smallest disturbance that ends in chatter) in um and feeds h")
    ax.title.set_fontsize(10)
    return fig


@figure("figR2_critical_perturbation", "Fig. R2: the critical perturbation against the chip width at the speeds "
                                       "with the widest unsafe zone", "robust")
def fig_r2(inp: RobustInputs) -> Figure:
    ds, slop = inp.robust, inp.slop
    n, b = ds.spindle_speed.values, ds.chip_width.values
    zone = ds.zone.values
    crit = to_um(ds.critical_perturbation.values)
    counts = (zone == 1).sum(axis=0)
    picks = [j for j in np.argsort(-counts, kind="stable")[:4] if counts[j] > 0]
    fig = mpl().Figure(figsize=(9, 5.5), layout="constrained")
    ax = fig.add_subplot()
    # an upper bound where even the smallest seed chatters and a* is that seed's (critical_is_bound)
    bound = ds.critical_is_bound.values & (ds.critical_perturbation.values == ds.critical_waviness.values)
    for j in sorted(picks):
        m = zone[:, j] == 1
        ax.plot(b[m], crit[m, j], "o-", ms=4, label=f"{n[j]:g} rpm (SLOP boundary {slop.b_crit.values[j]:g} mm)")
        if (m & bound[:, j]).any():
            ax.plot(b[m & bound[:, j]], crit[m & bound[:, j], j], "v", ms=8, color=ax.lines[-1].get_color(),
                    mfc="none")
        if np.isfinite(slop.b_crit.values[j]):
            ax.axvline(slop.b_crit.values[j], color=ax.lines[-1].get_color(), lw=0.8, ls=":")
    if not picks:
        ax.text(0.5, 0.5, "no unsafe zone on this grid", transform=ax.transAxes, ha="center")
    if any(((zone[:, j] == 1) & bound[:, j]).any() for j in picks):
        ax.plot([], [], "v", ms=8, color="0.3", mfc="none", label="an upper bound: the smallest seed tried chatters")
    feed_um = float(to_um(mm(inp.feed)))
    ax.axhline(feed_um, color="0.4", lw=0.8, ls="--", label=f"the feed h = {feed_um:g} um")
    ax.set(xlabel="chip width b [mm]", ylabel="critical perturbation a* [um]", yscale="log",
           title=f"Fig. R2  Critical perturbation in the unsafe zone, feed {feed_text(inp.feed)}:\nit shrinks to "
                 "zero at the boundary of a subcritical Hopf bifurcation")  # one line ran past the figure's edge
    ax.title.set_fontsize(10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return fig
