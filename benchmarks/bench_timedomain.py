"""Speed of the time-domain sweep on the paper's grid, printed as tables.

    python benchmarks/bench_timedomain.py [--repeat 2] [--rounds 3] [--no-scaling] [--no-jitcdde]

1. Whole ``python -m pipeline stage=timedomain`` processes (interpreter start,
   Hydra, cluster start-up with cluster.n_workers local workers, the sweep, zarr
   writes, exit) on the paper grid: 3000-6000 rpm step 30 x 0.5-5 mm step 0.05
   (9191 cuts), feed 0.04 mm/rev, groove 2.4 mm (60 revolutions), dt 5e-5 s,
   each into a fresh temporary store root, numba cache and the sweep's kernel
   compiled ahead of time (``pipeline.compile``) warm; then one rerun on
   a finished store (everything done: nothing computed, no cluster).
2. Scaling: the same process on 1 and 2 workers, in rounds that alternate
   them (``--rounds``), beside the bare sweep on 1 and 2 threads (its whole
   process and its sweep alone) and two halves of the grid side by side as
   two processes against one alone (whether the machine was quiet), best and
   median of each; then 2x and 4x the cuts on 2 workers, and 4x on 1.
3. ONE cut of the same equations in a general DDE solver, jitcdde (installed
   for the benchmark only: ``pip install jitcdde``; skipped with a note when it
   cannot be imported or compiled), at comparable accuracy, against the
   pipeline's compiled kernel on the same cut in this process (one core).
   The paper: 4.9e5 s (ode5) to 2.4e6 s (ode14x) for its grid in MATLAB/Simulink.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.physics.joints import HertzJoint  # noqa: E402
from pipeline.physics.cut import simulate_cuts  # noqa: E402
from pipeline.physics.structure import Slide  # noqa: E402

SLIDE = Slide(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3)
HERTZ = HertzJoint(k=7.55e9, preload=140.0)
KS, U, FEED, DEPTH, DT = 3500e6, math.sin(math.radians(30.0)), 0.04e-3, 2.4e-3, 5e-5
SPEEDS = np.round(3000.0 + 30.0 * np.arange(101), 10)
WIDTHS = np.round(0.5 + 0.05 * np.arange(91), 10)


def grid_steps() -> int:
    """Integration steps of the paper grid (simulate_cuts: rint(revolutions * T / dt) per cut)."""
    per_speed = np.rint(DEPTH / FEED * 60.0 / SPEEDS / DT).astype(np.int64)
    return int(per_speed.sum()) * WIDTHS.size


def whole_process(root: Path, *overrides: str) -> tuple[float, str]:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipeline", "stage=timedomain", f"store.root={root}", *overrides],
                          cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"stage=timedomain failed:\n{proc.stdout}\n{proc.stderr}")
    line = next(l for l in proc.stdout.splitlines() if l.startswith("[timedomain]"))
    return wall, line


#: the second, independent sweep: the same grid in a bare process (numpy, the compiled engine, a thread
#: pool; no Hydra, dask, zarr or store), results saved with numpy; ``engine`` lanes or scalar; ``speeds``
#: a slice of the grid's speeds (every other one: half the grid). It loads the kernel with one short cut,
#: then prints the seconds of the sweep alone (no start-up)
BARE = """
import sys, time, numpy as np
from concurrent.futures import ThreadPoolExecutor
sys.path.insert(0, {repo!r})
from pipeline.physics.joints import HertzJoint
from pipeline.physics.cut import simulate_cuts
from pipeline.physics.structure import Slide
slide = Slide(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3)
law = HertzJoint(k=7.55e9, preload=140.0)
speeds = np.round(3000.0 + 30.0 * np.arange(101), 10)[{speeds}]
widths = np.round(0.5 + 0.05 * np.arange(91), 10) * 1e-3
def block(n, w=widths):
    return simulate_cuts(slide, law, ks={ks!r}, direction={u!r}, feed={feed!r}, speeds_rpm=np.full(w.size, n),
                         chip_widths=w, dt={dt!r}, groove_depth={depth!r}, engine={engine!r})
block(speeds.max(), widths[:1])
t0 = time.perf_counter()
with ThreadPoolExecutor({workers}) as pool:
    out = list(pool.map(block, speeds))
print(time.perf_counter() - t0)
np.save({path!r}, np.array([o["stable"] for o in out]))
"""


def _bare_command(path: Path, engine: str, workers: int, speeds: str) -> list[str]:
    code = BARE.format(repo=str(REPO), ks=KS, u=U, feed=FEED, dt=DT, depth=DEPTH, engine=engine, workers=workers,
                       path=str(path), speeds=speeds)
    return [sys.executable, "-c", code]


def bare_process(path: Path, engine: str, workers: int = 2, *, sweep_only: bool = False):
    """Wall seconds of the bare sweep's whole process ((wall, sweep seconds) with ``sweep_only``)."""
    t0 = time.perf_counter()
    proc = subprocess.run(_bare_command(path, engine, workers, ":"), capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"the bare sweep failed:\n{proc.stderr}")
    wall = time.perf_counter() - t0
    return (wall, float(proc.stdout.split()[-1])) if sweep_only else wall


def halves(tmp: Path) -> tuple[float, float, float]:
    """The machine's two cores without any start-up: half the grid (every other speed) in one
    thread alone, then both halves side by side as two processes. (sweep s alone, the two side
    by side)."""
    alone = subprocess.run(_bare_command(tmp / "h.npy", "lanes", 1, "0::2"), capture_output=True, text=True)
    procs = [subprocess.Popen(_bare_command(tmp / f"h{k}.npy", "lanes", 1, f"{k}::2"), stdout=subprocess.PIPE,
                              text=True) for k in (0, 1)]
    both = [float(p.communicate()[0].split()[-1]) for p in procs]
    if alone.returncode != 0 or any(p.returncode for p in procs):
        raise SystemExit(f"the bare half sweeps failed:\n{alone.stderr}")
    return float(alone.stdout.split()[-1]), both[0], both[1]


def sweep_table(repeat: int) -> None:
    import xarray as xr

    cores = os.cpu_count() or 1
    steps = grid_steps()
    cuts = SPEEDS.size * WIDTHS.size
    # warm the numba caches and the sweep's kernel compiled ahead of time (compiled once if cold; a first
    # run of the stage would do it too)
    for engine in ("lanes", "scalar"):
        simulate_cuts(SLIDE, HERTZ, ks=KS, direction=U, feed=FEED, speeds_rpm=[6000.0], chip_widths=[1e-3],
                      dt=DT, groove_depth=DEPTH, engine=engine)
    from pipeline import compile as compile_kernels
    from pipeline.physics.kernel_laws import law_args

    if compile_kernels.lane_kernels(law_args(HERTZ)[0], False) is None:
        compile_kernels.build_lanes(dict(structure=SLIDE, law=HERTZ, ks=KS, direction=U, feed=FEED, dt=DT,
                                         groove_depth=DEPTH, start="step"), [0.5], [6000.0])
    print(f"time-domain sweep, whole processes, paper grid ({SPEEDS.size} speeds x {WIDTHS.size} chip widths), "
          f"feed 0.04 mm/rev, 60 revolutions, dt {DT:g} s, compiled kernels warm, os.cpu_count() = {cores}")
    head = (f"{'run':<52} {'cuts':>6} {'steps':>13} {'wall s':>7} {'Msteps/s/core':>14} {'x bare':>7} "
            f"{'cores':>5}")
    print(head)
    print("-" * len(head))
    with tempfile.TemporaryDirectory() as tmp:
        walls, bares = [], []
        for i in range(repeat):
            bare = bare_process(Path(tmp) / f"bare{i}.npy", "lanes")
            bares.append(bare)
            root = Path(tmp) / f"run{i}"
            wall, line = whole_process(root)
            computed = int(re.search(r"(\d+) cuts computed", line).group(1))
            assert computed == cuts, line
            walls.append(wall)
            for name, w in ((f"python -m pipeline stage=timedomain #{i + 1}", wall),
                            (f"bare sweep (numpy + lanes + threads) #{i + 1}", bare)):
                print(f"{name:<52} {cuts:>6} {steps:>13,} {w:>7.2f} {steps / w / cores / 1e6:>14.2f} "
                      f"{w / bare:>7.2f} {cores:>5}")
        stored = xr.open_zarr(Path(tmp) / "run0" / "feed-0.04" / "timedomain.zarr").stable.values
        same = np.array_equal(stored, np.load(Path(tmp) / "bare0.npy").T)
        scalar = bare_process(Path(tmp) / "scalar.npy", "scalar")
        print(f"{'bare sweep, the scalar engine (before issue 10)':<52} {cuts:>6} {steps:>13,} {scalar:>7.2f} "
              f"{steps / scalar / cores / 1e6:>14.2f} {scalar / min(bares):>7.2f} {cores:>5}")
        wall, line = whole_process(Path(tmp) / "run0")
        assert "0 cuts computed" in line, line
        print(f"{'rerun, all cuts done':<52} {0:>6} {0:>13} {wall:>7.2f} {'-':>14} {'-':>7} {cores:>5}")
    print(f"best pipeline run {min(walls):.2f} s = {min(walls) / min(bares):.2f}x the bare sweep measured in the "
          f"same run ({min(bares):.2f} s); the pipeline's and the bare sweep's verdicts identical: {same}; "
          f"{min(walls) * cores / cuts * 1e3:.2f} core-ms per cut (the paper: 4.9e5 - 2.4e6 s in MATLAB/Simulink)\n")


def _sweep_run(root: Path, *overrides: str) -> tuple[float, float, int, float]:
    """(wall s, sweep s, cuts, steps) of one whole stage=timedomain process into a fresh root."""
    wall, line = whole_process(root, *overrides)
    cuts = int(re.search(r"(\d+) cuts computed", line).group(1))
    steps = float(re.search(r"\(([0-9.e+]+) steps\)", line).group(1))
    log = json.loads(next(root.rglob("feed-0.04/stages.json")).read_text())
    return wall, float(log["timedomain"]["numbers"]["sweep_s"]), cuts, steps


def scaling_table(rounds: int) -> None:
    """Whole processes on 1 and 2 workers (``rounds`` rounds, the two alternating, with the bare
    sweep on 1 and 2 threads in the same rounds: the machine is shared and noisy, so each is
    given as best and median), and at 2x and 4x the cuts (finer grids)."""
    cores = os.cpu_count() or 1
    print(f"scaling, whole `python -m pipeline stage=timedomain` processes, os.cpu_count() = {cores}; "
          f"{rounds} rounds of 1 and 2 workers alternating (best / median)")
    head = f"{'run':<48} {'cuts':>7} {'steps':>10} {'wall s':>13} {'sweep s':>13} {'sweep ms/cut':>13}"
    print(head)
    print("-" * len(head))
    fmt = lambda xs: f"{min(xs):.2f} / {float(np.median(xs)):.2f}"  # noqa: E731
    runs = {1: [], 2: []}
    bare = {1: [], 2: []}  # (whole process, sweep alone)
    halved = []  # (half the grid alone, the two halves side by side)
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(rounds):
            for n in (1, 2):
                runs[n].append(_sweep_run(Path(tmp) / f"w{n}-{k}", f"cluster.n_workers={n}"))
                bare[n].append(bare_process(Path(tmp) / f"b{n}-{k}.npy", "lanes", workers=n, sweep_only=True))
            halved.append(halves(Path(tmp)))
        for n in (1, 2):
            walls, sweeps = [r[0] for r in runs[n]], [r[1] for r in runs[n]]
            cuts, steps = runs[n][0][2], runs[n][0][3]
            print(f"{f'paper grid, {n} worker' + ('s' if n > 1 else ''):<48} {cuts:>7} {steps:>10.3g} {fmt(walls):>13} "
                  f"{fmt(sweeps):>13} {min(sweeps) / cuts * 1e3:>13.3f}")
        finer = {}
        x4 = ["timedomain.chip_width.step=0.025", "timedomain.spindle_speed.step=15"]
        for key, name, over in (((2, 2), "2x cuts (chip width step 0.025 mm), 2 workers",
                                 ["timedomain.chip_width.step=0.025"]),
                                ((4, 2), "4x cuts (and speed step 15 rpm), 2 workers", x4),
                                ((4, 1), "4x cuts, 1 worker", [*x4, "cluster.n_workers=1"])):
            wall, sweep_s, cuts, steps = _sweep_run(Path(tmp) / f"x{key[0]}-{key[1]}", *over)
            finer[key] = (sweep_s, cuts)
            print(f"{name:<48} {cuts:>7} {steps:>10.3g} {wall:>13.2f} {sweep_s:>13.2f} {sweep_s / cuts * 1e3:>13.3f}")
        for n in (1, 2):
            print(f"{f'bare sweep (numpy + lanes), {n} thread' + ('s' if n > 1 else ''):<48} {9191:>7} {'':>10} "
                  f"{fmt([b[0] for b in bare[n]]):>13} {fmt([b[1] for b in bare[n]]):>13}")
    best = {n: min(r[1] for r in runs[n]) for n in (1, 2)}
    med = {n: float(np.median([r[1] for r in runs[n]])) for n in (1, 2)}
    per_round = [a[1] / b[1] for a, b in zip(runs[1], runs[2])]
    print(f"2 workers vs 1 on the sweep: {best[1] / best[2]:.2f}x best against best, {med[1] / med[2]:.2f}x median "
          f"against median, per round {', '.join(f'{x:.2f}x' for x in per_round)}; whole process "
          f"{min(r[0] for r in runs[1]) / min(r[0] for r in runs[2]):.2f}x (best); at 4x the cuts (the sweep's fixed "
          f"start shared by 4x the work) {finer[4, 1][0] / finer[4, 2][0]:.2f}x on the sweep")
    for i, what in ((0, "whole process"), (1, "sweep alone, after the kernel is loaded")):
        one, two = [b[i] for b in bare[1]], [b[i] for b in bare[2]]
        print(f"2 threads vs 1 on the bare sweep, {what}: {min(one) / min(two):.2f}x best, "
              f"{float(np.median(one)) / float(np.median(two)):.2f}x median")
    print("half the grid alone / the two halves side by side, as two processes (s): "
          + ", ".join(f"{a:.2f} / {b:.2f} {c:.2f}" for a, b, c in halved)
          + " (equal: the two cores scale; more: the machine is busy)")
    paper = (best[2], runs[2][0][2])
    print("sweep seconds per cut at 1x / 2x / 4x (2 workers): "
          + " / ".join(f"{s / c * 1e3:.3f} ms" for s, c in (paper, finer[2, 2], finer[4, 2])) + "\n")


# ---------------------------------------------------------------------------
# one cut in jitcdde
# ---------------------------------------------------------------------------
def jitcdde_model(n_rpm: float, b: float):
    """The cut's equations for jitcdde. Simplified where a DDE solver cannot follow:
    the chip is h0 + x_P(t-T) - x_P(t) (the surface of the previous revolution
    only, no multi-revolution surface memory r(t) = max(-x_P, r(t-T) - h0), which
    is a difference equation); max(h, 0) is a tanh-smoothed ramp of width 1 nm;
    the Hertz law drops its contact-loss branch (valid while |d| < x0). On a cut
    that keeps contact, as the one benchmarked (checked), both models coincide."""
    from jitcdde import jitcdde, t, y
    from jitcxde_common.symbolic import conditional

    T = 60.0 / n_rpm
    k, x0 = HERTZ.k, HERTZ.x0
    l1, l2, l3 = SLIDE.l1, SLIDE.l2, SLIDE.l3
    q1, q2, v1, v2 = y(0), y(1), y(2), y(3)
    xp = q1 + l3 * q2
    h = FEED + (y(0, t - T) + l3 * y(1, t - T)) - xp  # past x_P = 0: the step entry on a smooth surface
    force = U * KS * b * conditional(h, 0, 0, h, width=1e-9)
    d1, d2 = q1 - l1 * q2, q1 + l2 * q2
    f1 = k * ((x0 + d1) ** 1.5 - (x0 - d1) ** 1.5) + SLIDE.b1 * (v1 - l1 * v2)
    f2 = k * ((x0 + d2) ** 1.5 - (x0 - d2) ** 1.5) + SLIDE.b2 * (v1 + l2 * v2)
    rhs = [v1, v2, (force - f1 - f2) / SLIDE.mass, (l3 * force + l1 * f1 - l2 * f2) / SLIDE.inertia]
    return jitcdde(rhs, max_delay=T, verbose=False), T


def jitcdde_run(dde, T: float, rtol: float, sample: bool):
    """Integrate one cut; x_P on the dt grid (sample) or the end state only. Returns (x_P, seconds)."""
    import warnings

    n = int(round(DEPTH / FEED * T / DT))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "the spline already contains points", sampling below its step
        dde.constant_past([0.0, 0.0, 0.0, 0.0], time=0.0)
        dde.set_integration_parameters(atol=1e-16, rtol=rtol, max_step=T / 4, first_step=1e-7)
        dde.adjust_diff()
        t0 = time.perf_counter()
        if sample:
            l3 = SLIDE.l3
            x = np.empty(n + 1)
            x[0] = 0.0
            for i in range(1, n + 1):
                s = dde.integrate(i * DT)
                x[i] = s[0] + l3 * s[1]
        else:
            s = dde.integrate(n * DT)
            x = np.array([s[0] + SLIDE.l3 * s[1]])
    return x, time.perf_counter() - t0


def metrics(x: np.ndarray, T: float) -> np.ndarray:
    """max |x_P| and A_first (half peak-to-peak over the first revolution) on the dt grid."""
    d = int(round(T / DT))
    return np.array([np.abs(x).max(), 0.5 * np.ptp(x[:d + 1])])


def jitcdde_table(n_rpm: float = 3000.0, b_mm: float = 0.5) -> None:
    b = b_mm * 1e-3
    kw = dict(ks=KS, direction=U, feed=FEED, groove_depth=DEPTH, speeds_rpm=[n_rpm], chip_widths=[b], dt=DT)
    ours = simulate_cuts(SLIDE, HERTZ, **kw)
    print(f"one cut, n = {n_rpm:g} rpm, b = {b_mm:g} mm, dt grid {DT:g} s, 60 revolutions "
          f"({'stable' if ours['stable'][0] else 'unstable'}, "
          f"{'loses' if ours['lost_contact'][0] else 'keeps'} contact)")
    try:
        import jitcdde  # noqa: F401
    except ImportError as exc:
        print(f"jitcdde: not importable ({exc}); `pip install jitcdde` to add this row. Skipped.")
        return
    if ours["lost_contact"][0]:
        print("jitcdde: the chosen cut loses contact, which the DDE model cannot follow. Skipped.")
        return
    try:
        t0 = time.perf_counter()
        dde, T = jitcdde_model(n_rpm, b)
        dde.compile_C(simplify=False, verbose=False)
        compile_s = time.perf_counter() - t0
    except Exception as exc:  # noqa: BLE001 - any compiler problem: report and skip
        print(f"jitcdde: model or C compilation failed ({type(exc).__name__}: {exc}). Skipped.")
        return
    walls = []
    for _ in range(20):
        t0 = time.perf_counter()
        simulate_cuts(SLIDE, HERTZ, **kw)
        walls.append(time.perf_counter() - t0)
    ours_s = min(walls)
    # accuracy: errors on the dt grid against jitcdde at a tight tolerance (same equations on this cut)
    ref = metrics(jitcdde_run(dde, T, 1e-11, sample=True)[0], T)
    ours_m = np.array([ours["max_deflection"][0], ours["a_first"][0]])
    ours_err = float(np.max(np.abs(ours_m - ref) / ref))
    print(f"jitcdde (Bogacki-Shampine 3(2), adaptive, Hermite history; C compiled in {compile_s:.1f} s, "
          f"not counted); error = max relative error of max|x_P| and A_first against jitcdde at rtol 1e-11")
    head = f"{'solver':<36} {'error':>9} {'s per cut':>10} {'ratio':>8}"
    print(head)
    print("-" * len(head))
    print(f"{'pipeline RK4 + cubic history (numba)':<36} {ours_err:>9.1e} {ours_s:>10.4f} {1.0:>8.1f}")
    chosen = None
    for rtol in (1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10):
        x, wall = jitcdde_run(dde, T, rtol, sample=True)
        err = float(np.max(np.abs(metrics(x, T) - ref) / ref))
        print(f"{'jitcdde rtol ' + format(rtol, 'g') + ', sampled every dt':<36} {err:>9.1e} {wall:>10.4f} "
              f"{wall / ours_s:>8.1f}")
        if chosen is None and err <= ours_err:
            chosen = (rtol, wall)
    if chosen is None:
        print("no jitcdde tolerance tried reaches the pipeline's accuracy")
        return
    rtol, wall = chosen
    _, bare = jitcdde_run(dde, T, rtol, sample=False)
    print(f"{'jitcdde rtol ' + format(rtol, 'g') + ', end state only':<36} {'':>9} {bare:>10.4f} "
          f"{bare / ours_s:>8.1f}")
    print(f"at comparable accuracy (loosest rtol with error <= the pipeline's: {rtol:g}) one jitcdde cut "
          f"takes {wall / ours_s:.0f}x the pipeline's time ({bare / ours_s:.0f}x without sampling the output).")
    print("jitcdde model simplified: chip h0 + x_P(t-T) - x_P(t) (no multi-revolution surface memory), "
          "max(h, 0) smoothed by tanh over 1 nm, Hertz law without its contact-loss branch; "
          "identical to the pipeline's equations on this cut, which keeps contact.")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2, help="fresh-store whole-process runs")
    ap.add_argument("--no-jitcdde", action="store_true", help="skip the jitcdde comparison")
    ap.add_argument("--no-scaling", action="store_true", help="skip the 1-vs-2-worker and 2x/4x-cuts table")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the 1- and 2-worker runs, alternating")
    args = ap.parse_args(argv)
    sweep_table(args.repeat)
    if not args.no_scaling:
        scaling_table(args.rounds)
    if not args.no_jitcdde:
        with tempfile.TemporaryDirectory() as tmp:  # jitcdde writes its compiled module here
            cwd = os.getcwd()
            os.chdir(tmp)
            try:
                jitcdde_table()
            finally:
                os.chdir(cwd)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
