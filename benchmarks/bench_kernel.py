"""Throughput of the compiled time-domain kernel (pipeline.physics.simulate).

    python benchmarks/bench_kernel.py [--cuts 200] [--repeat 3]

Runs a sample of cuts spread over the paper's time-domain grid (3000-6000 rpm
step 30 x 0.5-5 mm step 0.05 mm, feed 0.04 mm/rev, groove 2.4 mm, dt 5e-5 s)
in ONE process (one core: the kernel is serial, parallelism comes from dask
worker processes), after a warm-up call that loads or compiles the kernel, and
prints a table of cuts, integration steps, wall time and steps per second.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.physics.joints import HertzJoint, LinearJoint, TabulatedJoint  # noqa: E402
from pipeline.physics.simulate import simulate_cuts  # noqa: E402
from pipeline.physics.structure import Slide  # noqa: E402

SLIDE = Slide(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3)
HERTZ = HertzJoint(k=7.55e9, preload=140.0)
CUT = dict(ks=3500e6, direction=0.5, feed=0.04e-3, groove_depth=2.4e-3)


def paper_sample(n_cuts: int, seed: int = 0):
    speeds = np.arange(3000.0, 6000.0 + 1e-9, 30.0)  # 101
    widths = np.arange(0.5e-3, 5.0e-3 + 1e-12, 0.05e-3)  # 91
    ss, bb = np.meshgrid(speeds, widths, indexing="ij")
    pick = np.random.default_rng(seed).choice(ss.size, size=min(n_cuts, ss.size), replace=False)
    return ss.ravel()[pick], bb.ravel()[pick], ss.size


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cuts", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--dt", type=float, default=5e-5)
    args = ap.parse_args(argv)

    speeds, widths, grid_size = paper_sample(args.cuts)
    d = np.linspace(-40e-6, 40e-6, 41)
    cases = [
        ("hertz", HERTZ, "step"),
        ("hertz", HERTZ, "static"),
        ("linear", LinearJoint(3.0 * HERTZ.k * np.sqrt(HERTZ.x0)), "step"),
        ("tabulated (Hertz, 41 pts)", TabulatedJoint(d, HERTZ.force(d)), "step"),
    ]
    t0 = time.perf_counter()
    for _, law, start in cases:  # warm-up: load the cached kernel (or compile it)
        simulate_cuts(SLIDE, law, dt=args.dt, speeds_rpm=speeds[:2], chip_widths=widths[:2], start=start, **CUT)
    warm = time.perf_counter() - t0

    print(f"time-domain kernel: {speeds.size} cuts sampled from the {grid_size}-cut paper grid, "
          f"dt = {args.dt:g} s, feed 0.04 mm/rev, groove 2.4 mm; one process; "
          f"os.cpu_count() = {os.cpu_count()}; warm-up (cache load / compile) {warm:.2f} s")
    head = f"{'law':<26} {'start':<7} {'cuts':>5} {'steps':>11} {'wall s':>8} {'Msteps/s/core':>14} {'ms/cut':>7}"
    print(head)
    print("-" * len(head))
    hertz_rate = None
    for name, law, start in cases:
        walls = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            out = simulate_cuts(SLIDE, law, dt=args.dt, speeds_rpm=speeds, chip_widths=widths, start=start, **CUT)
            walls.append(time.perf_counter() - t)
        steps = int(out["n_steps"].sum())
        wall = min(walls)
        rate = steps / wall
        if name == "hertz" and start == "step":
            hertz_rate = rate
        print(f"{name:<26} {start:<7} {speeds.size:>5} {steps:>11,} {wall:>8.3f} {rate / 1e6:>14.2f} "
              f"{1e3 * wall / speeds.size:>7.2f}")
    full_steps = grid_size * steps / speeds.size
    print(f"\nfull paper grid ({grid_size} cuts, ~{full_steps:.3g} steps, Hertz): "
          f"~{full_steps / hertz_rate:.0f} core-seconds "
          f"(~{full_steps / hertz_rate / (os.cpu_count() or 1):.0f} s on {os.cpu_count()} cores)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
