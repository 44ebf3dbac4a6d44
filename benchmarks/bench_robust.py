"""Cost and checks of the robust-stability stage on the paper grid, printed as tables.

    python benchmarks/bench_robust.py [--feeds 0.04 0.16] [--checks] [--root DIR]

1. Cost: whole ``python -m pipeline`` processes into a fresh store root per
   feed: the time-domain sweep, then ``stage=robust`` reusing its step-start
   verdicts, then ``stage=robust`` alone in a second fresh root (nothing to
   reuse). Wall times, integration steps and their ratio to the sweep of the
   same grid in the same run (the issue's budget: at most 3x).
2. ``--checks``: on the stores of part 1 (and more runs into the same roots):
   (a) local_stable against the SLOP map on the same grid, every difference
   adjacent to SLOP's boundary; (b) every cut whose step start chatters while
   locally stable is in zone 1; (c) dt / 2 and twice the revolutions: zones
   changed, all adjacent to a zone boundary; (d) the critical perturbation
   near the boundary against sqrt(b_crit - b) (subcritical Hopf), and the
   orbit above a supercritical boundary against sqrt(b - b_crit); (e) the
   linear joint law's unsafe zone against the Hertz law's; and the table of
   the four feeds of Fig. 17 (zone shares, recommended cut, promises).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def pipeline(root: Path, *overrides: str) -> tuple[float, dict]:
    """Run one whole process; (wall s, the stage's numbers from stages.json)."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipeline", f"store.root={root}", *overrides], cwd=REPO,
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(f"python -m pipeline {' '.join(overrides)} failed:\n{proc.stderr[-3000:]}")
    return wall, proc.stdout


def stage_numbers(root: Path, feed: float, stage: str) -> dict:
    """The last run of ``stage`` at ``feed`` in the root experiment (its stages.json)."""
    from pipeline.config import feed_label

    return json.loads((root / feed_label(feed) / "stages.json").read_text())[stage]


def robust_store(root: Path, feed: float, *overrides: str):
    """The robust dataset of the experiment of ``overrides`` (computed if needed)."""
    import yaml

    import pipeline

    params = {}
    for o in overrides:
        key, value = o.split("=", 1)
        params["joint.law" if key == "joint" else key] = yaml.safe_load(value)
    return pipeline.load("robust", root=root, feed=feed, **params).load()


def cost_table(feeds, roots) -> None:
    cores = os.cpu_count() or 1
    print(f"robust stability, whole processes, paper grid (9191 cuts), os.cpu_count() = {cores}")
    head = (f"{'feed mm/rev':>11} {'sweep s':>8} {'sweep steps':>12} {'robust s':>9} {'steps':>10} {'x sweep':>8} "
            f"{'alone s':>8} {'steps':>10} {'x sweep':>8}")
    print(head)
    print("-" * len(head))
    for feed in feeds:
        root, alone = roots[feed], roots[feed].parent / "alone"
        w_sweep, _ = pipeline(root, "stage=timedomain", f"feed={feed}")
        w_rob, _ = pipeline(root, "stage=robust", f"feed={feed}")
        w_alone, _ = pipeline(alone, "stage=robust", f"feed={feed}")
        s_sweep = stage_numbers(root, feed, "timedomain")["numbers"]["steps"]
        s_rob = stage_numbers(root, feed, "robust")["numbers"]["steps"]
        s_alone = stage_numbers(alone, feed, "robust")["numbers"]["steps"]
        print(f"{feed:>11g} {w_sweep:>8.2f} {s_sweep:>12.3g} {w_rob:>9.2f} {s_rob:>10.3g} {s_rob / s_sweep:>8.2f} "
              f"{w_alone:>8.2f} {s_alone:>10.3g} {s_alone / s_sweep:>8.2f}")
    print("robust: reusing the sweep's step-start verdicts; alone: a fresh root, the step start simulated too. "
          "x sweep: integration steps against the sweep of the same grid (budget 3x)")


def near(zone) -> np.ndarray:
    """Cuts with a neighbour (of the 8) in another zone."""
    zone = np.asarray(zone)
    pad = np.pad(zone, 1, mode="edge")
    n, m = zone.shape
    out = np.zeros(zone.shape, dtype=bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            out |= pad[1 + di:1 + di + n, 1 + dj:1 + dj + m] != zone
    return out


def check_a_b(feeds, roots) -> None:
    print("\n(a) local_stable vs SLOP on the same grid; (b) step chatters while locally stable -> zone 1")
    for feed in feeds:
        h = stage_numbers(roots[feed], feed, "robust")["numbers"]
        ds = robust_store(roots[feed], feed)
        bad_b = int((ds.step_chatters.values & ds.local_stable.values & (ds.zone.values != 1)).sum())
        print(f"  feed {feed:g}: agree {h['local_vs_slop_agreement']:.4%} ({h['local_vs_slop_differences']} cuts "
              f"differ, {h['differences_off_the_boundary']} of them off SLOP's boundary); (b) "
              f"{int((ds.step_chatters.values & ds.local_stable.values).sum())} cuts chatter from the step while "
              f"locally stable, {bad_b} of them not in zone 1")


def check_c(feeds, roots) -> None:
    print("\n(c) dt / 2 and twice the revolutions (the undecided cuts' reruns too)")
    from pipeline.config import compose

    for feed in feeds:
        cfg = compose([f"feed={feed}"])
        revs = float(cfg.timedomain.groove_depth) / feed
        over = [f"timedomain.dt={float(cfg.timedomain.dt) / 2:g}", f"robust.revolutions={2 * revs:g}",
                f"robust.refine_revolutions={2 * max(revs, float(cfg.robust.refine_revolutions)):g}"]
        t0 = time.perf_counter()
        pipeline(roots[feed], "stage=robust", f"feed={feed}", *over)
        wall = time.perf_counter() - t0
        a = robust_store(roots[feed], feed).zone.values
        b = robust_store(roots[feed], feed, *over).zone.values
        d = a != b
        print(f"  feed {feed:g} ({' '.join(over)}, {wall:.0f} s): zone changed on {int(d.sum())} cuts "
              f"({d.mean():.2%}), {int((d & ~near(a)).sum())} of them not adjacent to a zone boundary; shares "
              f"{[round(float(np.mean(a == z)), 4) for z in range(3)]} -> "
              f"{[round(float(np.mean(b == z)), 4) for z in range(3)]}")


#: the criterion of check (d): near the boundary the linear decay tends to zero, so the verdict must
#: resolve slow rates: 400 revolutions, "not decaying by 0.1 % per 5 revolutions", a* to 2 %
HOPF = ["robust.revolutions=400", "robust.delta=0.001", "robust.precision=0.02"]


def check_d(root: Path, feed: float, speeds, deltas_mm) -> None:
    """a*(b) of the seeded waviness below the boundary (subcritical Hopf) or the
    stable orbit above it (supercritical), against the distance to the boundary:
    SLOP's b_crit, and the simulation's own (the zero of its growth rate)."""
    from pipeline.config import compose
    from pipeline.model import build, feed as feed_of
    from pipeline.physics import robust as rb
    from pipeline.physics.cut import simulate_cuts
    from pipeline.robust import problem, simulate_block
    from pipeline.run import context
    from pipeline.surface import critical_lobe_frequency, of_run

    cfg = compose([f"feed={feed}", f"store.root={root}", *HOPF])
    ctx = context(cfg, build(cfg, integrator=True), echo=lambda *a: None)
    prob = problem(ctx)
    surf = of_run(ctx, lobes=None)
    h = feed_of(cfg)
    fine = np.round(np.arange(0.5, 5.0, 0.0005), 6)
    deltas = np.asarray(deltas_mm, dtype=float)
    print(f"\n(d) feed {feed:g}: a* of the seeded waviness near the boundary ({' '.join(HOPF)})")

    def long_runs(n, widths, revs):
        kw = dict(prob["kw"], start="static", groove_depth=revs * prob["kw"]["feed"])
        return simulate_cuts(prob["structure"], prob["law"], speeds_rpm=np.full(widths.size, float(n)),
                             chip_widths=widths * 1e-3, **kw)

    for n in speeds:
        b_slop = float(surf.slop(h, fine, 0.0, speeds=[n]).b_crit.values[0])
        near_b = b_slop + np.linspace(-0.03, 0.03, 7)
        r = long_runs(n, near_b, 200)
        b_sim = rb.crossing(near_b, rb.growth_per_revolution(r["a_prev"], r["amplitude"]))
        below = b_sim - deltas
        out = simulate_block(prob, below, [n], critical_lobe_frequency(surf, h, below, [n]), None)
        a = out["critical_waviness"][:, 0]
        ok = (out["zone"][:, 0] == 1) & np.isfinite(a) & (a > prob["a_max"] * 1.01e-3)
        print(f"  {n:g} rpm: b_crit SLOP {b_slop:.4f} mm, simulation {b_sim:.4f} mm; a* (um) at b_sim - "
              + ", ".join(f"{d:g} mm: {x * 1e6:.3g}" for d, x in zip(deltas, a)))
        if ok.sum() >= 3:
            p, se = rb.power_law(deltas[ok], a[ok])
            p2, se2 = rb.power_law((b_slop - below)[ok], a[ok])
            print(f"    subcritical: a* ~ (b_crit - b)^p, p = {p:.3f} +- {se:.3f} (simulation's b_crit), "
                  f"{p2:.3f} +- {se2:.3f} (SLOP's), over {int(ok.sum())} cuts")
            continue
        above = b_sim + deltas
        res = long_runs(n, above, 2000)
        amp = res["amplitude"]
        settled = np.abs(rb.growth_per_revolution(res["a_prev"], amp)) < 1e-4
        print(f"    no unsafe zone below but {int(ok.sum())} cut(s) next to the boundary; the orbit reached from the "
              "small kick (um) at b_sim + "
              + ", ".join(f"{d:g} mm: {x * 1e6:.3g}{'' if s else ' (not settled)'}"
                          for d, x, s in zip(deltas, amp, settled)))
        use = settled & ~res["stable"] & np.isfinite(amp)
        if use.sum() >= 3:  # A^2 linear in b: sqrt(b - b0) with its origin b0 free
            k, c = np.polyfit(above[use], amp[use] ** 2, 1)
            b0 = -c / k
            print(f"    A^2 is linear in b ({np.corrcoef(above[use], amp[use] ** 2)[0, 1]:.4f}) with its zero at "
                  f"b0 = {b0:.4f} mm = b_sim {b0 - b_sim:+.4f} mm" + (
                      ": the orbit does not vanish at the boundary; it goes on below it to a fold near b0 "
                      "(a weakly subcritical Hopf point, an unsafe band of that width)" if b0 < b_sim - 0.005 else
                      ": supercritical, the orbit grows like sqrt(b - b_crit)"))
            p, se = rb.power_law(deltas[use], amp[use])
            p2, se2 = rb.power_law((above - b_slop)[use & (above > b_slop)], amp[use & (above > b_slop)])
            print(f"    A ~ (b - b_crit)^p, p = {p:.3f} +- {se:.3f} (simulation's b_crit), "
                  f"{p2:.3f} +- {se2:.3f} (SLOP's), over {int(use.sum())} cuts")


def check_e(feeds, roots) -> None:
    print("\n(e) the linear joint law (its unsafe zone: the tool leaving the cut alone) against the Hertz law")
    for feed in feeds:
        pipeline(roots[feed], "stage=robust", f"feed={feed}", "joint=linear")
        hz = robust_store(roots[feed], feed)
        li = robust_store(roots[feed], feed, "joint=linear")
        for name, ds in (("hertz", hz), ("linear", li)):
            z = ds.zone.values
            unsafe = z == 1
            cols = np.flatnonzero(unsafe.any(axis=0))
            span = (f"{ds.spindle_speed.values[cols[0]]:g}-{ds.spindle_speed.values[cols[-1]]:g} rpm"
                    if cols.size else "none")
            med = np.nanmedian(ds.critical_perturbation.values[unsafe]) * 1e6 if unsafe.any() else float("nan")
            print(f"  feed {feed:g} {name:>6}: robust {np.mean(z == 0):.1%}, unsafe {np.mean(unsafe):.1%} "
                  f"({np.mean(unsafe[z < 2]):.1%} of the locally stable cuts; speeds {span}), unstable "
                  f"{np.mean(z == 2):.1%}; median a* {med:.3g} um; step start chatters on "
                  f"{int((ds.step_chatters.values & unsafe).sum())} unsafe cuts")
        both = (hz.zone.values == 1) & (li.zone.values == 1)
        print(f"  feed {feed:g}: unsafe in both laws {int(both.sum())} cuts, Hertz only "
              f"{int(((hz.zone.values == 1) & ~both).sum())}, linear only {int(((li.zone.values == 1) & ~both).sum())}")


def feeds_table(root: Path, feeds) -> None:
    print("\nthe four feeds of Fig. 17 (one experiment, the defaults)")
    print("| feed mm/rev | robustly stable | unsafe | unstable | unsafe share of SLOP's stable cuts | best cut "
          "(zone 0 with margins) | removal rate cm3/min | SLOP alone at that speed | linear lobes at that speed |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    zn = {0: "robust", 1: "unsafe", 2: "unstable", -1: "-"}
    for feed in feeds:
        pipeline(root, "stage=robust", f"feed={feed}")
        n = stage_numbers(root, feed, "robust")["numbers"]
        best = n["recommended"][0] if n["recommended"] else None
        cut = (f"{best['chip_width_mm']:g} mm at {best['spindle_speed_rpm']:g} rpm" if best else "none")
        rate = f"{best['removal_rate_cm3_min']:.0f}" if best else "-"
        slop = f"{best['slop_promise_mm']:g} mm ({zn[best['slop_promise_zone']]})" if best else "-"
        lin = f"{best['linear_promise_mm']:g} mm ({zn[best['linear_promise_zone']]})" if best else "-"
        print(f"| {feed:g} | {n['robust_share']:.1%} | {n['unsafe_share']:.1%} | "
              f"{1 - n['robust_share'] - n['unsafe_share']:.1%} | {n['unsafe_share_of_slop_stable']:.1%} | {cut} | "
              f"{rate} | {slop} | {lin} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--feeds", type=float, nargs="+", default=[0.04, 0.16])
    ap.add_argument("--checks", action="store_true", help="also the checks (a)-(e) and the four-feed table")
    ap.add_argument("--root", type=Path, default=None, help="keep the stores here (default: a temporary folder)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-robust-") as tmp:
        base = args.root or Path(tmp)
        roots = {feed: base / f"feed-{feed:g}" / "data" for feed in args.feeds}
        cost_table(args.feeds, roots)
        if args.checks:
            check_a_b(args.feeds, roots)
            check_c(args.feeds, roots)
            if 0.04 in roots:
                check_d(roots[0.04], 0.04, [4800.0, 4890.0, 4980.0, 4260.0],
                        [0.3, 0.2, 0.14, 0.1, 0.07, 0.05, 0.035, 0.025, 0.018, 0.012])
            check_e(args.feeds, roots)
            feeds_table(base / "fig17" / "data", [0.02, 0.04, 0.08, 0.16])
        print(json.dumps({"cores": os.cpu_count()}))


if __name__ == "__main__":
    main()
