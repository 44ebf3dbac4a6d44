"""The first run's compilation, in second processes.

On a fresh clone numba compiles the time-domain kernels the first time they
are called (about 10 s for the lane engine, 1-2 s for the impact integrator)
and caches them on disk (``cache=True``; later runs load them in a fraction
of a second). Compiling is Python work that holds the interpreter's lock, so
a thread of the run itself would only take turns with the stages before the
sweep. A second process compiles them on the other core, one after another,
while this one linearizes, computes the lobes, the SLOP map and the figures;
the stage that needs a kernel waits until that one is done
(``Compiling.wait``) and then loads it from the cache. Nothing here changes a result: the kernels
are the same functions, compiled once instead of in the stage.

A kernel is compiled ahead only when its own cache entry is missing or stale
(``cached``: numba's check of the source's stamp), so a run after the first,
or a run of stages that do not integrate, starts nothing.
"""
from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

#: where numba caches the kernels of pipeline.physics by default (``cache=True``)
CACHE = Path(__file__).parent / "physics" / "__pycache__"


def cold() -> bool:
    """No compiled kernel is cached at all (a fresh clone, or a cleared cache):
    what the run's one-line notice says."""
    return not any(CACHE.glob("*.nbi"))


def _dispatcher(kind: str, payload):
    """The numba dispatcher a job compiles."""
    if kind == "sweep":
        from .physics.kernel_laws import law_args
        from .physics.lanes import _KERNELS

        prob = payload[0]
        return _KERNELS[law_args(prob["law"])[0], bool(prob.get("early_stop", False))]
    from .physics.integrator import _free_run

    return _free_run


def cached(kind: str, payload) -> bool:
    """The job's kernel has a fresh entry in numba's cache: an index at numba's
    cache location whose source stamp is the source file's now (numba's own
    check, ``IndexDataCacheFile._load_index``: empty when missing or stale)."""
    disp = _dispatcher(kind, payload)
    try:
        return bool(disp._cache._cache_file._load_index())
    except Exception:  # noqa: BLE001 - another numba's internals: compile ahead, which is harmless
        return False


class Compiling:
    """The compiling process of a run: it compiles its jobs one after another and
    says each one's name on its standard output when it is cached;
    ``wait(kind)`` before the stage that needs that kernel; ``stop`` when the
    run ends (it is killed if still running)."""

    def __init__(self, proc: subprocess.Popen | None = None, kinds=()):
        self.proc = proc
        self.pending = set(kinds)

    def wait(self, kind: str) -> bool | None:
        """Whether the job's kernel was compiled and cached (None: it was not
        being compiled). A failure is no failure of the run: the stage then
        compiles for itself."""
        if kind not in self.pending:
            return None
        while self.proc is not None and kind in self.pending:
            line = self.proc.stdout.readline()
            if not line:  # the process ended (done, or failed): what it did not say is not compiled
                self.proc.wait()
                self.proc = None
                break
            self.pending.discard(line.decode().strip())
        if kind in self.pending:
            self.pending.discard(kind)
            return False
        return True

    def stop(self) -> None:
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait()
            self.proc.stdout.close()
        self.proc = None
        self.pending = set()


def start(jobs: dict) -> Compiling:
    """Compile in a second process, one after another, the kernels of ``jobs``
    that are not cached. ``jobs``: {"sweep": (the time-domain problem, its chip
    widths mm, its spindle speeds rpm), "impact": (structure, law)}, each optional, in the
    order the stages need them."""
    todo = {kind: payload for kind, payload in jobs.items() if not cached(kind, payload)}
    if not todo:
        return Compiling()
    proc = subprocess.Popen([sys.executable, "-c", "from pipeline.compile import main; main()"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        proc.stdin.write(pickle.dumps(todo))
        proc.stdin.close()
    except OSError:  # it died at once: the stages compile for themselves
        proc.kill()
        proc.wait()
        return Compiling()
    return Compiling(proc, todo)


def main() -> None:
    """The compiling process: run each kernel once on a tiny problem (numba
    compiles and caches it), and say its name when it is done."""
    import numpy as np

    jobs = pickle.loads(sys.stdin.buffer.read())
    for kind, payload in jobs.items():
        if kind == "sweep":
            from .timedomain import warm_kernel

            warm_kernel(*payload)
        elif kind == "impact":
            from .physics.integrator import free_response

            structure, law = payload
            free_response(structure, law, q0=np.zeros(2), v0=np.zeros(2), dt=1e-5, n_steps=2)
        print(kind, flush=True)
