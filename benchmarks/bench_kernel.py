"""Throughput of the time-domain engines: the lane engine (pipeline.physics.lanes)
against the scalar engine (pipeline.physics.simulate), measured in one run.

    python benchmarks/bench_kernel.py [--speed-step 150] [--feed 0.04] [--repeat 3]

Workload: a slice of the paper's time-domain grid, every chip width (0.5-5 mm
step 0.05 mm) at every ``--speed-step`` rpm of 3000-6000 rpm (default 150:
21 speeds, 1911 cuts), feed 0.04 mm/rev, groove 2.4 mm, dt 5e-5 s, Slide of
the paper. Rows: joint law (Hertz; the Hertz law tabulated at 41 points over
+-20 um, wider by feed / 0.04 above 0.04 mm/rev; linear with the Hertz stiffness at zero load; on request, with
``--laws``, ``table_wide``, a table of 0.5 m intervals) x start (step,
static). One process, one thread: M steps/s per core. A step is one RK4
step of one cut (padding lanes are not counted). Both engines are warmed up
(compiled or loaded from the cache) before timing; the scalar engine runs
once per row, the lane engine ``--repeat`` times (best time), or with
``--scalar-repeat`` both ``--repeat`` times, alternating (best time of each:
a ratio less exposed to a slow minute of this shared machine); the wall time
includes everything ``simulate_cuts*`` does (static equilibria of the static
start, verdicts, spectra, FFTs). The last column says whether the two engines
gave bit-identical outputs. Under the table, for the tabulated laws, the
forms the lane engine's block steps took (``lanes.TALLY``: fast steps
without table reads, missed fast tries, window steps and how many of them
``window.window_step`` did as vector code, lane steps redone by
bisection). Then the Hertz / step row at twice the groove
depth, which splits its time into the step loop and what each cut costs
once (setup, spectrum, verdict). A last line shows what ``early_stop=True``
saves on the Hertz / step row (same cuts; only the verdicts are compared).
Before it, the Hertz / step row with the kernel compiled ahead of time
(``pipeline.compile``, what a sweep process loads), timed alternately with
numba's JIT of the same kernel; it is compiled first if missing (about 6 s).
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.physics import joints  # noqa: E402
from pipeline.physics.joints import HertzJoint  # noqa: E402
from pipeline.physics.lanes import BLOCK, LANES, TALLY  # noqa: E402
from pipeline.physics import cut  # noqa: E402
from pipeline.physics.structure import Slide  # noqa: E402

simulate_cuts = partial(cut.simulate_cuts, engine="scalar")  # the reference
simulate_cuts_lanes = partial(cut.simulate_cuts, engine="lanes")

#: the workload's parameters (also bench_ab.py's, with its sides' own classes)
SLIDE_ARGS = dict(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3)
HERTZ_ARGS = dict(k=7.55e9, preload=140.0)
SLIDE = Slide(**SLIDE_ARGS)
HERTZ = HertzJoint(**HERTZ_ARGS)


def make_laws(joints, feed_mm: float = 0.04) -> dict:
    """The rows' joint laws, from the module ``joints`` (pipeline.physics.joints
    or another version's): Hertz, Hertz tabulated every 1 um over +-20 um (41
    points; at feeds above 0.04 mm/rev over +-20 um x feed / 0.04, so that the
    static start's equilibria lie within the table, which the static solver
    requires: at 0.16 mm/rev guideway 2 deflects by 36 um), linear with the
    Hertz stiffness at zero load; and ``table_wide``, not a default row: a
    table of 5 points over +-1 m (the linear law plus a small cubic term)
    whose intervals the workload's deflections leave only where they cross
    its break at 0 (7.1 % of the lane engine's block steps from the step
    start, 2.7 % from the static start; the others are fast steps), near the
    lane engine's bound for a tabulated law."""
    hertz = joints.HertzJoint(**HERTZ_ARGS)
    wider = max(1.0, feed_mm / 0.04)  # the same 1 um intervals
    d = np.linspace(-20e-6 * wider, 20e-6 * wider, int(round(40 * wider)) + 1)
    k = 3.0 * hertz.k * math.sqrt(hertz.x0)
    wide = np.linspace(-1.0, 1.0, 5)
    return {"hertz": hertz, "table": joints.TabulatedJoint(d, hertz.force(d)), "linear": joints.LinearJoint(k),
            "table_wide": joints.TabulatedJoint(wide, k * wide + 1e3 * wide**3)}


#: the starts of the workload's rows (cut.simulate_cuts's ``start``)
STARTS = ("step", "static")


def cut_args(feed_mm: float) -> dict:
    """The cut's parameters at ``feed_mm`` mm/rev (SI)."""
    return dict(ks=3500e6, direction=math.sin(math.radians(30.0)), feed=feed_mm * 1e-3, dt=5e-5,
                groove_depth=2.4e-3)


def simd_width() -> str:
    """Widest SIMD instruction set of this machine, from /proc/cpuinfo."""
    try:
        flags = next(line.split(":", 1)[1].split() for line in open("/proc/cpuinfo") if line.startswith("flags"))
    except (OSError, StopIteration):
        return "unknown"
    if "avx512f" in flags:
        return "AVX-512 (8 doubles)"
    if "avx2" in flags:
        return "AVX2 (4 doubles)"
    if "sse2" in flags:
        return "SSE2 (2 doubles)"
    return "none"


def grid_slice(speed_step: float):
    speeds = np.round(np.arange(3000.0, 6000.0 + 1e-9, speed_step), 10)
    widths = np.round(0.5 + 0.05 * np.arange(91), 10) * 1e-3
    ss, bb = np.meshgrid(speeds, widths)
    return ss.ravel(), bb.ravel()


def identical(a: dict, b: dict) -> bool:
    return all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


def timed(fn, repeat):
    best, out = math.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed-step", type=float, default=150.0, help="rpm between the sampled speeds")
    ap.add_argument("--feed", type=float, default=0.04, help="mm/rev")
    ap.add_argument("--repeat", type=int, default=3, help="runs of the lane engine (best time)")
    ap.add_argument("--laws", default="hertz,table,linear",
                    help="rows, comma-separated: hertz, table, linear, table_wide (a table of 0.5 m intervals: nearly only fast steps)")
    ap.add_argument("--starts", default=",".join(STARTS))
    ap.add_argument("--no-early", action="store_true", help="skip the early_stop row")
    ap.add_argument("--scalar-repeat", action="store_true",
                    help="time the scalar engine --repeat times too, alternating with the lane engine (best of each)")
    args = ap.parse_args(argv)

    speeds, widths = grid_slice(args.speed_step)
    laws = make_laws(joints, args.feed)
    cut = cut_args(args.feed)
    for key, given, known in (("--laws", args.laws, laws), ("--starts", args.starts, STARTS)):
        unknown = [v for v in given.split(",") if v not in known]
        if unknown:
            ap.error(f"{key}={given!r}: unknown {', '.join(map(repr, unknown))} (known: {', '.join(known)})")
    rows = [(law, start) for law in args.laws.split(",") for start in args.starts.split(",")]
    full = None

    t0 = time.perf_counter()
    for law, start in rows:  # warm-up: compile or load both engines for every law / start
        for engine in (simulate_cuts, simulate_cuts_lanes):
            engine(SLIDE, laws[law], speeds_rpm=speeds[:3], chip_widths=widths[:3], start=start, **cut)
    warm = time.perf_counter() - t0

    print(f"os.cpu_count() = {os.cpu_count()}, SIMD: {simd_width()}, lanes per group: {LANES}; "
          f"one process, one thread; warm-up {warm:.1f} s")
    print(f"workload: {speeds.size} cuts of the paper grid ({np.unique(speeds).size} speeds x 91 widths), "
          f"feed {args.feed:g} mm/rev, dt 5e-5 s")
    head = (f"{'law':<10} {'start':<7} {'steps':>12} {'lanes s':>8} {'lanes M/s':>10} {'scalar s':>9} "
            f"{'scalar M/s':>11} {'lanes/scalar':>13} {'identical':>10}")
    print(head)
    print("-" * len(head))
    tallies = []
    for law, start in rows:
        kw = dict(cut, speeds_rpm=speeds, chip_widths=widths, start=start)
        t_lanes = t_scalar = math.inf
        tally = np.zeros(len(TALLY), dtype=np.int64)  # summed over the lane engine's args.repeat runs
        for _ in range(args.repeat if args.scalar_repeat else 1):  # the two engines alternately
            t, out = timed(lambda: simulate_cuts_lanes(SLIDE, laws[law], tally=tally, **kw),
                           1 if args.scalar_repeat else args.repeat)
            t_lanes = min(t_lanes, t)
            t, ref = timed(lambda: simulate_cuts(SLIDE, laws[law], **kw), 1)
            t_scalar = min(t_scalar, t)
        steps = int(ref["n_steps"].sum())
        print(f"{law:<10} {start:<7} {steps:>12,} {t_lanes:>8.3f} {steps / t_lanes / 1e6:>10.1f} "
              f"{t_scalar:>9.3f} {steps / t_scalar / 1e6:>11.1f} {t_scalar / t_lanes:>13.2f} "
              f"{'yes' if identical(ref, out) else 'NO':>10}", flush=True)
        if law == "hertz" and start == "step":
            full = (t_lanes, out)
        if tally.any():
            tallies.append((law, start, tally // args.repeat))

    for law, start, tally in tallies:  # the forms of the tabulated law's steps (lanes.TALLY)
        n = dict(zip(TALLY, tally.tolist()))
        blocks = n["fast"] + n["window"]
        print(f"{law}, {start}: of {blocks:,} block steps ({BLOCK} lanes) {n['fast'] / blocks:.1%} fast (no table "
              f"reads), {n['window'] / blocks:.1%} with the window's reads ({n['missed'] / blocks:.1%} after a "
              f"missed fast try; {n['vector'] / max(n['window'], 1):.0%} of these as vector code, the rest by "
              f"the lane loops); {n['redone'] / (BLOCK * blocks):.2%} of the lane steps redone by bisection")

    if full is not None:
        # where the time of a cut goes: the step loop against what a cut costs once (setup, the
        # spectrum's FFT and peak in numpy, the verdict), from the same cuts at twice the groove
        # depth (twice the steps, the same fixed part); the two depths timed alternately, best of each
        _, out = full
        kw1 = dict(cut, speeds_rpm=speeds, chip_widths=widths, start="step")
        kw2 = dict(kw1, groove_depth=2 * cut["groove_depth"])
        t_full = t_double = math.inf
        for _ in range(args.repeat):
            t_full = min(t_full, timed(lambda: simulate_cuts_lanes(SLIDE, HERTZ, **kw1), 1)[0])
            t, out2 = timed(lambda: simulate_cuts_lanes(SLIDE, HERTZ, **kw2), 1)
            t_double = min(t_double, t)
        s1, s2 = int(out["n_steps"].sum()), int(out2["n_steps"].sum())
        loop = (t_double - t_full) / (s2 - s1)  # s per step of the loop
        fixed = t_full - loop * s1
        head = (f"\nhertz, step, the lane engine at {cut['groove_depth'] * 2e3:g} mm groove ({s2:,} steps): "
                f"{t_double:.3f} s against {t_full:.3f} s at {cut['groove_depth'] * 1e3:g} mm")
        if loop <= 0.0 or fixed < 0.0:  # a slow minute in one of the two: no split to report
            print(f"{head}; the machine's noise hides the split into the step loop and the cost per cut "
                  f"(rerun with a larger --repeat)")
        else:
            print(f"{head}; so the step loop runs at {1e-6 / loop:.1f} M steps/s and each cut costs "
                  f"{fixed / speeds.size * 1e6:.1f} us once ({fixed / t_full:.1%} of the "
                  f"{cut['groove_depth'] * 1e3:g} mm row)")

    if full is not None:
        # what a sweep process runs: the same kernel compiled ahead of time (pipeline.compile), loaded
        # without numba; timed alternately with numba's JIT of it, in this process
        t_full, out = full
        from pipeline import compile as compile_kernels
        from pipeline.physics.kernel_laws import HERTZ as HERTZ_CODE

        prob = dict(cut, structure=SLIDE, law=HERTZ, start="step", early_stop=False)
        if compile_kernels.lane_kernels(HERTZ_CODE, False) is None:
            t0 = time.perf_counter()
            compile_kernels.build_lanes(prob, widths * 1e3, speeds)
            print(f"\n(compiled the Hertz lane kernel ahead of time in {time.perf_counter() - t0:.1f} s)")
        kw = dict(cut, speeds_rpm=speeds, chip_widths=widths, start="step")
        ahead = partial(simulate_cuts_lanes, kernels=compile_kernels.lane_kernels)
        t_jit, t_aot = math.inf, math.inf
        for _ in range(args.repeat):
            t_aot = min(t_aot, timed(lambda: ahead(SLIDE, HERTZ, **kw), 1)[0])
            t_jit = min(t_jit, timed(lambda: simulate_cuts_lanes(SLIDE, HERTZ, **kw), 1)[0])
        out_aot = ahead(SLIDE, HERTZ, **kw)
        steps = int(out["n_steps"].sum())
        print(f"\nhertz, step, the kernel compiled ahead of time (what a sweep process loads, without numba): "
              f"{t_aot:.3f} s = {steps / t_aot / 1e6:.1f} M steps/s, numba's JIT of it alternately "
              f"{t_jit:.3f} s = {steps / t_jit / 1e6:.1f} M steps/s ({t_jit / t_aot:.2f}x); outputs "
              f"{'identical' if identical(out, out_aot) else 'DIFFERENT'}")

    if full is not None and not args.no_early:
        t_full, out = full
        kw = dict(cut, speeds_rpm=speeds, chip_widths=widths, start="step")
        simulate_cuts_lanes(SLIDE, HERTZ, early_stop=True, **dict(kw, speeds_rpm=speeds[:3], chip_widths=widths[:3]))
        t_early, early = timed(lambda: simulate_cuts_lanes(SLIDE, HERTZ, early_stop=True, **kw), args.repeat)
        steps_full, steps_early = int(out["n_steps"].sum()), int(early["n_steps"].sum())
        n_early = int(np.sum(early["n_steps"] < out["n_steps"]))
        same = np.array_equal(early["stable"], out["stable"])
        print(f"\nearly_stop (hertz, step): {n_early} of {speeds.size} cuts ended early, "
              f"{steps_early:,} of {steps_full:,} steps integrated ({1 - steps_early / steps_full:.1%} fewer), "
              f"{t_early:.3f} s vs {t_full:.3f} s: saving {1 - t_early / t_full:.1%} of the wall time; "
              f"verdicts {'identical' if same else 'DIFFERENT'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
