"""Stage `compare`: SLOP vs the nonlinear time-domain sweep of one feed
(feed-<h>/comparison.zarr, Fig. 13, 14, 15).

SLOP is evaluated on exactly the time-domain grid (its chip widths and
speeds; the lobe surface is computed at those speeds from the cached
linearizations), not resampled from the SLOP picture. Per cut: the agreement
category; per speed: both boundaries and their distance (mm); where both are
unstable: the chatter-frequency error (Hz). Summary fractions are attributes.
"""
from __future__ import annotations

import numpy as np
import xarray as xr

from pipeline import store
from pipeline.config import digest
from pipeline.physics import compare as cmp
from pipeline.physics.cutting import cut_load
from pipeline.physics.slop import smallest_unstable

from . import StageResult
from . import linearize, lobes, slop


def slop_on_grid(cfg, chip_width: np.ndarray, spindle_speed: np.ndarray) -> xr.Dataset:
    """SLOP map of the current feed on the given grid (in memory)."""
    lin = linearize.cached(cfg)
    if lin is None:
        raise RuntimeError("the linearization cache is missing or stale: run stage=linearize")
    need = float(cut_load(np.max(chip_width), float(cfg.feed), cfg.cutting.ks, cfg.cutting.angle))
    lin = lin.load()
    if float(lin["load"].max()) < need:
        raise RuntimeError(f"the linearization cache reaches {float(lin['load'].max()):g} N, "
                           f"the time-domain grid needs {need:g} N: run stage=linearize")
    lob = lobes.compute(cfg, lin, spindle_speed)
    return slop.compute(cfg, lob, float(cfg.feed), chip_width)


def compute(cfg, td: xr.Dataset) -> xr.Dataset:
    chip = td.chip_width.values
    speeds = td.spindle_speed.values
    s = slop_on_grid(cfg, chip, speeds)
    td_stable = td.stable.values.astype(bool)
    codes = cmp.agreement(s.stable.values, td_stable)
    frac = cmp.fractions(codes)
    b_slop = s.b_crit.values
    b_td = smallest_unstable(chip, td_stable)
    distance = b_slop - b_td
    both = codes == cmp.BOTH_UNSTABLE
    f_err = np.where(both, s.chatter_frequency.values - td.chatter_frequency.values, np.nan)
    v = store.variable
    g = ("chip_width", "spindle_speed")
    ds = xr.Dataset(
        {
            "agreement": v(g, codes, "1", "SLOP vs time domain per cut",
                           flag_values=list(range(4)), flag_meanings=" ".join(cmp.MEANINGS)),
            "slop_stable": v(g, s.stable.values, "1", "SLOP verdict on the time-domain grid"),
            "slop_chatter_frequency": v(g, s.chatter_frequency.values, "Hz",
                                        "SLOP chatter frequency on the time-domain grid (NaN where stable)"),
            "frequency_error": v(g, f_err, "Hz",
                                 "SLOP minus time-domain chatter frequency where both are unstable"),
            "slop_b_crit": v(("spindle_speed",), b_slop, "mm", "SLOP boundary: smallest unstable chip width"),
            "timedomain_b_crit": v(("spindle_speed",), b_td, "mm",
                                   "time-domain boundary: smallest unstable chip width"),
            "boundary_distance": v(("spindle_speed",), distance, "mm",
                                   "SLOP boundary minus time-domain boundary (negative: SLOP conservative; "
                                   "NaN where either has no unstable width in range)"),
        },
        coords={"chip_width": td.chip_width.variable, "spindle_speed": td.spindle_speed.variable},
    )
    ok = np.isfinite(distance)
    one_sided = int(np.sum(np.isfinite(b_slop) != np.isfinite(b_td)))  # a boundary in range for one only
    ds.attrs.update({f"fraction_{k}": v_ for k, v_ in frac.items()})
    ds.attrs.update({
        "agreement_fraction": frac["both_stable"] + frac["both_unstable"],
        "mean_abs_boundary_distance_mm": float(np.mean(np.abs(distance[ok]))) if ok.any() else float("nan"),
        "mean_boundary_distance_mm": float(np.mean(distance[ok])) if ok.any() else float("nan"),
        "speeds_with_both_boundaries": int(ok.sum()),
        "speeds_with_one_boundary": one_sided,
        "median_abs_frequency_error_hz": float(np.nanmedian(np.abs(f_err))) if both.any() else float("nan"),
        "mean_abs_frequency_error_hz": float(np.nanmean(np.abs(f_err))) if both.any() else float("nan"),
        "feed": float(cfg.feed), "feed_units": "mm/rev",
    })
    return ds


#: version of this stage's output: bump it when the dataset changes, so that older
#: stores are recomputed instead of being taken as up to date
FORMAT = 2


def input_key(cfg, td: xr.Dataset) -> str:
    return digest({"slop": slop.input_key(cfg), "timedomain": td.attrs.get("input_key"), "format": FORMAT})


def run(cfg) -> StageResult:
    path = store.path_of(cfg, "comparison")
    td = store.open_dataset(store.path_of(cfg, "timedomain"))
    if td is None:
        raise RuntimeError("no time-domain sweep for this feed: run stage=timedomain")
    td = td.load()
    if not bool(td.done.values.all()):
        raise RuntimeError(f"the time-domain sweep is incomplete ({int(td.done.sum())}/{td.done.size} cuts "
                           "done): rerun stage=timedomain to finish it")
    key = input_key(cfg, td)
    old = store.open_dataset(path)
    if old is not None and old.attrs.get("input_key") == key:
        ds = old.load()
        note = "up to date; "
    else:
        ds = store.stamp(compute(cfg, td), cfg, input_key=key)
        store.write_atomic(ds, path)
        note = ""
    from . import compare_figures

    figs = compare_figures.draw(cfg, ds, td)
    a = ds.attrs
    summary = (f"{note}{ds.agreement.size} cuts: agree {a['agreement_fraction']:.1%} "
               f"(both stable {a['fraction_both_stable']:.1%}, both unstable {a['fraction_both_unstable']:.1%}), "
               f"SLOP-only unstable {a['fraction_slop_only_unstable']:.1%}, "
               f"time-domain-only unstable {a['fraction_timedomain_only_unstable']:.1%}; "
               f"mean |boundary distance| {a['mean_abs_boundary_distance_mm']:.3f} mm over "
               f"{a['speeds_with_both_boundaries']} speeds ({a['speeds_with_one_boundary']} with one boundary only), "
               f"median |frequency error| {a['median_abs_frequency_error_hz']:.1f} Hz")
    return StageResult(summary, [path, *figs], {k: v for k, v in a.items() if k.startswith(("fraction", "mean", "median", "agreement"))})
