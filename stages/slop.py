"""Stage `slop`: the SLOP stability map of one feed from the lobe surface
(feed-<h>/slop.zarr): stable(chip_width, spindle_speed), the chatter
frequency, b_crit per speed and the linear baseline, plus ``slop.csv``
beside it (b_crit and the linear lobes per speed, for spreadsheets)."""
from __future__ import annotations

import json

import numpy as np

from pipeline import store
from pipeline.config import grid_values
from pipeline.context import Context, existing
from pipeline.model import feed

from pipeline.surface import SLOP, of_run

from . import Stage, StageResult


def headline(ds) -> dict:
    b = ds.b_crit.values
    return {"unstable_share": float(1.0 - float(ds.stable.mean())),
            "min_b_crit_mm": float(np.nanmin(b)) if np.isfinite(b).any() else float("nan")}


def below_grid(ds) -> int:
    """Speeds unstable already at the map's first chip width: b_crit there is
    that width, an upper bound of the limit, which lies below the grid."""
    return int(np.sum(ds.b_crit.values == float(ds.chip_width.values[0])))


def summary(ctx: Context, ds, note="") -> str:
    h = headline(ds)
    chip = ds.chip_width.values
    limit = (f"min b_crit {h['min_b_crit_mm']:.3g} mm" if np.isfinite(h["min_b_crit_mm"])
             else f"no unstable cut up to {float(chip[-1]):g} mm")
    n_below = below_grid(ds)
    if n_below:
        limit += (f" (unstable already at the first chip width {float(chip[0]):g} mm at {n_below} of "
                  f"{ds.sizes['spindle_speed']} speeds: there the limit lies below the grid; lower "
                  "grid.chip_width.start to find it)")
    return (f"feed {ctx.feed:g} mm/rev: {ds.sizes['chip_width']} x {ds.sizes['spindle_speed']} cuts, "
            f"{h['unstable_share']:.1%} unstable, {limit}{note}")


def export_csv(ds, path):
    """b_crit and linear_b_lim per speed as CSV (mm, rpm), for spreadsheets."""
    first = float(ds.chip_width.values[0])
    lines = ["# SLOP limits at feed %g mm/rev; b_crit: smallest unstable chip width (empty: none in range; "
             "%g, the first chip width of the map: unstable already there, the limit lies below the grid)"
             % (float(ds.attrs["feed"]), first), "spindle_speed_rpm,b_crit_mm,linear_b_lim_mm"]
    for n, b, lin in zip(ds.spindle_speed.values, ds.b_crit.values, ds.linear_b_lim.values):
        lines.append(f"{n:g},{'' if np.isnan(b) else f'{b:g}'},{'' if not np.isfinite(lin) else f'{lin:.6g}'}")
    return store.write_text(path, "\n".join(lines) + "\n")


def run(ctx: Context) -> StageResult:
    path = ctx.output("slop")
    csv = path.with_suffix(".csv")
    with store.lock(path):
        old, note = existing(ctx, "slop", path)
        if old is not None:
            if not csv.exists():
                export_csv(old, csv)
            return StageResult(f"feed {ctx.feed:g} mm/rev: up to date", [path, csv],
                               {"computed": 0, **headline(old)})
        surf = of_run(ctx, reads=("linearize", "lobes"))
        cfg = ctx.cfg
        ds = surf.slop(feed(cfg), grid_values(cfg.grid.chip_width), float(cfg.slop.baseline_load))
        caches = {"linearization": ctx.output("linearize").relative_to(ctx.root).as_posix(),
                  "lobes": ctx.output("lobes").relative_to(ctx.root).as_posix()}
        ds = ctx.stamp(ds, "slop", headline=json.dumps(headline(ds)), caches=json.dumps(caches))
        store.write_atomic(ds, path)
        export_csv(ds, csv)
    return StageResult(summary(ctx, ds, f" ({note})" if note else ""), [path, csv],
                       {"computed": 1, **headline(ds), "in_memory_lobe_loads": surf.computed["lobe_loads"]})


STAGE = Stage(
    name="slop", run=run, store="slop", variables=SLOP, needs=("lobes",),
    outputs=lambda ctx: [ctx.feed_dir() / "slop.zarr", ctx.feed_dir() / "slop.csv"],
    params=("feed", "grid.chip_width", "slop.baseline_load"), format=2)
