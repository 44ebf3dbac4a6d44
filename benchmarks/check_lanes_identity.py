"""Bit-identity of the lane engine with the scalar engine on the full paper grid.

    python benchmarks/check_lanes_identity.py [--case NAME ...]

Grid: spindle speeds 3000..6000 rpm step 30 x chip widths 0.5..5 mm step
0.05 mm (9191 cuts), Slide + HertzJoint of the paper, ks 3500 N/mm^2,
u = sin 30 deg, dt 5e-5 s, groove 2.4 mm. Cases: Hertz law at feeds 0.04 and
0.16 mm/rev from the step and the static start, and the Hertz law tabulated
at 41 points over +-20 um (CSV, ``TabulatedJoint.from_csv``) at 0.04 mm/rev.
Both engines run in this process; for every case and output the script
prints whether the arrays are bit-identical (``np.array_equal`` with
``equal_nan``), and otherwise how many cuts differ, the largest relative
difference and the number of flipped verdicts. The lane engine runs twice:
numba's JIT of its kernel, and the kernel compiled ahead of time
(``pipeline.compile``, what a sweep process loads; compiled first when this
machine has none for the law, about 6 s). Exit code 1 on any difference.
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import compile as compile_kernels  # noqa: E402
from pipeline.physics.joints import HertzJoint, TabulatedJoint  # noqa: E402
from pipeline.physics.kernel_laws import law_args  # noqa: E402
from pipeline.physics import cut  # noqa: E402
from pipeline.physics.structure import Slide  # noqa: E402

simulate_cuts = partial(cut.simulate_cuts, engine="scalar")  # the reference
simulate_cuts_lanes = partial(cut.simulate_cuts, engine="lanes")

SLIDE = Slide(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3)
HERTZ = HertzJoint(k=7.55e9, preload=140.0)
CASES = {  # name: (law, feed mm/rev, start)
    "hertz_0.04_step": ("hertz", 0.04, "step"),
    "hertz_0.16_step": ("hertz", 0.16, "step"),
    "hertz_0.04_static": ("hertz", 0.04, "static"),
    "hertz_0.16_static": ("hertz", 0.16, "static"),
    "table_0.04_step": ("table", 0.04, "step"),
}


def paper_grid():
    speeds = np.round(3000.0 + 30.0 * np.arange(101), 10)
    widths = np.round(0.5 + 0.05 * np.arange(91), 10) * 1e-3
    ss, bb = np.meshgrid(speeds, widths)
    return ss.ravel(), bb.ravel()


def hertz_table(directory: Path) -> TabulatedJoint:
    d = np.linspace(-20e-6, 20e-6, 41)
    path = directory / "hertz_table.csv"
    np.savetxt(path, np.c_[d * 1e6, HERTZ.force(d)], delimiter=",", header="deflection_um,force_N",
               comments="", fmt="%.10g")
    return TabulatedJoint.from_csv(path)


def compare(ref: dict, out: dict) -> list[str]:
    """One line per output; empty strings for identical outputs are not returned."""
    lines = []
    for k in ref:
        a, b = ref[k], out[k]
        if a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True):
            lines.append(f"  {k:<18} identical")
            continue
        if a.shape != b.shape or a.dtype != b.dtype:
            lines.append(f"  {k:<18} DIFFERENT shape/dtype {a.shape} {a.dtype} vs {b.shape} {b.dtype}")
            continue
        if a.dtype.kind == "f":
            same = (a == b) | (np.isnan(a) & np.isnan(b))
            with np.errstate(divide="ignore", invalid="ignore"):
                rel = np.abs(a - b) / np.maximum(np.abs(a), np.abs(b))
            rel = np.nanmax(np.where(same, 0.0, rel))
            lines.append(f"  {k:<18} DIFFERENT in {np.sum(~same)} cuts, max rel diff {rel:.3g}")
        else:
            lines.append(f"  {k:<18} DIFFERENT in {np.sum(a != b)} cuts")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", action="append", choices=sorted(CASES), help="run only these cases")
    args = ap.parse_args(argv)
    speeds, widths = paper_grid()
    failed = False
    with tempfile.TemporaryDirectory() as tmp:
        laws = {"hertz": HERTZ, "table": hertz_table(Path(tmp))}
        for name in args.case or list(CASES):
            law, feed, start = CASES[name]
            kw = dict(ks=3500e6, direction=math.sin(math.radians(30.0)), feed=feed * 1e-3,
                      speeds_rpm=speeds, chip_widths=widths, dt=5e-5, groove_depth=2.4e-3, start=start)
            t0 = time.perf_counter()
            ref = simulate_cuts(SLIDE, laws[law], **kw)
            t1 = time.perf_counter()
            out = simulate_cuts_lanes(SLIDE, laws[law], **kw)
            t2 = time.perf_counter()
            if compile_kernels.lane_kernels(law_args(laws[law])[0], False) is None:
                prob = {k: v for k, v in kw.items() if k not in ("speeds_rpm", "chip_widths")}
                compile_kernels.build_lanes(dict(prob, structure=SLIDE, law=laws[law]), [0.5], [6000.0])
            t3 = time.perf_counter()
            ahead = simulate_cuts_lanes(SLIDE, laws[law], kernels=compile_kernels.lane_kernels, **kw)
            t4 = time.perf_counter()
            for engine, res, secs in (("lanes", out, t2 - t1), ("lanes, compiled ahead of time", ahead, t4 - t3)):
                lines = compare(ref, res)
                ok = all(line.endswith("identical") for line in lines)
                failed |= not ok
                flips = int(np.sum(ref["stable"] != res["stable"]))
                print(f"{name}: {speeds.size} cuts, {int(ref['n_steps'].sum()):,} steps, scalar {t1 - t0:.1f} s, "
                      f"{engine} {secs:.1f} s (incl. compile or cache load on first use): "
                      f"{'BIT-IDENTICAL' if ok else 'DIFFERENT'}, {flips} verdict flips, "
                      f"{int(ref['stable'].sum())} stable")
                print("\n".join(lines), flush=True)
    print("all cases bit-identical" if not failed else "DIFFERENCES FOUND")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
