"""Figures of the comparison stage: Fig. 13 (time-domain maximal deflection),
Fig. 14 (SLOP over the time-domain stability map), Fig. 15 (chatter-frequency
maps, SLOP and time domain side by side)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from matplotlib.figure import Figure

from pipeline import store

from .figures import cell_edges as _edges
from .figures import save_figure


def fig13(ds, td, path: Path, dpi: int):
    from matplotlib.colors import LogNorm
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the 3d projection)

    n, b = td.spindle_speed.values, td.chip_width.values
    z = td.max_deflection.values * 1e6
    fig = Figure(figsize=(13, 5))
    ax = fig.add_subplot(1, 2, 1)
    m = ax.pcolormesh(_edges(n), _edges(b), z, shading="flat", cmap="magma",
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
    fig.suptitle(f"Fig. 13: time-domain maximal deflection, feed {float(ds.attrs['feed']):g} mm/rev")
    fig.tight_layout()
    save_figure(fig, path, dpi)


def fig14(ds, td, path: Path, dpi: int):
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    n, b = ds.spindle_speed.values, ds.chip_width.values
    colours = ["#cfe8cf", "#f2b8b5", "#ffe08a", "#9ecae1"]
    fig = Figure(figsize=(10, 6))
    ax = fig.subplots()
    ax.pcolormesh(_edges(n), _edges(b), ds.agreement.values, cmap=ListedColormap(colours),
                  vmin=-0.5, vmax=3.5, shading="flat")
    # boundaries drawn between the last stable and the first unstable cell of each speed
    half = 0.5 * float(np.diff(b[:2])[0]) if b.size > 1 else 0.0
    ne = _edges(n)
    for values, style in ((ds.slop_b_crit.values, dict(color="k", lw=2, label="SLOP boundary")),
                          (ds.timedomain_b_crit.values, dict(color="tab:blue", lw=1.5, ls="--",
                                                             label="time-domain boundary"))):
        ax.stairs(values - half, ne, baseline=None, **style)
    a = ds.attrs
    labels = [f"both stable ({a['fraction_both_stable']:.1%})", f"both unstable ({a['fraction_both_unstable']:.1%})",
              f"SLOP-only unstable: conservative ({a['fraction_slop_only_unstable']:.1%})",
              f"time-domain-only unstable: missed chatter ({a['fraction_timedomain_only_unstable']:.1%})"]
    handles = [Patch(color=c, label=l) for c, l in zip(colours, labels)]
    ax.legend(handles=handles + ax.get_legend_handles_labels()[0], fontsize=8, loc="upper right")
    ax.set_xlabel("spindle speed [rpm]")
    ax.set_ylabel("chip width [mm]")
    ax.set_title(f"Fig. 14: SLOP vs time domain, feed {float(a['feed']):g} mm/rev "
                 f"(agree {a['agreement_fraction']:.1%}, mean |boundary distance| "
                 f"{a['mean_abs_boundary_distance_mm']:.2f} mm)")
    fig.tight_layout()
    save_figure(fig, path, dpi)


def fig15(ds, td, path: Path, dpi: int):
    n, b = ds.spindle_speed.values, ds.chip_width.values
    f_slop = ds.slop_chatter_frequency.values
    f_td = np.where(td.stable.values.astype(bool), np.nan, td.chatter_frequency.values)
    both = np.concatenate([f_slop[np.isfinite(f_slop)], f_td[np.isfinite(f_td)]])
    lo, hi = (np.percentile(both, [1, 99]) if both.size else (0, 1))
    fig = Figure(figsize=(13, 5.5), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    for ax, z, title in ((axes[0], f_slop, "(a) SLOP"), (axes[1], f_td, "(b) time domain")):
        m = ax.pcolormesh(_edges(n), _edges(b), z, vmin=lo, vmax=hi, cmap="viridis", shading="flat")
        ax.set_xlabel("spindle speed [rpm]")
        ax.set_title(title)
    axes[0].set_ylabel("chip width [mm]")
    fig.colorbar(m, ax=axes, label="chatter frequency [Hz] (same scale)")
    fig.suptitle(f"Fig. 15: chatter frequency of the unstable cuts, feed {float(ds.attrs['feed']):g} mm/rev "
                 f"(white: stable); median |SLOP - time domain| where both are unstable "
                 f"{ds.attrs['median_abs_frequency_error_hz']:.1f} Hz")
    save_figure(fig, path, dpi)


def draw(cfg, ds, td) -> list[Path]:
    out = store.feed_dir(cfg) / "figures"
    out.mkdir(parents=True, exist_ok=True)
    dpi = int(cfg.figures.dpi)
    paths = []
    for name, fn in (("fig13_max_deflection.png", fig13), ("fig14_slop_vs_timedomain.png", fig14),
                     ("fig15_chatter_frequency.png", fig15)):
        fn(ds, td, out / name, dpi)
        paths.append(out / name)
    return paths
