"""Does seeding only the critical lobe's frequency miss chatter? On a grid of
cuts, for every locally stable cut: the seeded start at the family's largest
amplitude at each other lobe's chatter frequency at the cut's load (every
chatter band of the linearization, i.e. each mode, and every lobe number
passing the speed with b_lim below --cap mm), against the critical lobe's seed
and the step entry. Prints the counts per feed, and the cuts the family
called robustly stable that another seed throws into sustained chatter.

    python benchmarks/robust_seed_frequencies.py [--feeds 0.04 0.16] [--speed-step 60] [--width-step 0.25]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def candidates(surf, h, widths_mm, speeds, cap_m):
    """Per cut (W, S): a list of (frequency Hz, band, lobe, b_lim m) of every lobe at the cut's load
    (the nearest load of the cache grid, on its most critical branch), b_lim <= cap_m."""
    from pipeline.model import cut_loads
    from pipeline.physics.lobes import lobe_crossings
    from pipeline.physics.structure import receptance

    loads = cut_loads(surf.model, widths_mm, h)
    lin = surf.linearization(float(loads.max()) + surf.load_step)
    grid = lin["load"].values
    out = []
    for load in loads:
        i = int(np.argmin(np.abs(grid - load)))
        k = lin.stiffness.isel(load=i).transpose("branch", "joint").values
        rows = []
        for kb in k:
            if np.isnan(kb).any():
                continue
            G = surf.model.cutting.direction * receptance(surf.model.structure, kb[None], 2 * np.pi * surf.frequencies)[0]
            rows.append(lobe_crossings(G, surf.frequencies, surf.model.cutting.ks, speeds))
        crit = int(np.argmin([r[0].min(axis=(1, 2)).min() for r in rows]))  # the most critical branch
        b, f = rows[crit]
        per_speed = []
        for j in range(len(speeds)):
            bb, ll = np.nonzero(b[j] <= cap_m)
            per_speed.append([(float(f[j, x, y]), int(x), int(y), float(b[j, x, y])) for x, y in zip(bb, ll)])
        out.append(per_speed)
    return out


def measure(h_mm, speed_step, width_step, cap_mm, ladder, root, show, long_factor=0.0, extra=()):
    from pipeline.config import compose
    from pipeline.model import build, feed
    from pipeline.robust import _seeded, problem, simulate_block, static_states
    from pipeline.run import context as make_context
    from pipeline.surface import critical_lobe_frequency, of_run, seed_frequencies

    cfg = compose([f"store.root={root}", f"feed={h_mm}", "timedomain.spindle_speed.start=3000",
                   "timedomain.spindle_speed.stop=6000", f"timedomain.spindle_speed.step={speed_step}",
                   "timedomain.chip_width.start=0.5", "timedomain.chip_width.stop=5",
                   f"timedomain.chip_width.step={width_step}", *extra])
    ctx = make_context(cfg, build(cfg, integrator=True), echo=lambda *_: None)
    prob = problem(ctx)
    surf = of_run(ctx, lobes=None)
    h = feed(cfg)
    speeds = np.round(np.arange(3000, 6000 + 1e-9, speed_step), 6)
    widths = np.round(np.arange(0.5, 5 + 1e-9, width_step), 6)
    seed = critical_lobe_frequency(surf, h, widths, speeds)
    t0 = time.perf_counter()
    out = simulate_block(prob, widths, speeds, seed, None)  # the family of format 2: the critical lobe's seed alone
    t_block = time.perf_counter() - t0
    t0 = time.perf_counter()
    now = simulate_block(prob, widths, speeds, seed_frequencies(surf, h, widths, speeds), None)  # the stage's family
    t_now = time.perf_counter() - t0
    cand = candidates(surf, h, widths, speeds, cap_mm * 1e-3)
    qw = static_states(prob, widths)
    zone0 = out["zone"] == 0
    levels = np.array([1.0, *ladder])
    # every zone-0 cut: the critical lobe's seed at the smaller amplitudes of the ladder, every other lobe's
    # at a_max and at the ladder
    I, J, F, A, OTHER, HEAD = [], [], [], [], [], []
    for i, j in zip(*np.nonzero(zone0)):
        c = cand[i][j]
        head = {}  # each band's most critical lobe (the mode's own lobe at this speed)
        for f, band, lobe, b in c:
            if band not in head or b < head[band][1]:
                head[band] = (f, b)
        freqs = [(seed[i, j], False, True)] + [(f, True, head[band][0] == f) for f, band, lobe, _ in c
                                               if abs(f - seed[i, j]) >= 0.5]
        for f, other, is_head in freqs:
            for lev in levels:
                if not other and lev == 1.0:
                    continue  # the family's own seed: zone 0 says it returns
                I.append(i), J.append(j), F.append(f), A.append(lev), OTHER.append(other), HEAD.append(is_head)
    I, J, F, A, OTHER, HEAD = (np.array(x) for x in (I, J, F, A, OTHER, HEAD))
    t0 = time.perf_counter()
    chat, res = _seeded(prob, speeds[J], widths[I] * 1e-3, qw[I], F, A * prob["a_max"])
    t_runs = time.perf_counter() - t0
    W, S = zone0.shape

    def cuts(mask):
        m = np.zeros((W, S), bool)
        m[I[mask], J[mask]] = True
        return m

    crit_small = cuts(chat & ~OTHER)
    other_max = cuts(chat & OTHER & (A == 1.0))
    other_any = cuts(chat & OTHER)
    print(f"\nfeed {h_mm:g} mm/rev: {zone0.size} cuts ({W} widths {widths[0]:g}-{widths[-1]:g} mm x {S} speeds "
          f"{speeds[0]:g}-{speeds[-1]:g} rpm), {int(out['local_stable'].sum())} locally stable: zone 0 "
          f"{int(zone0.sum())}, zone 1 {int((out['zone'] == 1).sum())} (critical seed at a_max = "
          f"{1e6 * prob['a_max']:g} um chatters at {int(out['seeded_chatters'].sum())}, step at "
          f"{int((out['step_chatters'] & out['local_stable']).sum())}); {prob['revolutions']:g} revolutions")
    print(f"  runs on the zone-0 cuts: {I.size} ({int((~OTHER).sum())} critical-lobe seeds at "
          f"{list(ladder)} a_max, {int(OTHER.sum())} seeds of the other lobes with b_lim <= {cap_mm:g} mm at "
          f"{levels.tolist()} a_max), {t_runs:.1f} s, {int(res['n_steps'].sum()):.3g} steps (the family's block: "
          f"{t_block:.1f} s, {out['steps']:.3g} steps)")
    print(f"  zone-0 cuts thrown into sustained chatter by: another lobe's seed at a_max {int(other_max.sum())}; "
          f"another lobe's seed at any amplitude {int(other_any.sum())}; the critical lobe's seed at a smaller "
          f"amplitude {int(crit_small.sum())}; another lobe's seed but no critical-lobe amplitude "
          f"{int((other_any & ~crit_small).sum())}; any {int((other_any | crit_small).sum())}")
    modes_max = cuts(chat & OTHER & HEAD & (A == 1.0))
    print(f"  ... by each mode's own lobe at a_max {int(modes_max.sum())}")
    if long_factor:
        # ground truth: the same starts (and the critical lobe's at a_max) run long_factor times longer
        long_revs = prob["revolutions"] * long_factor
        lp = dict(prob, revolutions=long_revs, refine_revolutions=long_revs,
                  kw=dict(prob["kw"], groove_depth=long_revs * prob["kw"]["feed"]))
        ia, ja = np.nonzero(zone0)
        I2, J2 = np.r_[I, ia], np.r_[J, ja]
        F2, A2 = np.r_[F, seed[ia, ja]], np.r_[A, np.ones(ia.size)]
        t0 = time.perf_counter()
        chat2, res2 = _seeded(lp, speeds[J2], widths[I2] * 1e-3, qw[I2], F2, A2 * prob["a_max"])
        truth = np.zeros((W, S), bool)
        truth[I2[chat2], J2[chat2]] = True
        crit_max_long = np.zeros((W, S), bool)
        sel = chat2[I.size:]
        crit_max_long[ia[sel], ja[sel]] = True
        print(f"  ground truth, {long_factor:g}x the revolutions ({time.perf_counter() - t0:.1f} s, "
              f"{int(res2['n_steps'].sum()):.3g} steps): zone-0 cuts that some start of these ends in chatter "
              f"{int(truth.sum())} (the critical seed at a_max alone: {int(crit_max_long.sum())})")
        print(f"  the stage's family now (each chatter band's own lobe, {t_now:.1f} s, {now['steps']:.3g} steps, "
              f"{now['steps'] / out['steps']:.2f}x the critical lobe's alone): zone 0 {int((now['zone'] == 0).sum())}, "
              f"zone 1 {int((now['zone'] == 1).sum())}; of the cuts unsafe in the long runs still zone 0: "
              f"{int((truth & (now['zone'] == 0)).sum())}; zone 1 now that no start is unsafe in the long runs: "
              f"{int((zone0 & (now['zone'] == 1) & ~truth).sum())}")
        for name, got in (("other lobes at a_max", other_max), ("each mode's lobe at a_max", modes_max),
                          ("critical lobe, ladder", crit_small), ("other lobes, ladder", other_any),
                          ("all", other_any | crit_small)):
            print(f"    {name:>26}: finds {int(got.sum())}, of them unsafe in the long runs {int((got & truth).sum())}; "
                  f"misses {int((truth & ~got).sum())} of the {int(truth.sum())}")
    if show:
        for i, j in zip(*np.nonzero(other_any | crit_small)):
            m = (I == i) & (J == j) & chat
            what = ", ".join(f"{F[k]:.1f} Hz x{A[k]:g}" + ("" if OTHER[k] else " (critical)") for k in np.flatnonzero(m))
            print(f"    {widths[i]:g} mm {speeds[j]:g} rpm (critical {seed[i, j]:.1f} Hz): {what}")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--feeds", type=float, nargs="+", default=[0.04, 0.16])
    ap.add_argument("--speed-step", type=float, default=60.0)
    ap.add_argument("--width-step", type=float, default=0.25)
    ap.add_argument("--cap", type=float, default=100.0, help="largest b_lim (mm) of a lobe seeded")
    ap.add_argument("--ladder", type=float, nargs="*", default=[0.5, 0.25, 0.1, 0.03, 0.01],
                    help="the smaller amplitudes tried too, in a_max")
    ap.add_argument("--show", action="store_true", help="list the cuts")
    ap.add_argument("--long", type=float, default=4.0, help="ground truth: runs this many times longer (0: none)")
    ap.add_argument("--set", nargs="*", default=[], help="configuration overrides (key=value)")
    a = ap.parse_args()
    print(f"os.cpu_count() = {os.cpu_count()}")
    with tempfile.TemporaryDirectory() as tmp:
        for h in a.feeds:
            measure(h, a.speed_step, a.width_step, a.cap, a.ladder, Path(tmp) / "data", a.show, a.long, a.set)


if __name__ == "__main__":
    main()
