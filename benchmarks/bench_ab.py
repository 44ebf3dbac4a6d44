"""Two versions of the lane engine in one process, timed alternately: the
ratio of a change, measured so that a slow minute of this shared machine
slows both sides alike.

    python benchmarks/bench_ab.py a3365ed            # that commit against the working tree
    python benchmarks/bench_ab.py a3365ed HEAD --law hertz --start static --rounds 20

Each side's ``pipeline`` package (``git archive`` of a revision, the
working tree for ``.``, or a folder holding a changed copy of the tree) is copied into a temporary folder under its own
package name (the physics imports itself relatively), so both are imported
side by side, each with its own numba cache. The workload is
``bench_kernel.py``'s row (1911 cuts of the paper grid, feed 0.04 mm/rev,
dt 5e-5 s; ``--law`` hertz, table, linear or table_wide, ``--start`` step
or static).
After a first call of each (a cold compile, about 10-15 s: each side's numba
cache is in the temporary folder; and a check that both give equal outputs,
``np.array_equal`` with NaN equal to NaN, as the tests compare), ``--rounds``
rounds time one run of each, the order alternating. A run is a whole
``simulate_cuts`` call (setup, kernel, spectra, verdicts). Printed: each
side's best and median time and M steps/s, and the median over the rounds
of A's time / B's time (> 1: B is faster), with the machine's core count.
Exit status 0, 1 if the outputs differ, 2 if a side names no package.
"""
from __future__ import annotations

import argparse
import importlib
import io
import os
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_kernel  # noqa: E402  (the workload's parameters)


class BadSide(Exception):
    """A side that names no pipeline package."""


def export(rev: str, dest: Path) -> None:
    """The ``pipeline`` package of ``rev`` as the folder ``dest``: ``.`` the working tree, a
    folder that holds a ``pipeline`` package (a changed copy of the tree), else a git revision."""
    if rev == "." or Path(rev).is_dir():
        src = ROOT if rev == "." else Path(rev)
        if not (src / "pipeline" / "__init__.py").is_file():
            raise BadSide(f"{rev!r}: a folder without a pipeline package (pipeline/__init__.py); "
                          "give the folder that holds it, a git revision, or .")
        shutil.copytree(src / "pipeline", dest, ignore=shutil.ignore_patterns("__pycache__"))
        return
    verify = subprocess.run(["git", "rev-parse", "--verify", "--quiet", "--end-of-options", f"{rev}^{{tree}}"],
                            cwd=ROOT, capture_output=True, text=True)
    if verify.returncode != 0:
        raise BadSide(f"{rev!r}: not a git revision of {ROOT} (nor a folder, nor .)")
    tree = verify.stdout.strip()  # a hash: nothing git could read as an option
    try:
        blob = subprocess.run(["git", "archive", "--format=tar", tree, "pipeline"], cwd=ROOT, check=True,
                              capture_output=True).stdout
    except subprocess.CalledProcessError as e:
        raise BadSide(f"{rev!r}: git archive failed: {e.stderr.decode().strip()}") from None
    with tempfile.TemporaryDirectory() as tmp:
        with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
            # our own repository's archive; the "data" filter where this Python has it (3.11.4 and later)
            tar.extractall(tmp, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
        shutil.move(os.path.join(tmp, "pipeline"), dest)


def workload(name: str, law_name: str, start: str):
    """A call of side ``name``'s lane engine on bench_kernel's row (its
    parameters, this side's classes)."""
    cut = importlib.import_module(f"{name}.physics.cut")
    joints = importlib.import_module(f"{name}.physics.joints")
    structure = importlib.import_module(f"{name}.physics.structure")
    slide = structure.Slide(**bench_kernel.SLIDE_ARGS)
    law = bench_kernel.make_laws(joints)[law_name]
    speeds, widths = bench_kernel.grid_slice(150.0)
    kw = dict(bench_kernel.cut_args(0.04), speeds_rpm=speeds, chip_widths=widths, start=start)
    return lambda: cut.simulate_cuts(slide, law, engine="lanes", **kw)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="revision A (git), . for the working tree, or a folder with a pipeline package")
    ap.add_argument("b", nargs="?", default=".", help="revision B, likewise (default: the working tree)")
    ap.add_argument("--law", choices=tuple(bench_kernel.make_laws(bench_kernel.joints)), default="table")
    ap.add_argument("--start", choices=bench_kernel.STARTS, default="step")
    ap.add_argument("--rounds", type=int, default=12, help="timed runs of each side (at least 1)")
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error(f"--rounds={args.rounds}: must be at least 1")

    with tempfile.TemporaryDirectory(prefix="bench_ab_") as tmp:
        names = {"A": "pipeline_a", "B": "pipeline_b"}
        for side, rev in (("A", args.a), ("B", args.b)):
            try:
                export(rev, Path(tmp) / names[side])
            except BadSide as e:
                print(f"bench_ab.py: {side} = {e}", file=sys.stderr)
                return 2
        sys.path.insert(0, tmp)
        runs, outs = {}, {}
        for side, name in names.items():
            runs[side] = workload(name, args.law, args.start)
            t = time.perf_counter()
            outs[side] = runs[side]()
            print(f"{side} = {getattr(args, side.lower())}: first call (a cold compile: each side's numba cache "
                  f"is in the temporary folder) "
                  f"{time.perf_counter() - t:.1f} s", flush=True)
        same = all(np.array_equal(outs["A"][k], outs["B"][k], equal_nan=True) for k in outs["A"])
        steps = int(outs["A"]["n_steps"].sum())
        times = {"A": [], "B": []}
        for r in range(args.rounds):
            for side in (("A", "B") if r % 2 == 0 else ("B", "A")):
                t = time.perf_counter()
                runs[side]()
                times[side].append(time.perf_counter() - t)
    print(f"os.cpu_count() = {os.cpu_count()}; {args.law} law, {args.start} start, {steps:,} steps, "
          f"{args.rounds} rounds, outputs {'identical' if same else 'DIFFERENT'}")
    for side in ("A", "B"):
        ts = times[side]
        print(f"{side}: best {min(ts):.3f} s ({steps / min(ts) / 1e6:.1f} M steps/s), "
              f"median {statistics.median(ts):.3f} s")
    ratios = [a / b for a, b in zip(times["A"], times["B"])]
    spread = ""
    if len(ratios) >= 4:  # the quartiles of the rounds' ratios: how far apart this machine's rounds were
        q1, _, q3 = statistics.quantiles(ratios, n=4)
        spread = f", quartiles {q1:.3f} - {q3:.3f}"
    print(f"A / B time, median over the rounds: {statistics.median(ratios):.3f}{spread} (B faster if > 1)")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
