"""Studies on the paper's grid (91 chip widths x 251 speeds, 4641 frequencies), printed as tables.

    python benchmarks/bench_study.py            # timings
    python benchmarks/bench_study.py --checks   # and the checks (a)-(e) of docs/studies.md on the paper grid

Timings: the cost of one point (CPU seconds of one core: linearizations at the 91 cut loads and the
baseline, their lobe diagrams, the map, the best cut), and whole `python -m pipeline stage=study ...`
processes from an empty store root (start-up, checks, cluster, points, statistics, figures, report):
the 200-sample Monte Carlo (study=uncertainty) and the 5-parameter Sobol analysis (study=sobol,
N = 256: 1792 configurations). Targets: 0.25 s per point, 30 s and 180 s on 2 cores.

Checks: (a) a one-point grid study equals the main pipeline's SLOP map cell for cell; (b) zero spread
gives probabilities of exactly 0 or 1, the deterministic map; (c) a key SLOP does not depend on
(timedomain.dt) gets Sobol indices within +-0.03 of 0; (d) the 95 % interval narrows like 1/sqrt(N);
(e) a time-domain spot check of 10 cuts with 0.2 < P < 0.8, 40 fresh configurations each (static start).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def load_average() -> str:
    try:
        return " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "?"


def per_point(n: int = 24) -> dict:
    """CPU seconds of one core per point, over preloads 50-400 N (after one warm-up point)."""
    from omegaconf import OmegaConf

    from pipeline.config import compose, grid_values
    from pipeline.study import evaluate

    cfg = compose([])
    chip, speeds = grid_values(cfg.grid.chip_width), grid_values(cfg.grid.spindle_speed)
    evaluate(cfg, chip, speeds)  # kernels loaded
    cpu, wall = [], []
    for preload in np.linspace(50, 400, n):
        OmegaConf.update(cfg, "joint.preload", float(preload), merge=False)
        t0, c0 = time.perf_counter(), time.process_time()
        evaluate(cfg, chip, speeds)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - t0)
    return {"median_cpu": float(np.median(cpu)), "max_cpu": float(np.max(cpu)), "median_wall": float(np.median(wall))}


def whole(study: str, root: Path, *extra) -> tuple[float, str]:
    cmd = [sys.executable, "-m", "pipeline", "stage=study", f"study={study}", f"store.root={root}", *extra]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(proc.stdout + proc.stderr)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("[     study]")), "")
    return wall, line


def timings(tmp: Path) -> dict:
    out = {"cores": os.cpu_count(), "load_before": load_average()}
    pp = per_point()
    out.update(pp)
    # the compiled kernels are cached once by the per-point run above
    out["mc_wall"], out["mc_line"] = whole("uncertainty", tmp / "mc")
    out["sobol_wall"], out["sobol_line"] = whole("sobol", tmp / "sobol")
    out["load_after"] = load_average()
    print(f"\nStudies on the paper grid (91 x 251 cuts, 4641 frequencies), {out['cores']} cores "
          f"(load average before {out['load_before']}, after {out['load_after']})\n")
    print("| what | measured | target |")
    print("| --- | --- | --- |")
    print(f"| one point, CPU of one core (median / max of 24 preloads 50-400 N) | {pp['median_cpu']:.3f} s / "
          f"{pp['max_cpu']:.3f} s | 0.25 s |")
    print(f"| 200-sample Monte Carlo, whole process (`stage=study study=uncertainty`) | {out['mc_wall']:.1f} s | 30 s |")
    print(f"| Sobol analysis of 5 parameters, N = 256 (1792 configurations), whole process "
          f"(`stage=study study=sobol`) | {out['sobol_wall']:.1f} s | 180 s |")
    print()
    print(out["mc_line"])
    print(out["sobol_line"])
    return out


# ---------------------------------------------------------------------------
# the checks on the paper grid
# ---------------------------------------------------------------------------
def compose(root, *overrides):
    from pipeline.config import compose as c

    return c([f"store.root={root}", *overrides])


def with_study(cfg, **fields):
    from omegaconf import OmegaConf

    OmegaConf.set_struct(cfg, False)
    for k, v in fields.items():
        cfg.study[k] = v
    OmegaConf.set_struct(cfg, True)
    return cfg


def quiet(cfg):
    from pipeline.run import run

    return run(cfg, echo=lambda *_: None)


def checks(tmp: Path, mc_root: Path | None) -> dict:
    import xarray as xr

    import pipeline
    from pipeline import study

    res = {}
    root = tmp / "checks"
    quiet(compose(root, "stage=slop"))
    slop = xr.open_zarr(root / "feed-0.04" / "slop.zarr").load()
    # (a)
    quiet(compose(root, "stage=study", "study=preload", "study.parameters.joint.preload.values=[140.0]"))
    ds = pipeline.load("study", name="preload", root=root).load()
    diff = int((ds.stable.sel(preload=140).values != slop.stable.values).sum())
    res["a"] = {"cells": int(slop.stable.size), "differ": diff,
                "b_crit_equal": bool(np.array_equal(ds.b_crit.sel(preload=140).values, slop.b_crit.values,
                                                    equal_nan=True))}
    # (b)
    quiet(with_study(compose(root, "stage=study", "study=uncertainty"), name="zero", samples=8, parameters={
        "cutting": {"ks": {"dist": "normal", "relative": True, "mean": 1.0, "sd": 0.0}},
        "structure": {"b1": {"dist": "lognormal", "relative": True, "median": 1.0, "sigma": 0.0},
                      "b2": {"dist": "lognormal", "relative": True, "median": 1.0, "sigma": 0.0}},
        "joint": {"preload": {"dist": "uniform", "relative": True, "low": 1.0, "high": 1.0}}}))
    z = pipeline.load("study", name="zero", root=root).load()
    p = z.probability_stable.values
    res["b"] = {"values": sorted(float(v) for v in np.unique(p)),
                "differ_from_map": int((p != slop.stable.values.astype(float)).sum())}
    # (c)
    quiet(with_study(compose(root, "stage=study", "study=sobol"), name="dummy", samples=64, parameters={
        "cutting": {"ks": {"dist": "normal", "relative": True, "mean": 1.0, "sd": 0.05, "low": 0.8, "high": 1.2}},
        "joint": {"preload": {"dist": "uniform", "relative": True, "low": 0.8, "high": 1.2}},
        "timedomain": {"dt": {"dist": "uniform", "low": 2.0e-5, "high": 5.0e-5}}}))
    d = pipeline.load("study", name="dummy", root=root).load()
    i = study.parameter_keys(d).index("timedomain.dt")
    vals = np.concatenate([d[v].isel(parameter=i).values.ravel() for v in
                           ("S1_b_crit", "ST_b_crit", "S1_stable_share", "ST_stable_share")])
    res["c"] = {"max_abs_dt_index": float(np.nanmax(np.abs(vals))),
                "ST_stable_share": {k: float(d.ST_stable_share.isel(parameter=j))
                                    for j, k in enumerate(study.parameter_keys(d))}}
    params = [study.Param(key=f"x{j}", name=f"x{j}", units="1", base=0.0, dist="uniform", loc=-math.pi,
                          scale=2 * math.pi) for j in range(3)]
    x = study.sample_values(params, 4096, seed=3, sampling="sobol", sensitivity=True)
    y = np.sin(x[:, 0]) + 7 * np.sin(x[:, 1]) ** 2 + 0.1 * x[:, 2] ** 4 * np.sin(x[:, 0])
    s1, _, st, _ = study.sobol_indices(y, 3)
    res["c"]["ishigami_S1"], res["c"]["ishigami_ST"] = s1.round(4).tolist(), st.round(4).tolist()
    # (d): 400 random samples; the interval of the first 100 and of all 400
    quiet(with_study(compose(root, "stage=study", "study=uncertainty"), name="n400", samples=400, sampling="random"))
    m = pipeline.load("study", name="n400", root=root).load()
    stable = m.stable.values
    w = []
    for count in (100, 400):
        lo, hi = study.interval(stable[:count].sum(axis=0), count)
        w.append(hi - lo)
    p4, p1 = stable.mean(axis=0), stable[:100].mean(axis=0)
    inner = (p4 > 0.2) & (p4 < 0.8) & (p1 > 0.1) & (p1 < 0.9)
    res["d"] = {"cells": int(inner.sum()), "width_100": float(w[0][inner].mean()), "width_400": float(w[1][inner].mean()),
                "ratio": float(w[1][inner].mean() / w[0][inner].mean())}
    # (e): the 200-sample study of the timings (or a fresh one)
    if mc_root is None:
        mc_root = root
        quiet(compose(root, "stage=study", "study=uncertainty"))
    u = pipeline.load("study", name="uncertainty", root=mc_root).load()
    t0 = time.perf_counter()
    rows = study.spot_check(compose(mc_root, "study=uncertainty"), u, cuts=10, configs=40, seed=2026)
    res["e"] = {"rows": rows, "inside": sum(r["inside"] for r in rows), "seconds": time.perf_counter() - t0}
    print("\nChecks on the paper grid\n")
    print(f"(a) one-point grid study vs the SLOP stage: {res['a']['differ']} of {res['a']['cells']} cells differ; "
          f"b_crit equal: {res['a']['b_crit_equal']}")
    print(f"(b) zero spread: probability values {res['b']['values']}, {res['b']['differ_from_map']} cells differ "
          "from the deterministic map")
    print(f"(c) Sobol, timedomain.dt as a dummy: max |index| = {res['c']['max_abs_dt_index']:.3g}; ST of the stable "
          f"share {json.dumps({k: round(v, 3) for k, v in res['c']['ST_stable_share'].items()})}; Ishigami S1 "
          f"{res['c']['ishigami_S1']} (0.3139 0.4424 0), ST {res['c']['ishigami_ST']} (0.5576 0.4424 0.2437)")
    print(f"(d) interval width over {res['d']['cells']} cells: {res['d']['width_100']:.4f} at N=100, "
          f"{res['d']['width_400']:.4f} at N=400, ratio {res['d']['ratio']:.3f} (0.5 +- 15 %)")
    print(f"(e) time-domain spot check ({res['e']['seconds']:.1f} s): {res['e']['inside']} of {len(rows)} cuts inside "
          "the 95 % binomial interval")
    print("| chip width mm | speed rpm | predicted P | observed (40) | 95 % interval | inside |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['chip_width']:g} | {r['spindle_speed']:g} | {r['predicted']:.3f} | {r['observed']:.3f} | "
              f"{r['low']:.3f}-{r['high']:.3f} | {'yes' if r['inside'] else 'no'} |")
    return res


def main():
    tmp = Path(tempfile.mkdtemp(prefix="bench_study_"))
    try:
        out = timings(tmp)
        if "--checks" in sys.argv:
            checks(tmp, tmp / "mc")
        if "--json" in sys.argv:
            print(json.dumps(out, indent=1, default=str))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
