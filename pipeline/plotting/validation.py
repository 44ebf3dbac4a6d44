"""Figures of the validation stages: Fig. 12 (simulated impact compliances,
stage ``impact``), Fig. 13 (time-domain maximal deflection), 14 (SLOP over
the time-domain stability map) and 15 (chatter-frequency maps), stage
``compare``."""
from __future__ import annotations

from dataclasses import dataclass

from typing import TYPE_CHECKING

import numpy as np

from pipeline.config import percent
from pipeline.physics import compare as cmp

from . import cell_edges, figure, mpl

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@dataclass
class CompareInputs:
    comparison: object  # comparison.zarr (xr.Dataset)
    timedomain: object  # timedomain.zarr (xr.Dataset)


@figure("fig12_impact_compliance", "Fig. 12: simulated impact compliances", "impact")
def fig12(ds) -> Figure:
    fig = mpl().Figure(figsize=(8, 5))
    ax = fig.subplots()
    f = ds.frequency.values
    for i in ds.pulse.values:
        row = ds.sel(pulse=i)
        lost = bool(row.preload_lost) if "preload_lost" in ds else False
        ax.semilogy(f, row.compliance.values * 1e6,
                    label=f"{float(row.peak_force):g} N, {float(row.duration) * 1e3:g} ms: peak "
                          f"{float(row.peak_frequency):.2f} Hz" + (" (preload lost)" if lost else ""))
    ax.semilogy(f, ds.linear_compliance.values * 1e6, "k:", lw=1.5, zorder=5,
                label="linearized receptance at 0 N (reference)")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("compliance |X/F| [um/N]")
    ax.set_title("Fig. 12: simulated impact responses of the nonlinear slide")
    ax.set_xlim(f[0], f[-1])
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


@figure("fig13_max_deflection", "Fig. 13: time-domain maximal deflection", "compare")
def fig13(inp: CompareInputs) -> Figure:
    from matplotlib.colors import LogNorm
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the 3d projection)

    td = inp.timedomain
    n, b = td.spindle_speed.values, td.chip_width.values
    z = td.max_deflection.values * 1e6
    fig = mpl().Figure(figsize=(13, 5))
    ax = fig.add_subplot(1, 2, 1)
    m = ax.pcolormesh(cell_edges(n), cell_edges(b), z, shading="flat", cmap="magma",
                      norm=LogNorm(vmin=max(np.nanmin(z[z > 0]), 1e-3), vmax=np.nanmax(z)))
    fig.colorbar(m, ax=ax, label="maximal tool deflection [um]")
    ax.set_xlabel("spindle speed [rpm]")
    ax.set_ylabel("chip width [mm]")
    ax.set_title("time domain: maximal deflection (heat map)")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    N, B = np.meshgrid(n, b)
    ax3.plot_surface(N, B, z, cmap="magma", linewidth=0, antialiased=False, rcount=60, ccount=60)
    ax3.set_xlabel("spindle speed [rpm]")
    ax3.set_ylabel("chip width [mm]")
    ax3.set_zlabel("max deflection [um]")
    ax3.set_title("3D view (paper Fig. 13)")
    fig.suptitle(f"Fig. 13: time-domain maximal deflection, feed {float(inp.comparison.attrs['feed']):g} mm/rev")
    fig.tight_layout()
    return fig


@figure("fig14_slop_vs_timedomain", "Fig. 14: SLOP vs time domain", "compare")
def fig14(inp: CompareInputs) -> Figure:
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    ds = inp.comparison
    n, b = ds.spindle_speed.values, ds.chip_width.values
    colours = ["#cfe8cf", "#f2b8b5", "#ffe08a", "#9ecae1"]
    fig = mpl().Figure(figsize=(10, 6))
    ax = fig.subplots()
    ax.pcolormesh(cell_edges(n), cell_edges(b), ds.agreement.values, cmap=ListedColormap(colours),
                  vmin=-0.5, vmax=3.5, shading="flat")
    # boundaries drawn between the last stable and the first unstable cell of each speed
    half = 0.5 * float(np.diff(b[:2])[0]) if b.size > 1 else 0.0
    ne = cell_edges(n)
    for values, style in ((ds.slop_b_crit.values, dict(color="k", lw=2, label="SLOP boundary")),
                          (ds.timedomain_b_crit.values, dict(color="tab:blue", lw=1.5, ls="--",
                                                             label="time-domain boundary"))):
        ax.stairs(values - half, ne, baseline=None, **style)
    a = ds.attrs
    counts = {k: int((ds.agreement.values == k).sum()) for k in (cmp.SLOP_ONLY, cmp.TIMEDOMAIN_ONLY)}
    labels = [f"both stable ({percent(a['fraction_both_stable'])})",
              f"both unstable ({percent(a['fraction_both_unstable'])})",
              f"SLOP-only unstable: conservative ({percent(a['fraction_slop_only_unstable'])}, "
              f"{counts[cmp.SLOP_ONLY]} cuts)",
              f"time-domain-only unstable: missed chatter ({percent(a['fraction_timedomain_only_unstable'])}, "
              f"{counts[cmp.TIMEDOMAIN_ONLY]} cuts)"]
    handles = [Patch(color=c, label=l) for c, l in zip(colours, labels)]
    ax.legend(handles=handles + ax.get_legend_handles_labels()[0], fontsize=8, loc="upper right")
    ax.set_xlabel("spindle speed [rpm]")
    ax.set_ylabel("chip width [mm]")
    ax.set_title(f"Fig. 14: SLOP vs time domain, feed {float(a['feed']):g} mm/rev "
                 f"(agree {percent(a['agreement_fraction'])}, mean |boundary distance| "
                 f"{a['mean_abs_boundary_distance_mm']:.3f} mm)")
    fig.tight_layout()
    return fig


@figure("fig15_chatter_frequency", "Fig. 15: chatter-frequency maps, SLOP and time domain", "compare")
def fig15(inp: CompareInputs) -> Figure:
    ds, td = inp.comparison, inp.timedomain
    n, b = ds.spindle_speed.values, ds.chip_width.values
    f_slop = ds.slop_chatter_frequency.values
    f_td = np.where(td.stable.values.astype(bool), np.nan, td.chatter_frequency.values)
    both = np.concatenate([f_slop[np.isfinite(f_slop)], f_td[np.isfinite(f_td)]])
    lo, hi = (np.percentile(both, [1, 99]) if both.size else (0, 1))
    fig = mpl().Figure(figsize=(13, 5.5), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    for ax, z, title in ((axes[0], f_slop, "(a) SLOP"), (axes[1], f_td, "(b) time domain")):
        m = ax.pcolormesh(cell_edges(n), cell_edges(b), z, vmin=lo, vmax=hi, cmap="viridis", shading="flat")
        ax.set_xlabel("spindle speed [rpm]")
        ax.set_title(title)
    axes[0].set_ylabel("chip width [mm]")
    fig.colorbar(m, ax=axes, label="chatter frequency [Hz] (same scale)")
    fig.suptitle(f"Fig. 15: chatter frequency of the unstable cuts, feed {float(ds.attrs['feed']):g} mm/rev "
                 f"(white: stable); median |SLOP - time domain| where both are unstable "
                 f"{ds.attrs['median_abs_frequency_error_hz']:.1f} Hz")
    return fig
