"""Stage `compare`: SLOP vs the nonlinear time-domain sweep of one feed
(feed-<h>/comparison.zarr, Fig. 13, 14, 15).

SLOP is evaluated on exactly the time-domain grid (its chip widths and
speeds; the lobe surface is computed at those speeds from the cached
linearizations), not resampled from the SLOP picture. Per cut: the agreement
category; per speed: both boundaries and their distance (mm); where both are
unstable: the chatter-frequency error (Hz). Summary fractions are attributes.
Under DVC it also writes the fractions as DVC metrics and both boundaries
as DVC plots (``<root>/dvc/``).
"""
from __future__ import annotations

import json
from typing import TYPE_CHECKING

import numpy as np

from pipeline import store, sweep, timedomain
from pipeline.config import percent
from pipeline.context import Context, MissingInput, existing
from pipeline.model import feed
from pipeline.declared import Var, data_vars
from pipeline.physics import compare as cmp
from pipeline.physics.slop import smallest_unstable

from pipeline.surface import of_run

from . import Stage, StageResult

if TYPE_CHECKING:
    import xarray as xr


G, S = ("chip_width", "spindle_speed"), ("spindle_speed",)
#: the variables of comparison.zarr (``pipeline.declared``): what ``compute`` writes and the contract checks
VARIABLES = {
    "agreement": Var(G, "1", "SLOP vs time domain per cut"),
    "slop_stable": Var(G, "1", "SLOP verdict on the time-domain grid"),
    "slop_chatter_frequency": Var(G, "Hz", "SLOP chatter frequency on the time-domain grid (NaN where stable)"),
    "frequency_error": Var(G, "Hz", "SLOP minus time-domain chatter frequency where both are unstable"),
    "slop_b_crit": Var(S, "mm", "SLOP boundary: smallest unstable chip width"),
    "timedomain_b_crit": Var(S, "mm", "time-domain boundary: smallest unstable chip width"),
    "boundary_distance": Var(S, "mm", "SLOP boundary minus time-domain boundary (negative: SLOP conservative; "
                                      "NaN where either has no unstable width in range or is unstable "
                                      "already at the first chip width, its boundary below the grid)"),
}


def slop_on_grid(ctx: Context, chip_width: np.ndarray, spindle_speed: np.ndarray) -> xr.Dataset:
    """SLOP map of the current feed on the given grid (in memory)."""
    surf = of_run(ctx, lobes=None, reads=("linearize",))
    if surf.lin is None:
        raise MissingInput("the linearization cache is missing: run stage=linearize")
    return surf.slop(feed(ctx.cfg), chip_width, float(ctx.cfg.slop.baseline_load), speeds=spindle_speed)


def compute(ctx: Context, td: xr.Dataset) -> xr.Dataset:
    import xarray as xr

    chip = td.chip_width.values
    speeds = td.spindle_speed.values
    s = slop_on_grid(ctx, chip, speeds)
    td_stable = td.stable.values.astype(bool)
    codes = cmp.agreement(s.stable.values, td_stable)
    frac = cmp.fractions(codes)
    b_slop = s.b_crit.values
    b_td = smallest_unstable(chip, td_stable)
    # a boundary at the grid's first chip width is unstable already there: it lies at or below it, so its
    # distance to the other is not measured (two of them would read as a perfect 0 mm)
    below = (b_slop == chip[0]) | (b_td == chip[0])
    distance = np.where(below, np.nan, b_slop - b_td)
    both = codes == cmp.BOTH_UNSTABLE
    f_err = np.where(both, s.chatter_frequency.values - td.chatter_frequency.values, np.nan)
    ds = xr.Dataset(
        data_vars(VARIABLES, {"agreement": codes, "slop_stable": s.stable.values,
                              "slop_chatter_frequency": s.chatter_frequency.values, "frequency_error": f_err,
                              "slop_b_crit": b_slop, "timedomain_b_crit": b_td, "boundary_distance": distance},
                  attrs={"agreement": {"flag_values": list(range(4)), "flag_meanings": " ".join(cmp.MEANINGS)}}),
        coords={"chip_width": td.chip_width.variable, "spindle_speed": td.spindle_speed.variable},
    )
    ok = np.isfinite(distance)
    one_sided = int(np.sum((np.isfinite(b_slop) != np.isfinite(b_td)) & ~below))  # in range for one only
    ds.attrs.update({f"fraction_{k}": v_ for k, v_ in frac.items()})
    ds.attrs.update({
        "agreement_fraction": frac["both_stable"] + frac["both_unstable"],
        "mean_abs_boundary_distance_mm": float(np.mean(np.abs(distance[ok]))) if ok.any() else float("nan"),
        "mean_boundary_distance_mm": float(np.mean(distance[ok])) if ok.any() else float("nan"),
        "speeds_with_both_boundaries": int(ok.sum()),
        "speeds_with_one_boundary": one_sided,
        "speeds_with_a_boundary_below_the_grid": int(below.sum()),
        # over the cuts both call unstable that have a time-domain frequency (a cut stopped early has none)
        "cuts_with_a_frequency_error": int(np.isfinite(f_err).sum()),
        "median_abs_frequency_error_hz": float(np.nanmedian(np.abs(f_err))) if both.any() else float("nan"),
        "mean_abs_frequency_error_hz": float(np.nanmean(np.abs(f_err))) if both.any() else float("nan"),
    })
    return ds


def read_sweep(ctx: Context) -> xr.Dataset:
    """The feed's time-domain store in memory, checked and complete."""
    path = ctx.output("timedomain")
    if not path.exists():
        raise MissingInput("no time-domain sweep for this feed: run stage=timedomain")
    # waited for: the sweep stage of this run found the sweep finished, so another run holds its lock only
    # for a moment (to check its blocks or to consolidate it)
    with store.lock(path, what=" (a time-domain sweep is running)"):
        st = sweep.state(path, timedomain.VARIABLES)
        if st.attrs.get("input_key") != ctx.key("timedomain"):
            raise MissingInput(f"{path} was made from other inputs: run stage=timedomain")
        if not bool(st.done.all()):
            raise MissingInput(f"the time-domain sweep is incomplete ({int(st.done.sum())}/{st.done.size} cuts "
                               "done" + (f", {len(st.damaged)} damaged blocks" if st.damaged else "")
                               + "): rerun stage=timedomain to finish it")
        return store.open_zarr(path, chunks=None).load()


def summary(ds) -> str:
    a = ds.attrs
    n_both = int((ds.agreement.values == cmp.BOTH_UNSTABLE).sum())
    return (f"{ds.agreement.size} cuts: agree {percent(a['agreement_fraction'])} "
            f"(both stable {percent(a['fraction_both_stable'])}, both unstable {percent(a['fraction_both_unstable'])}), "
            f"SLOP-only unstable {percent(a['fraction_slop_only_unstable'])}, "
            f"time-domain-only unstable {percent(a['fraction_timedomain_only_unstable'])}; "
            f"mean |boundary distance| {a['mean_abs_boundary_distance_mm']:.3f} mm over "
            f"{a['speeds_with_both_boundaries']} speeds ({a['speeds_with_one_boundary']} with one boundary only"
            + (f", {a['speeds_with_a_boundary_below_the_grid']} with one at the first chip width "
               f"{float(ds.chip_width[0]):g} mm, below the grid: not measured"
               if a.get("speeds_with_a_boundary_below_the_grid") else "")
            + f"), median |frequency error| {a['median_abs_frequency_error_hz']:.1f} Hz"
            + (f" over {a['cuts_with_a_frequency_error']} of {n_both} cuts both call unstable (the others stopped "
               "early: no frequency)" if a.get("cuts_with_a_frequency_error", n_both) < n_both else ""))


def run(ctx: Context) -> StageResult:
    from pipeline.plotting import draw_recorded  # matplotlib: only where figures are drawn
    from pipeline.plotting.validation import CompareInputs

    path = ctx.output("compare")
    td = read_sweep(ctx)
    with store.lock(path):
        ds, note = existing(ctx, "compare", path)
        up = ds is not None
        if not up:
            ds = compute(ctx, td)
            ds = ctx.stamp(ds, "compare", headline=json.dumps({"agreement": ds.attrs["agreement_fraction"]}))
            store.write_atomic(ds, path)
    dpi = int(ctx.cfg.figures.dpi)
    figs, _ = draw_recorded("compare", f"{ctx.key('compare')}-dpi{dpi}", lambda: CompareInputs(ds, td),
                            ctx.feed_dir() / "figures", dpi)
    a = ds.attrs
    numbers = {k: v for k, v in a.items() if k.startswith(("fraction", "mean", "median", "agreement"))}
    numbers["agreement"] = a["agreement_fraction"]
    return StageResult(("up to date; " if up else "") + summary(ds) + (f" ({note})" if note else ""),
                       [path, *figs], numbers)


def dvc_files(ctx: Context) -> dict:
    """DVC's metrics (the fractions) and plots (the boundaries per speed)."""
    ds = store.open_dataset(ctx.output("compare"))
    a = ds.attrs
    metrics = {k: float(a[k]) for k in sorted(a) if k.startswith(("fraction_", "mean_", "median_"))
               or k == "agreement_fraction"}
    rows = ["spindle_speed_rpm,slop_b_crit_mm,timedomain_b_crit_mm"]
    for n, bs, bt in zip(ds.spindle_speed.values, ds.slop_b_crit.values, ds.timedomain_b_crit.values):
        rows.append(f"{n:g},{'' if np.isnan(bs) else f'{bs:g}'},{'' if np.isnan(bt) else f'{bt:g}'}")
    return {"dvc/metrics.json": json.dumps({"feed": ctx.feed, **metrics}, indent=1, sort_keys=True) + "\n",
            "dvc/boundaries.csv": "\n".join(rows) + "\n"}


STAGE = Stage(
    name="compare", run=run, store="comparison", variables=VARIABLES, needs=("slop", "timedomain"), format=3,
    dvc_metrics=("dvc/metrics.json",), dvc_plots=("dvc/boundaries.csv",), dvc_files=dvc_files)
