"""The figures of a study (stage ``study``), drawn from its dataset: Fig. D1
(the design chart) and D2 (stable share, best removal rate and the linear
promise per design) of a grid study, Fig. U1 (the probability map) and U2
(the Sobol indices) of a montecarlo study.

Each figure takes the study's dataset (in memory) and returns a Figure; a
study draws the figures of its kind (``applicable``) into
``<experiment>/studies/<name>-figures/``, recorded by the study's key so that
a rerun with the same key and intact files draws nothing (``draw``).
"""
from __future__ import annotations

import json
import textwrap
from typing import TYPE_CHECKING

import numpy as np

from . import cell_edges, figure, mpl

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _meta(ds):
    keys = json.loads(ds.attrs.get("keys", "[]"))
    kind = ds.attrs.get("kind", "grid")
    if kind == "grid":
        names = [d for d in ds.done.dims]
    else:
        names = [n for n in ds.coords if ds[n].dims == ("sample",) and n != "sample"]
    units = {n: ds[n].attrs.get("units", "1") for n in names}
    return kind, keys, names, units


def _label(name, units):
    return f"{name} ({units})" if units not in ("1", "") else name


def _feed(ds):
    return f", feed {float(ds.feed):g} mm/rev" if "feed" in ds.coords and ds.feed.ndim == 0 else ""


def _best_index(ds):
    share = np.asarray(ds.stable_share.values, dtype=float)
    return np.unravel_index(int(np.nanargmax(share)), share.shape)


@figure("figD1_design_chart", "Fig. D1: design chart: b_crit against spindle speed for each design (one key) or "
                              "the stable share over two keys, the best design marked", "study")
def fig_d1(ds) -> Figure:
    _, keys, names, units = _meta(ds)
    fig = mpl().Figure(figsize=(10.5, 5.4), layout="constrained")
    ax = fig.add_subplot()
    best = _best_index(ds)
    if len(names) == 1:
        name = names[0]
        values = ds[name].values
        cmap = mpl().colormaps["viridis"]
        speeds = ds.spindle_speed.values
        top = float(ds.chip_width.values[-1])
        for i, v in enumerate(values):
            c = cmap(i / max(len(values) - 1, 1))
            b = ds.b_crit.isel({name: i}).values
            is_best = i == best[0]
            ax.plot(speeds, np.where(np.isnan(b), top, b), color="crimson" if is_best else c,
                    lw=2.6 if is_best else 1.2, zorder=3 if is_best else 2,
                    label=f"{name} = {v:g} {units[name]}" + (" (best)" if is_best else ""))
            bb, bn = float(ds.best_chip_width.values[i]), float(ds.best_spindle_speed.values[i])
            if np.isfinite(bb):
                ax.plot(bn, bb, marker="*" if is_best else "o", ms=14 if is_best else 6,
                        color="crimson" if is_best else c, mec="k", mew=0.6, zorder=4)
        ax.set_xlabel("spindle speed n (rpm)")
        ax.set_ylabel("b_crit: smallest SLOP-unstable chip width (mm)")
        ax.set_ylim(float(cell_edges(ds.chip_width.values)[0]), top * 1.02)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), title="markers: most productive\n"
                  "cut with margins", title_fontsize=8)
        ax.set_title(f"Design chart over {keys[0]} (largest stable share: {name} = {values[best[0]]:g} "
                     f"{units[name]}, {float(ds.stable_share.values[best]):.1%}){_feed(ds)}", fontsize=10)
    else:
        x, y = names
        share = ds.stable_share.transpose(x, y).values
        mesh = ax.pcolormesh(cell_edges(np.arange(ds[x].size)), cell_edges(np.arange(ds[y].size)), share.T * 100,
                             cmap="viridis", shading="flat")
        for i in range(ds[x].size):
            for j in range(ds[y].size):
                ax.text(i, j, f"{share[i, j]:.0%}", ha="center", va="center", fontsize=8,
                        color="w" if share[i, j] < np.nanmax(share) * 0.7 else "k")
        bi, bj = best if ds.stable_share.dims == (x, y) else best[::-1]
        ax.add_patch(mpl().Rectangle((bi - 0.5, bj - 0.5), 1, 1, fill=False, ec="crimson", lw=3, zorder=3))
        ax.set_xticks(np.arange(ds[x].size), [f"{v:g}" for v in ds[x].values])
        ax.set_yticks(np.arange(ds[y].size), [f"{v:g}" for v in ds[y].values])
        ax.set_xlabel(f"{keys[0]} ({units[x]})")
        ax.set_ylabel(f"{keys[1]} ({units[y]})")
        fig.colorbar(mesh, ax=ax, label="SLOP-stable share of the (b, n) grid (%)")
        ax.set_title(f"Stable share over {keys[0]} x {keys[1]} (best, framed: {x} = {ds[x].values[bi]:g}, {y} = "
                     f"{ds[y].values[bj]:g}){_feed(ds)}", fontsize=10)
    return fig


@figure("figD2_design_numbers", "Fig. D2: stable share, most productive stable cut (removal rate) and the linear "
                                "baseline's promise at that speed, per design", "study")
def fig_d2(ds) -> Figure:
    _, keys, names, units = _meta(ds)
    fig = mpl().Figure(figsize=(11, 5.0), layout="constrained")
    ax = fig.add_subplot()
    ax2 = ax.twinx()
    x = names[0]
    xv = ds[x].values
    groups = [(None, ds)] if len(names) == 1 else [(v, ds.isel({names[1]: j})) for j, v in
                                                   enumerate(ds[names[1]].values)]
    cmap = mpl().colormaps["tab10"]
    for g, (v, sub) in enumerate(groups):
        c = cmap(g % 10)
        tag = "" if v is None else f", {names[1]} = {v:g}"
        ax.plot(xv, sub.stable_share.values * 100, "-o", color=c, lw=1.8, label=f"stable share{tag}")
        ax2.plot(xv, sub.best_removal_rate.values, "--s", color=c, lw=1.2, ms=5,
                 label=f"best removal rate (SLOP){tag}")
        ax2.plot(xv, sub.linear_removal_rate.values, ":^", color=c, lw=1.0, ms=5,
                 label=f"linear baseline's promise{tag}")
    best = _best_index(ds)
    ax.axvline(xv[best[0]], color="crimson", lw=1, alpha=0.6)
    ax.set_xlabel(_label(keys[0], units[x]))
    ax.set_ylabel("SLOP-stable share of the (b, n) grid (%)")
    ax2.set_ylabel("removal rate b h v_c (cm^3/min)")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left", bbox_to_anchor=(1.12, 1.0))
    ax.set_title(f"Per design: stable share (solid), most productive stable cut with margins (dashed), "
                 f"linear promise (dotted){_feed(ds)}", fontsize=9)
    return fig


@figure("figU1_probability_map", "Fig. U1: probability that a cut is SLOP-stable under the study's uncertainties, "
                                 "with its 5/50/95 % contours and the deterministic SLOP boundary", "study")
def fig_u1(ds) -> Figure:
    fig = mpl().Figure(figsize=(9.5, 6.4), layout="constrained")
    ax = fig.add_subplot()
    chip, speeds = ds.chip_width.values, ds.spindle_speed.values
    p = ds.probability_stable.values
    mesh = ax.pcolormesh(cell_edges(speeds), cell_edges(chip), p, cmap="RdYlBu", vmin=0, vmax=1, shading="flat",
                         rasterized=True)
    cs = ax.contour(speeds, chip, p, levels=[0.05, 0.5, 0.95], colors=["k", "k", "k"],
                    linestyles=[":", "--", "-"], linewidths=[1.0, 1.2, 1.4])
    ax.clabel(cs, fmt={0.05: "5 %", 0.5: "50 %", 0.95: "95 %"}, fontsize=7)
    if "deterministic_b_crit" in ds:
        ax.step(speeds, ds.deterministic_b_crit.values, where="mid", color="magenta", lw=1.6)
    handles = [mpl().Line2D([], [], color="k", ls="-", label="P(stable) = 95 %"),
               mpl().Line2D([], [], color="k", ls="--", label="P(stable) = 50 %"),
               mpl().Line2D([], [], color="k", ls=":", label="P(stable) = 5 %"),
               mpl().Line2D([], [], color="magenta", lw=1.6, label="deterministic SLOP boundary b_crit")]
    if "recommended_chip_width" in ds and np.isfinite(float(ds.recommended_chip_width)):
        conf = ds.attrs.get("confidence", 0.95)
        ax.plot(float(ds.recommended_spindle_speed), float(ds.recommended_chip_width), "*", ms=16, color="lime",
                mec="k")
        handles.append(mpl().Line2D([], [], marker="*", ls="", ms=12, color="lime", mec="k",
                              label=f"recommended cut (P >= {float(conf):g} at the 95 % lower bound, margins): "
                                    f"{float(ds.recommended_removal_rate):.4g} cm^3/min"))
    if "probability_at_cut" in ds:
        ax.plot(float(ds.cut_spindle_speed), float(ds.cut_chip_width), "D", ms=8, color="w", mec="k")
        handles.append(mpl().Line2D([], [], marker="D", ls="", color="w", mec="k",
                              label=f"evaluated cut: P(stable) = {float(ds.probability_at_cut):.2f}"))
    fig.colorbar(mesh, ax=ax, label="probability of SLOP-stable")
    ax.set_xlabel("spindle speed n (rpm)")
    ax.set_ylabel("chip width b (mm)")
    ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.11), ncol=3)
    defs = json.loads(ds.attrs.get("definition", "{}"))
    n = int(ds.probability_stable.attrs.get("samples", 0)) or ds.sizes["sample"]
    ax.set_title("\n".join(textwrap.wrap(f"P(stable) from {n} samples{_feed(ds)}: " + "; ".join(defs.values()),
                                         130)), fontsize=8)
    return fig


@figure("figU2_sobol_indices", "Fig. U2: first-order and total Sobol indices of each uncertain parameter, for the "
                               "stable share and for b_crit (averaged over the speeds)", "study")
def fig_u2(ds) -> Figure:
    keys = json.loads(ds.attrs.get("keys", "[]"))
    fig = mpl().Figure(figsize=(10, 4.8), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    x = np.arange(len(keys))
    for ax, stem, title in ((axes[0], "stable_share", "stable share of the map"),
                            (axes[1], "b_crit_mean", "b_crit (variance-weighted mean over speeds)")):
        s1, st = ds[f"S1_{stem}"].values, ds[f"ST_{stem}"].values
        err1 = ds[f"S1_{stem}_conf"].values if f"S1_{stem}_conf" in ds else None
        errt = ds[f"ST_{stem}_conf"].values if f"ST_{stem}_conf" in ds else None
        ax.bar(x - 0.2, s1, 0.4, yerr=err1, capsize=3, color="#4c72b0", label="first order S1")
        ax.bar(x + 0.2, st, 0.4, yerr=errt, capsize=3, color="#dd8452", label="total ST")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xticks(x, keys, rotation=20, ha="right", fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("Sobol index (share of the variance)")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Global sensitivity (Saltelli's design, N = {int(ds.attrs.get('samples', 0))}){_feed(ds)}",
                 fontsize=10)
    return fig


#: the figures of each kind of study
APPLICABLE = {"grid": ("figD1_design_chart", "figD2_design_numbers"),
              "montecarlo": ("figU1_probability_map",), "sensitivity": ("figU2_sobol_indices",)}


def applicable(ds) -> list[str]:
    kind = ds.attrs.get("kind", "grid")
    names = list(APPLICABLE[kind])
    if kind == "montecarlo" and "ST_stable_share" in ds:
        names += APPLICABLE["sensitivity"]
    return names


def draw(ds, key: str, folder, dpi: int) -> list:
    """Draw the study's figures (those of its kind) into ``folder`` unless drawn
    from the same key and intact (``plotting.draw_recorded``); their paths."""
    from . import draw_recorded

    return draw_recorded("study", key, lambda: ds, folder, dpi, names=applicable(ds))[0]
