"""Stage `robust`: robust stability of one feed on the time-domain grid
-> feed-<h>/robust.zarr (zones, critical perturbation, the chatter orbit
reached), feed-<h>/robust.csv (the recommended cuts), Fig. R1 and R2.

The physics and the disturbance family: ``pipeline.physics.robust``; the
work per block: ``pipeline.robust``; the resumable sweep on the cluster:
``pipeline.sweep.run_stage``. The step entry's verdicts are taken from the
feed's time-domain sweep when it exists complete with the same inputs
(``robust.reuse_sweep``) and the same number of revolutions.

The recommended cuts (``robust.width_margin``, ``robust.speed_margin``,
``cutting.workpiece_diameter``) are drawn from the stored map on every run:
they shape no stored value, so changing them recomputes nothing. A cut keeps
its margins only where the grid resolves them (``physics.robust.safe_with_margins``);
a grid that resolves them at no cut is refused before any work
(``pipeline.config``).
"""
from __future__ import annotations

import numpy as np

from pipeline.robust import FLAGS, VARIABLES, problem, simulate_block, static_states, warm_kernel
from pipeline.sweep import table

from . import Stage, StageResult


def _step_verdicts(ctx, chip_width, spindle_speed, prob):
    """The sweep's step-start results {"stable", "amplitude", "chatter_frequency"}
    (W, S) when they can stand in for ours (complete, same inputs, the sweep's
    number of revolutions, run to the end), else None."""
    from pipeline import store, sweep

    cfg = ctx.cfg
    if (not cfg.robust.reuse_sweep or str(cfg.timedomain.start) != "step" or cfg.robust.revolutions is not None
            or cfg.timedomain.early_stop):
        return None
    path = ctx.output("timedomain")
    attrs = store.root_attrs(path)
    if attrs.get("complete") is not True or attrs.get("input_key") != ctx.key("timedomain"):
        return None
    try:
        st = sweep.state(path, [], repair=False)
    except Exception:  # noqa: BLE001 - a damaged sweep is simply not reused
        return None
    if st.damaged or not st.done.all():
        return None
    return sweep.read(path, "stable", "amplitude", "chatter_frequency")


def recommendations(ctx, ds, slop_grid) -> list[dict]:
    """The best robustly stable cut with margins, and the best of each pocket of
    speed, with what the linear lobes and SLOP alone would have promised there:
    the widest cut each calls stable at that speed, and its zone."""
    from pipeline.model import cutting_speed, feed, mm, to_cm3_per_min
    from pipeline.physics import robust as rb

    cfg = ctx.cfg
    chip = ds.chip_width.values
    speeds = ds.spindle_speed.values
    zone = ds.zone.values
    w, s = float(cfg.robust.width_margin), float(cfg.robust.speed_margin)
    safe = rb.safe_with_margins(zone == rb.ROBUST, chip, speeds, w, s)
    rate = rb.removal_rate(mm(chip)[:, None], feed(cfg), cutting_speed(cfg, speeds)[None, :])
    out = []
    for rec in rb.recommend(safe, mm(chip), speeds, rate):
        i, j = rec["chip_width_index"], rec["spindle_speed_index"]
        b0, b1, n0, n1 = rb.margin_box(chip, speeds, i, j, w, s)
        row = {"spindle_speed_rpm": float(speeds[j]), "chip_width_mm": float(chip[i]),
               "removal_rate_cm3_min": float(to_cm3_per_min(rec["rate"])), "pocket_rpm": f"{speeds[rec['pocket'][0]]:g}-"
                                                                          f"{speeds[rec['pocket'][1]]:g}",
               "checked_mm": f"{b0:g}-{b1:g}", "checked_rpm": f"{n0:g}-{n1:g}"}
        lin = slop_grid.linear_b_lim.values[j]
        for name, called_stable in (("slop", slop_grid.stable.values[:, j]),
                                    ("linear", chip < lin if np.isfinite(lin) else np.ones(chip.size, bool))):
            below = np.flatnonzero(called_stable)
            k = int(below[-1]) if below.size else -1
            row[f"{name}_promise_mm"] = float(chip[k]) if k >= 0 else float("nan")
            row[f"{name}_promise_zone"] = int(zone[k, j]) if k >= 0 else -1
        out.append(row)
    return out


def as_percent(x: float) -> str:
    """A relative margin as a percentage (0.1 -> "10 %"): a bare "+0.1" next to a chip width reads as mm."""
    return f"{100 * float(x):.3g} %"


def margins_text(cfg) -> str:
    """The margins a recommended cut keeps, as the stage checks them."""
    return (f"chip width +{as_percent(cfg.robust.width_margin)}, spindle speed +-{as_percent(cfg.robust.speed_margin)}, "
            "checked on every grid cut of the box, which the grid resolves")


def write_csv(path, rows: list[dict], feed_mm: float, margins: str) -> None:
    from pipeline import store

    cols = ["spindle_speed_rpm", "chip_width_mm", "removal_rate_cm3_min", "pocket_rpm", "checked_mm", "checked_rpm",
            "slop_promise_mm", "slop_promise_zone", "linear_promise_mm", "linear_promise_zone"]
    lines = [f"# recommended cuts at feed {feed_mm:g} mm/rev: robustly stable (zone 0) with the margins {margins}; "
             "first the best, then the best of each stable pocket of speed; checked_mm, checked_rpm: the grid cuts "
             "of the margin box, all robustly stable; *_promise: the widest cut SLOP alone or the linear "
             "lobes call stable at that speed, and its zone (0 robust, 1 unsafe, 2 unstable; -1 none)",
             ",".join(cols)]
    for r in rows:
        lines.append(",".join(f"{r[c]:g}" if isinstance(r[c], float) else str(r[c]) for c in cols))
    store.write_text(path, "\n".join(lines) + "\n")


def run(ctx) -> StageResult:
    from pipeline import sweep
    from pipeline.config import feed_label, grid_values, percent
    from pipeline.model import feed
    from pipeline.physics import robust as rb
    from pipeline.surface import of_run, seed_frequencies

    cfg = ctx.cfg
    td = cfg.timedomain
    chip_width = grid_values(td.chip_width)
    spindle_speed = grid_values(td.spindle_speed)
    prob = problem(ctx)
    surf = of_run(ctx, lobes=None, reads=("linearize",))
    slop_grid = surf.slop(feed(cfg), chip_width, float(cfg.slop.baseline_load), speeds=spindle_speed)
    seed_f = seed_frequencies(surf, feed(cfg), chip_width, spindle_speed)  # (W, S, n_seeds) Hz
    step = _step_verdicts(ctx, chip_width, spindle_speed, prob)
    q_static = static_states(prob, chip_width)
    attrs = {"revolutions": prob["revolutions"], "max_perturbation_m": prob["a_max"],
             "precision": prob["precision"], "rho": prob["rho"], "delta": prob["delta"],
             "refine_band": prob["refine_band"], "refine_band_sustained": prob["refine_band_sustained"],
             "refine_revolutions": prob["refine_revolutions"],
             "family": "the step entry (size |x_P0|) and the static equilibrium on a surface waved at each seed "
                       "frequency of the cut (the critical lobe's chatter frequency and each other chatter band's own "
                       "lobe's at the cut's load), amplitude up to max_perturbation_m",
             "seed_frequencies": int(seed_f.shape[2]),
             "sustained_chatter": "A_end >= rho A_first and A_end >= (1 - delta) A_prev"}

    def args_of(rows, cols):
        return (seed_f[rows, cols], {k: v[rows, cols] for k, v in step.items()} if step is not None else None,
                q_static[rows])

    r = sweep.run_stage(ctx, "robust", variables=VARIABLES, task=simulate_block, problem=prob,
                        chip_width=chip_width, spindle_speed=spindle_speed, chunk=int(td.chunk), attrs=attrs,
                        flags=FLAGS, warm=lambda: warm_kernel(prob, chip_width, spindle_speed),
                        args_of=args_of, preload=["pipeline.robust"], what="a robust-stability sweep")
    path = r["path"]
    numbers = {"cuts": r["n_total"], "done": r["n_done"], "complete": r["complete"],
               "reused_step_verdicts": step is not None, **{k: r[k] for k in ("computed", "steps", "workers")}}
    if not r["complete"]:
        return StageResult(f"{feed_label(ctx.feed)}: {r['n_done']} of {r['n_total']} cuts done{r['note']}", [path],
                           numbers)
    read = sweep.read(path, "zone", "local_stable")
    zone, local = read["zone"], read["local_stable"]
    shares = [float(np.mean(zone == z)) for z in range(3)]
    slop_stable = slop_grid.stable.values
    agree = float(np.mean(local == slop_stable))
    differ = local != slop_stable
    near = rb.next_to_boundary(slop_stable)
    unsafe_of_slop = float(np.mean(zone[slop_stable] == 1)) if slop_stable.any() else float("nan")
    headline = {"unsafe_share": shares[1], "robust_share": shares[0], "local_vs_slop_agreement": agree,
                "local_vs_slop_differences": int(differ.sum()),
                "differences_off_the_boundary": int((differ & ~near).sum()),
                "unsafe_share_of_slop_stable": unsafe_of_slop}
    sweep.finish_stage(path, headline)
    from pipeline import store  # every chunk checked: one gone since the sweep's check is DamagedStore, not -1

    ds = store.open_zarr(path, store.read_manifest(path), chunks=None).load()
    recs = recommendations(ctx, ds, slop_grid)
    csv = ctx.feed_dir() / "robust.csv"
    write_csv(csv, recs, ctx.feed, margins_text(cfg))
    from pipeline.plotting import draw_recorded
    from pipeline.plotting.robust import RobustInputs

    dpi = int(cfg.figures.dpi)
    key = (f"{ctx.key('robust')}-{cfg.robust.width_margin}-{cfg.robust.speed_margin}-"
           f"{cfg.cutting.workpiece_diameter}-dpi{dpi}")
    figs, _ = draw_recorded("robust", key, lambda: RobustInputs(ds, slop_grid, recs, ctx.feed),
                            ctx.feed_dir() / "figures", dpi)
    best = recs[0] if recs else None
    of_slop = (f"{percent(unsafe_of_slop)} of SLOP's stable cuts are unsafe" if slop_stable.any()
               else "SLOP calls no cut of the grid stable")
    # shares with the digits that show them (config.percent): a zone of a few cuts never reads 0.0%
    text = (f"{feed_label(ctx.feed)}: {r['n_total']} cuts: robustly stable {percent(shares[0])}, unsafe "
            f"{percent(shares[1])}, unstable {percent(shares[2])} ({of_slop}); local vs SLOP "
            f"agree {percent(agree, 2)} ({int(differ.sum())} differ, {int((differ & ~near).sum())} of them off SLOP's boundary); "
            f"{r['computed']} cuts computed ({r['steps']:.3g} steps)")
    w, s = float(cfg.robust.width_margin), float(cfg.robust.speed_margin)
    if best:
        text += (f"; best cut {best['chip_width_mm']:g} mm at {best['spindle_speed_rpm']:g} rpm, "
                 f"{best['removal_rate_cm3_min']:.3g} cm3/min, robustly stable with chip width +{as_percent(w)} and "
                 f"speed +-{as_percent(s)} (grid cuts {best['checked_mm']} mm x {best['checked_rpm']} rpm checked) (SLOP alone: "
                 f"{best['slop_promise_mm']:g} mm, zone {best['slop_promise_zone']}; linear lobes: "
                 f"{best['linear_promise_mm']:g} mm, zone {best['linear_promise_zone']})")
    else:
        text += f"; no cut is robustly stable with chip width +{as_percent(w)} and speed +-{as_percent(s)} on this grid"
    numbers.update(headline)
    numbers["recommended"] = recs
    numbers["margins"] = {"width_margin": w, "speed_margin": s, "checked": margins_text(cfg)}
    return StageResult(text + r["note"], [path, csv, *figs], numbers)


STAGE = Stage(
    # not in stage=all: it costs two to four sweeps (README "Robust stability"); the default run stays fast
    name="robust", run=run, store="robust", variables=table(VARIABLES), needs=("linearize",), integrates=True,
    in_all=False,
    outputs=lambda ctx: [ctx.feed_dir() / "robust.zarr", ctx.feed_dir() / "robust.csv"],
    params=("structure", "joint", "cutting.ks", "cutting.angle", "feed", "lobes.f_min", "lobes.f_max", "lobes.df",
            "timedomain.dt", "timedomain.groove_depth", "timedomain.spindle_speed", "timedomain.chip_width",
            "timedomain.r1", "timedomain.r0", "timedomain.kick", "robust.revolutions", "robust.max_perturbation",
            "robust.precision", "robust.rho", "robust.delta", "robust.refine_band", "robust.refine_band_sustained",
            "robust.refine_revolutions"),
    view_params=("robust.width_margin", "robust.speed_margin", "cutting.workpiece_diameter", "slop.baseline_load",
                 "figures.dpi"),
    # 3: the family seeds every chatter band's own lobe, not only the critical lobe (critical_seed_frequency
    # added; a format-2 map may call a cut robust that another mode's seed throws into chatter)
    format=3)
