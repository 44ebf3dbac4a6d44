"""The first run's compilation, in a second process.

On a fresh clone numba compiles the time-domain kernels the first time they
are called (about 10 s for the lane engine, 1-2 s for the impact integrator)
and caches them on disk (``cache=True``; later runs load them in a fraction
of a second). Compiling is Python work that holds the interpreter's lock, so
a thread of the run itself would only take turns with the stages before the
sweep. A second process compiles them on the other core while this one
linearizes, computes the lobes, the SLOP map and the figures; the stage that
needs a kernel waits for it (``Compiling.wait``) and then loads it from the
cache. Nothing here changes a result: the kernels are the same functions,
compiled once instead of in the stage.

``start`` does nothing when the compiled kernels are cached already (any
run after the first) or when no stage of the run integrates.
"""
from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

#: where numba caches the kernels of pipeline.physics (``cache=True``), unless NUMBA_CACHE_DIR is set
CACHE = Path(__file__).parent / "physics" / "__pycache__"


def cold() -> bool:
    """No compiled kernel is cached yet (a fresh clone, or a cleared cache)."""
    other = os.environ.get("NUMBA_CACHE_DIR")
    return not any(Path(other).rglob("*.nbi") if other else CACHE.glob("*.nbi"))


class Compiling:
    """The compiling process of a run: ``wait`` before the first stage that
    integrates; ``stop`` when the run ends (it is killed if still running)."""

    def __init__(self, proc: subprocess.Popen | None):
        self.proc = proc

    def wait(self) -> int | None:
        """Its exit code (None: nothing was compiling). A failure is no failure of
        the run: the stage then compiles for itself."""
        if self.proc is None:
            return None
        code = self.proc.wait()
        self.proc = None
        return code

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.proc = None


def start(jobs: dict) -> Compiling:
    """Compile the kernels of ``jobs`` in a second process when the cache is
    cold. ``jobs``: {"sweep": (the time-domain problem, speed rpm, chip width
    mm), "impact": (structure, law)}, each optional."""
    if not jobs or not cold():
        return Compiling(None)
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from pipeline.compile import main; main()"],
                            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc.stdin.write(pickle.dumps(jobs))
        proc.stdin.close()
    except OSError:  # it died at once: the stages compile for themselves
        proc.kill()
        return Compiling(None)
    return Compiling(proc)


def main() -> None:
    """The compiling process: run each kernel once on a tiny problem (numba
    compiles and caches it)."""
    import numpy as np

    jobs = pickle.loads(sys.stdin.buffer.read())
    if "sweep" in jobs:
        from .timedomain import warm_kernel

        prob, speed, width = jobs["sweep"]
        warm_kernel(prob, speed, width)
    if "impact" in jobs:
        from .physics.integrator import free_response

        structure, law = jobs["impact"]
        free_response(structure, law, q0=np.zeros(2), v0=np.zeros(2), dt=1e-5, n_steps=2)
