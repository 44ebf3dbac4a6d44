"""Stage `slop`: the SLOP stability map of one feed from the cached lobe
surface (feed-<h>/slop.zarr): stable(chip_width, spindle_speed), the chatter
frequency, b_crit per speed and the linear baseline."""
from __future__ import annotations

import numpy as np
import xarray as xr

from pipeline import store
from omegaconf import OmegaConf

from pipeline.config import digest, grid_values, lobes_key
from pipeline.physics.cutting import cut_load
from pipeline.physics.slop import stability_map, surface_at_loads

from . import StageResult
from . import lobes as lobes_stage


def compute(cfg, lob: xr.Dataset, feed: float, chip_width: np.ndarray) -> xr.Dataset:
    """SLOP map of ``feed`` (mm/rev) over ``chip_width`` (mm) x the surface's speeds."""
    b_lim = lob.b_lim.transpose("branch", "load", "spindle_speed").values
    f_ch = lob.chatter_frequency.transpose("branch", "load", "spindle_speed").values
    loads = lob["load"].values
    cut = cut_load(chip_width, feed, cfg.cutting.ks, cfg.cutting.angle)
    b_at, f_at = surface_at_loads(b_lim, f_ch, loads, cut)
    stable, freq, b_crit = stability_map(chip_width, b_at, f_at)
    base_b, _ = surface_at_loads(b_lim, f_ch, loads, [float(cfg.slop.baseline_load)])
    v = store.variable
    w, s = ("chip_width",), ("spindle_speed",)
    return xr.Dataset(
        {
            "stable": v(w + s, stable, "1", "SLOP verdict: stable on every static branch"),
            "chatter_frequency": v(w + s, freq, "Hz", "SLOP chatter frequency (NaN where stable)"),
            "b_crit": v(s, b_crit, "mm", "smallest unstable chip width (NaN: none in range)"),
            "linear_b_lim": v(s, base_b[0, 0], "mm",
                              f"linear lobes at the baseline load {float(cfg.slop.baseline_load):g} N"),
            "cut_load": v(w, cut, "N", "static tool X-force of the cut, Ks b h sin(beta)"),
        },
        coords={
            "chip_width": v(w, chip_width, "mm", "chip width"),
            "spindle_speed": lob.spindle_speed.variable,
        },
        attrs={"feed": float(feed), "feed_units": "mm/rev"},
    )


def input_key(cfg) -> str:
    """What the SLOP map of this feed depends on: the lobe surface, feed, chip widths, baseline."""
    return digest({"lobes": lobes_key(cfg), "feed": float(cfg.feed), "baseline": float(cfg.slop.baseline_load),
                    "chip_width": OmegaConf.to_container(cfg.grid.chip_width)})


def run(cfg) -> StageResult:
    path = store.path_of(cfg, "slop")
    key = input_key(cfg)
    old = store.open_dataset(path)
    if old is not None and old.attrs.get("input_key") == key:
        return StageResult(f"feed {float(cfg.feed):g} mm/rev: up to date", [path], {"computed": 0})
    lob = lobes_stage.cached(cfg)
    if lob is None:
        raise RuntimeError("the lobe surface is missing or stale: run stage=lobes")
    chip = grid_values(cfg.grid.chip_width)
    ds = compute(cfg, lob.load(), float(cfg.feed), chip)
    store.stamp(ds, cfg, lobes_key=lobes_key(cfg), input_key=key)
    store.write_atomic(ds, path)
    unstable = 1.0 - float(ds.stable.mean())
    return StageResult(
        f"feed {float(cfg.feed):g} mm/rev: {ds.sizes['chip_width']} x {ds.sizes['spindle_speed']} cuts, "
        f"{unstable:.1%} unstable, min b_crit {float(ds.b_crit.min()):.3g} mm", [path],
        {"computed": 1, "unstable_fraction": unstable})
