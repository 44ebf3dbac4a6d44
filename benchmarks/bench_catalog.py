"""Opening the catalogue of a store with many experiments, printed as a table.

    python benchmarks/bench_catalog.py [--experiments 1000]

A synthetic store: N experiments (each its experiment.json and a catalogue
entry with two feeds of four stages, as a real multirun leaves them), no
datasets. Times, each in a fresh process: `pipeline.experiments()` (the
DataFrame a notebook gets: reads only catalog.json), `python -m pipeline list`
(the whole command), and the rebuild of a missing catalogue from the
experiments' files (what happens after it is deleted). The aim: under 1 s
for 1000 experiments.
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

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def synthetic(root: Path, n: int) -> None:
    from pipeline.experiment_store import default_params, experiment_id

    base = default_params()
    exps = {}
    for i in range(n):
        params = {**base, "cutting.ks": 2000.0 + i, "joint.preload": 100.0 + (i % 7) * 20}
        eid = experiment_id(params)
        rel = f"experiments/cutting.ks={2000 + i:g}+joint.preload={100 + (i % 7) * 20:g}"
        (root / rel).mkdir(parents=True)
        (root / rel / "experiment.json").write_text(json.dumps({"id": eid, "params": params,
                                                                "created": "2026-12-13T07:00:00"}))
        rec = {"key": "0" * 16, "complete": True, "bytes": 123456,
               "numbers": {"unstable_share": 0.5, "min_b_crit_mm": 0.75, "agreement": 0.97}}
        exps[eid] = {"dir": rel, "params": params, "created": "2026-12-13T07:00:00",
                     "updated": "2026-12-13T07:00:00", "stages": {"impact": rec},
                     "feeds": {"0.04": {s: rec for s in ("slop", "figures", "timedomain", "compare")},
                               "0.16": {s: rec for s in ("slop", "figures", "timedomain", "compare")}},
                     "caches": {"linearization": "cache/linearization/x.zarr", "lobes": f"cache/lobes/{i}.zarr"}}
    from pipeline.experiment_store import Catalog

    Catalog(root).write({"format": 1, "experiments": exps, "caches": {}})  # as a run writes it


def timed(code: str) -> float:
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiments", type=int, default=1000)
    n = ap.parse_args(argv).experiments
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        root.mkdir()
        synthetic(root, n)
        listing = ("import time; t = time.perf_counter(); import pipeline; "
                   f"df = pipeline.experiments({str(root)!r}); assert len(df) == {2 * n}; "
                   "print(time.perf_counter() - t)")
        t_df = timed(listing)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pipeline", "list", "--root", str(root)], cwd=REPO, check=True,
                       capture_output=True)
        t_cli = time.perf_counter() - t0
        inner = ("import time; from pipeline.experiment_store import Catalog; "
                 "import pipeline.experiment_store as e; e.default_params(); t = time.perf_counter(); "
                 f"df = pipeline.experiments({str(root)!r}); print(time.perf_counter() - t)").replace(
                     "pipeline.experiments", "__import__('pipeline').experiments")
        t_table = timed(inner)
        (root / "catalog.json").unlink()
        rebuild = ("import time; t = time.perf_counter(); from pipeline.experiment_store import Catalog; "
                   f"cat = Catalog({str(root)!r}).read(); assert len(cat['experiments']) == {n}; "
                   "print(time.perf_counter() - t)")
        t_rebuild = timed(rebuild)
    print(f"catalogue of {n} experiments ({2 * n} experiment/feed rows); {os.cpu_count()} cores")
    print(f"{'operation':<58} {'wall s':>8}")
    for label, t in (("pipeline.experiments() in a fresh process (imports included)", t_df),
                     ("  of it: the table itself (after the defaults are composed)", t_table),
                     ("python -m pipeline list (whole process)", t_cli),
                     ("rebuild of a deleted catalogue from the experiments' files", t_rebuild)):
        print(f"{label:<58} {t:>8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
