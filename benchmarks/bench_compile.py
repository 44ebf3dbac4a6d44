"""What a first run compiles, and how long it takes, printed as tables.

    python benchmarks/bench_compile.py [--repeat 3] [--first-runs 2]

Everything runs in a copy of the repository's tracked files in a temporary
folder, so every build is cold (no numba cache, no module compiled ahead of
time) and this checkout's caches are left alone:

1. Cold builds, each in its own process with an empty numba cache, in rounds
   that alternate them (``--repeat``):
   - the sweep's lane kernel (Hertz law, the default problem), compiled by
     numba's JIT on its first call, with the functions it typed;
   - the same kernel compiled ahead of time (``pipeline.compile.build_lanes``,
     what a first run's compiling process does; gcc builds pycc's C wrappers
     beside it);
   - the scalar engine's kernels (``engine="scalar"``) on one cut: the second
     implementation of the same equations, for a ratio taken in the same run.
2. ``--first-runs N``: the README's first command after the install,
   ``python -m pipeline`` on the defaults, N times in the copy, its caches and
   store cleared before each (a fresh clone's first run), then once warm.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# run in the copy, with an empty numba cache: the time of the build and what it typed
_BUILD = r"""
import json, sys, time
kind = sys.argv[1]
from pipeline.config import compose
from pipeline.run import _compile_jobs, context
from pipeline.timedomain import simulate
ctx = context(compose([f"store.root={sys.argv[2]}"]), echo=lambda *a: None)
prob, widths, speeds = _compile_jobs(ctx, ["timedomain"])["sweep"]  # what a first run's compiling process builds
from pipeline.physics import jit
jit.materialize()
import numba
t = time.perf_counter()
if kind == "lanes":
    simulate(prob, [float(min(widths))], [float(max(speeds))])
elif kind == "aot":
    from pipeline.compile import build_lanes
    build_lanes(prob, widths, speeds)
else:
    simulate(dict(prob, engine="scalar"), [float(min(widths))], [float(max(speeds))])
seconds = time.perf_counter() - t
from pipeline.physics import kernel_laws, lanes
typed = sorted(name for module in (lanes, kernel_laws) for name, obj in vars(module).items()
               if isinstance(obj, numba.core.registry.CPUDispatcher) and obj.py_func.__module__ == module.__name__
               for _ in obj.signatures)
print(json.dumps({"seconds": seconds, "typed": typed}))
"""

KINDS = {"lanes": "lane kernel, numba's JIT (cold)",
         "aot": "lane kernel ahead of time (build_lanes, cold)",
         "scalar": "scalar engine's kernels, numba's JIT (cold)"}


def copy_repo(dest: Path) -> Path:
    """The tracked files of this checkout (as they are on disk) in ``dest``."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout.split(b"\0")
    for name in filter(None, files):
        src = REPO / name.decode()
        if src.is_file():
            (dest / name.decode()).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name.decode())
    return dest


def clear_caches(copy: Path) -> None:
    shutil.rmtree(copy / "pipeline" / "physics" / "__pycache__", ignore_errors=True)
    shutil.rmtree(copy / "data", ignore_errors=True)


def build(copy: Path, kind: str, scratch: Path) -> dict:
    clear_caches(copy)
    cache = Path(tempfile.mkdtemp(dir=scratch, prefix="numba-"))
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    env.pop("PYTHONPATH", None)
    proc = subprocess.run([sys.executable, "-c", _BUILD, kind, str(scratch / "store")], cwd=copy, env=env,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{kind} build failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def first_run(copy: Path) -> tuple[float, str]:
    env = dict(os.environ)
    for name in ("PYTHONPATH", "NUMBA_CACHE_DIR"):  # the copy's own code and caches
        env.pop(name, None)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipeline"], cwd=copy, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"python -m pipeline failed:\n{proc.stderr[-3000:]}")
    return wall, proc.stdout


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="rounds of the three cold builds, alternating")
    ap.add_argument("--first-runs", type=int, default=0, help="cold `python -m pipeline` runs (0: none)")
    args = ap.parse_args(argv)
    if args.repeat < 1 or args.first_runs < 0:
        ap.error("--repeat must be >= 1 and --first-runs >= 0")
    print(f"os.cpu_count() = {os.cpu_count()}; {sys.executable}")
    with tempfile.TemporaryDirectory(prefix="bench-compile-") as tmp:
        scratch = Path(tmp)
        copy = copy_repo(scratch / "repo")
        times = {k: [] for k in KINDS}
        typed = None
        for r in range(args.repeat):
            line = []
            for kind in KINDS:
                out = build(copy, kind, scratch)
                times[kind].append(out["seconds"])
                if kind == "lanes":
                    typed = out["typed"]
                line.append(f"{kind} {out['seconds']:.2f} s")
            print(f"  round {r + 1}: " + ", ".join(line), flush=True)
        print()
        print(f"{'cold build':48s} {'best s':>7s} {'median s':>9s} {'x scalar, median':>17s}")
        print("-" * 84)
        ref = statistics.median(times["scalar"])
        for kind, label in KINDS.items():
            med = statistics.median(times[kind])
            print(f"{label:48s} {min(times[kind]):7.2f} {med:9.2f} {med / ref:17.2f}")
        print(f"\nthe lane kernel's JIT build typed {len(typed)} functions: {', '.join(typed)}")
        if args.first_runs:
            print("\nfresh clone's first run (`python -m pipeline`, caches and store cleared before each):")
            walls = []
            for _ in range(args.first_runs):
                clear_caches(copy)
                wall, stdout = first_run(copy)
                walls.append(wall)
                notices = stdout.count("first run: compiling")
                print(f"  {wall:6.2f} s  ({notices} compile notice{'s' * (notices != 1)})", flush=True)
            shutil.rmtree(copy / "data", ignore_errors=True)
            warm, _ = first_run(copy)
            print(f"first run best {min(walls):.2f} s, median {statistics.median(walls):.2f} s; "
                  f"a second run, warm (a fresh store): {warm:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
