"""The first run's compilation, in second processes.

On a fresh clone numba compiles the time-domain kernels the first time they
are called (about 7 s for the lane engine, 1-2 s for the impact integrator)
and caches them on disk (``cache=True``; later runs load them in a fraction
of a second). Compiling is Python work that holds the interpreter's lock, so
a thread of the run itself would only take turns with the stages before the
sweep. A second process compiles them on the other core, one after another,
while this one linearizes, computes the lobes, the SLOP map and the figures;
the stage that needs a kernel waits until that one is done
(``Compiling.wait``) and then loads it from the cache. Nothing here changes a result: the kernels
are the same functions, compiled once instead of in the stage.

A kernel is compiled ahead only when it is missing or stale (``cached``:
numba's check of the source's stamp for the impact integrator; for the
sweep's kernel, its module below), so a run after the first, or a run of
stages that do not integrate, starts nothing.

The sweep's kernel, ahead of time
---------------------------------
The lane kernel of a sweep (``physics.lanes``, one per joint law and
``early_stop``) is compiled ahead of time into an extension module
(``numba.pycc``; ``build_lanes``), so that a sweep process loads it in a
millisecond and never imports numba (half a second of interpreter time, plus
0.3 s to load numba's cached kernel; ``physics.jit``). The module holds the
same functions numba's JIT compiles, from the same typed IR, for this CPU
(the host's CPU name and features, as the JIT), with numba's options of the
kernels (``error_model`` numpy, no bounds checks, the interpreter's lock
released), so its results are the JIT's bit for bit
(tests/physics/test_ahead.py, benchmarks/check_lanes_identity.py).

It lives beside numba's cache, named by a digest of everything its code
depends on (``_fingerprint``: the sources of pipeline/physics as this process
imported them, taken once; the interpreter, numpy's, numba's and llvmlite's
versions, numba's ``NUMBA_*`` settings, this file and the CPU), so a changed
source, a new numba or another machine never loads a stale module: it is not
found, and the kernel comes from numba's JIT as before. A build removes the
modules of the same kernel from older sources in the same environment only.

A sidecar file lists the types the module was compiled for; every call is
checked against it (``_Checked``), since the module itself would read a
wrong dtype or a strided array without complaint: a call with other types
goes to numba's JIT, with a warning. It also holds the module's SHA-256,
checked before the module is loaded (a truncated shared library would crash
the process); a module that does not load is left for numba's JIT, with a
warning. A build that fails (no C compiler, a read-only folder) is recorded
beside it (``.failed``) and not tried again for these sources here.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import pickle
import subprocess
import sys
import sysconfig
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .physics.jit import digest_of, sources_digest

#: where numba caches the kernels of pipeline.physics by default (``cache=True``)
PHYSICS = Path(__file__).parent / "physics"
CACHE = PHYSICS / "__pycache__"
#: the extension modules of the lane kernels compiled ahead of time
_EXT = sysconfig.get_config_var("EXT_SUFFIX") or ".so"


def cold() -> bool:
    """No kernel compiled from these physics sources is cached (a fresh clone,
    a cleared cache, or sources changed since): what the run's one-line notice
    says. numba's index of each cached kernel holds the digest of the physics
    sources it was compiled from (``physics.jit``), as a plain string in the
    pickle, so it is found without importing numba."""
    digest = digest_of(PHYSICS).encode()
    for index in CACHE.glob(f"*.py{sys.version_info[0]}{sys.version_info[1]}.nbi"):  # numba's names, this Python
        try:
            if digest in index.read_bytes():
                return False
        except OSError:
            continue
    return True


# ---------------------------------------------------------------------------
# the lane kernels, ahead of time
# ---------------------------------------------------------------------------
_modules: dict = {}
_lock = threading.Lock()
#: lines of /proc/cpuinfo that change while the machine runs (not what the compiler targets)
_VOLATILE = ("cpu mhz", "bogomips", "processor")


def _cpu() -> str:
    """This machine's CPU as the compiler sees it: the first processor's entry of
    /proc/cpuinfo (model, feature flags; on ARM its part and features) without
    what changes while it runs, or elsewhere LLVM's name and features of the host
    (what numba's JIT compiles for)."""
    try:
        with open("/proc/cpuinfo") as fh:
            first = fh.read().split("\n\n")[0]
        lines = [ln for ln in first.splitlines() if ln.split(":")[0].strip().lower() not in _VOLATILE]
        if lines:
            return "\n".join(lines)
    except OSError:
        pass
    import llvmlite.binding as llvm

    return f"{llvm.get_host_cpu_name()} {llvm.get_host_cpu_features().flatten()}"


@functools.lru_cache(maxsize=1)
def _environment() -> str:
    """Digest of what the compiled code depends on besides the physics sources:
    the interpreter, numpy's, numba's and llvmlite's versions, numba's settings
    (every ``NUMBA_*`` variable: optimization level, CPU name and features,
    ...), the way ``build_lanes`` compiles (this file) and the CPU."""
    from importlib.util import find_spec

    h = hashlib.sha256()
    for package in ("numba", "llvmlite"):
        spec = find_spec(package)
        if spec is None or not spec.submodule_search_locations:
            h.update(f"{package} missing".encode())
            continue
        version = Path(list(spec.submodule_search_locations)[0]) / "_version.py"
        h.update(version.read_bytes() if version.exists() else package.encode())
    numba_env = sorted((k, v) for k, v in os.environ.items() if k.startswith("NUMBA_"))
    h.update(f"{sys.version}\0{_EXT}\0{np.__version__}\0{numba_env}\0{_cpu()}\0".encode())
    h.update(Path(__file__).read_bytes())
    return h.hexdigest()[:8]


def _fingerprint(physics: Path | None = None) -> str:
    """``<environment>_<sources>``: the digest the lane kernel's module is named
    by. For this process's own physics (``physics`` None) the sources' digest
    is the one ``physics.jit.digest_of`` took when the kernels' modules were
    imported (the lane engine is imported first), the same numba's cache of
    the kernels is stamped with: a process never loads a module built from
    sources other than those it runs, whatever happens on disk afterwards (a
    pull, another checkout). ``physics``: the digest of another copy of
    pipeline/physics, read now."""
    if physics is not None:
        return f"{_environment()}_{sources_digest(Path(physics))}"
    from .physics import lanes  # noqa: F401 - the code this process runs, imported before its digest

    return f"{_environment()}_{digest_of(PHYSICS)}"


def _kernel_of(prob: dict) -> tuple[int, bool]:
    """The lane kernel a sweep problem runs: its joint law's code and ``early_stop``."""
    from .physics.kernel_laws import law_args

    return law_args(prob["law"])[0], bool(prob.get("early_stop", False))


def lanes_module(code: int, early_stop: bool) -> Path:
    """Where the ahead-of-time module of the lane kernel ``(code, early_stop)``
    of these sources, this numba and this machine is (or would be)."""
    return CACHE / f"lanes_{int(code)}_{int(bool(early_stop))}_{_fingerprint()}{_EXT}"


def _failed(path: Path) -> Path:
    """Why the module could not be built here (no C compiler, a read-only
    folder): written by the compiling process, so that later runs do not try
    again for these sources and this environment."""
    return path.parent / (path.name[:-len(_EXT)] + ".failed")


def build_failure(prob: dict) -> str | None:
    """Why the sweep problem's module could not be built here, or None."""
    marker = _failed(lanes_module(*_kernel_of(prob)))
    try:
        return marker.read_text().strip() or "unknown"
    except OSError:
        return None


def _sidecar(path: Path) -> Path:
    """The argument types a module was compiled for (JSON), beside it."""
    return path.parent / (path.name[:-len(_EXT)] + ".json")


class _Checked:
    """A compiled function called only with the argument types it was compiled
    for (``kinds``, from its sidecar file). A call with other types (which the
    module would misread) goes to ``fallback()``, numba's JIT of the same
    function, with a warning naming the argument."""

    def __init__(self, func, kinds: list, fallback):
        self.func = func
        self.kinds = kinds
        self.fallback = fallback

    def __call__(self, *args):
        why = None
        if len(args) != len(self.kinds):
            why = f"{len(args)} arguments, compiled for {len(self.kinds)}"
        else:
            for i, (a, kind) in enumerate(zip(args, self.kinds)):
                if _kind(a) != kind:
                    why = f"argument {i} is {_kind(a)}, compiled for {kind}"
                    break
        if why is None:
            return self.func(*args)
        import warnings

        warnings.warn(f"{self.func.__name__} compiled ahead of time: {why}; using numba's JIT of it",
                      RuntimeWarning, stacklevel=2)
        return self.fallback()(*args)


def _kind(a):
    """The type of an argument as the sidecar records it (JSON-able)."""
    if isinstance(a, np.ndarray):
        return ["array", a.dtype.str, a.ndim, bool(a.flags.c_contiguous and a.flags.aligned and a.flags.writeable)]
    if isinstance(a, tuple):
        return ["tuple", [_kind(v) for v in a]]
    if isinstance(a, (bool, np.bool_)):
        return ["bool"]
    if isinstance(a, (int, np.integer)):
        return ["int"]
    if isinstance(a, (float, np.floating)):
        return ["float"]
    return ["other", type(a).__name__]


def _jit_lanes():
    from .physics import lanes

    return lanes


def lane_kernels(code: int, early_stop: bool):
    """``(groups, hann)`` of the lane kernel compiled ahead of time for
    ``(code, early_stop)``, or None when there is none for these sources, this
    numba and this machine (``physics.lanes.run_lanes`` then uses numba's)."""
    path = lanes_module(code, early_stop)
    with _lock:
        found = _modules.get(path)
    if found is None:
        sidecar = _sidecar(path)
        if not (path.exists() and sidecar.exists()):
            return None
        import importlib.machinery
        import importlib.util

        name = path.name[:-len(_EXT)]
        try:
            kinds = json.loads(sidecar.read_text())
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
            if digest != kinds["sha256"]:  # loading a truncated module would crash the process (SIGBUS)
                raise ValueError(f"its digest is {digest[:12]}..., its sidecar records {kinds['sha256'][:12]}...")
            loader = importlib.machinery.ExtensionFileLoader(name, str(path))
            module = importlib.util.module_from_spec(importlib.util.spec_from_file_location(name, path,
                                                                                           loader=loader))
            loader.exec_module(module)
            found = (_Checked(module.groups, kinds["groups"], lambda: _jit_lanes().kernel_of(code, early_stop)),
                     _Checked(module.hann, kinds["hann"], lambda: _jit_lanes()._hann))
        except (ImportError, OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            # a damaged module or sidecar (a disk that filled up, a killed copy): numba's JIT instead
            import warnings

            warnings.warn(f"{path.name}: the lane kernel compiled ahead of time does not load ({exc}); "
                          "using numba's JIT of it. Delete the file to have the next first run rebuild it.",
                          RuntimeWarning, stacklevel=2)
            return None
        with _lock:
            _modules[path] = found
    return found


class _Typed(Exception):
    """Raised by the recording kernel once it has the arguments' types."""


def build_lanes(prob: dict, chip_width_mm, spindle_speed_rpm) -> Path:
    """Compile ahead of time the lane kernel of the sweep problem ``prob`` (its
    joint law, its ``early_stop``) into ``lanes_module``, for the argument types
    ``run_lanes`` passes on one cut of the grid. Written atomically (a temporary
    folder, then renamed), the sidecar first; this environment's modules of the
    same kernel from older sources are removed."""
    from .physics import jit, lanes
    from .timedomain import simulate

    jit.materialize()
    import warnings

    import llvmlite.binding as llvm
    import numba
    from numba.core import codegen as numba_codegen
    from numba.core.errors import NumbaPendingDeprecationWarning

    with warnings.catch_warnings():  # numba.pycc is pending deprecation, with no replacement yet (docs/speed.md)
        warnings.simplefilter("ignore", NumbaPendingDeprecationWarning)
        import numba.pycc.compiler as pycc_compiler
        from numba.pycc import CC

    code, early = _kernel_of(prob)
    path = lanes_module(code, early)
    seen = {}

    def hann(*args):
        seen["hann"] = args
        lanes._hann(*args)

    def groups(*args):
        seen["groups"] = args
        raise _Typed

    try:
        simulate(prob, [float(np.min(chip_width_mm))], [float(np.max(spindle_speed_rpm))],
                 kernels=lambda c, e: (groups, hann))
    except _Typed:
        pass
    sigs = {"groups": numba.types.int64(*map(numba.typeof, seen["groups"])),
            "hann": numba.types.none(*map(numba.typeof, seen["hann"]))}
    CACHE.mkdir(parents=True, exist_ok=True)
    name = path.name[:-len(_EXT)]
    remove_dead_builds()
    with tempfile.TemporaryDirectory(dir=CACHE, prefix=_BUILD) as tmp, _build_held(tmp), _temporary_files_in(tmp):
        cc = CC(name)
        cc.output_dir = tmp
        cc.target_cpu = numba.config.CPU_NAME or llvm.get_host_cpu_name()  # as numba's JIT chooses it
        cc.verbose = False
        _unoptimized_wrappers(cc)
        cc.export("groups", sigs["groups"])(lanes.kernel_of(code, early).py_func)
        cc.export("hann", sigs["hann"])(lanes._hann.py_func)
        base = pycc_compiler.Flags

        options = lanes._JIT

        class KernelFlags(base):  # numba's options of the kernels, lanes._JIT, as pycc's compile flags
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                self.release_gil = bool(options["nogil"])
                self.error_model = options["error_model"]
                self.boundscheck = bool(options["boundscheck"])

        # and the host's CPU features, as numba's JIT selects them (pycc takes them from the CPU's name
        # alone, which may name features a virtual machine does not have)
        aot = numba_codegen.AOTCPUCodegen
        features = aot._customize_tm_features
        pycc_compiler.Flags = KernelFlags
        aot._customize_tm_features = aot._get_host_cpu_features
        try:
            _compile(cc, Path(tmp))
        finally:
            pycc_compiler.Flags = base
            aot._customize_tm_features = features
        built = Path(tmp) / Path(cc.output_file).name
        sidecar = _sidecar(path)
        kinds = {k: [_kind(a) for a in v] for k, v in seen.items()}
        kinds["sha256"] = hashlib.sha256(built.read_bytes()).hexdigest()
        tmp_json = Path(tmp) / sidecar.name
        tmp_json.write_text(json.dumps(kinds))
        os.replace(tmp_json, sidecar)
        os.replace(built, path)
    _remove_older(path, code, early)
    remove_dead_builds()  # again: one killed less than a minute before this build began is older now
    return path


#: the temporary folders of the builds (``build_lanes``) in ``CACHE``, and the file in each that its build locks
_BUILD, _BUILD_LOCK = ".build-", ".lock"
#: a build folder is at least this old (s) before it can be taken for a dead build's: its builder locks it a moment
#: after creating it
_BUILD_GRACE_S = 60.0


@contextmanager
def _build_held(folder):
    """Hold the lock of the build folder ``folder`` (``filelock``, on its file
    ``.lock``) while it builds: the system releases it when the builder dies,
    so ``remove_dead_builds`` tells a live build from a killed one's folder."""
    from filelock import FileLock

    with FileLock(str(Path(folder) / _BUILD_LOCK), thread_local=False):
        yield


def remove_dead_builds(cache: Path | None = None) -> list[Path]:
    """Remove the build folders (``.build-*`` in ``cache``, default ``CACHE``)
    that a builder killed before its end left (SIGKILL, a power cut: its
    ``TemporaryDirectory`` never cleaned up, a few MB of object files each):
    those older than ``_BUILD_GRACE_S`` whose lock is free. A build in progress
    holds its own (``_build_held``). Returns the folders removed."""
    import shutil
    import time

    from filelock import FileLock, Timeout

    removed = []
    for folder in sorted(Path(CACHE if cache is None else cache).glob(f"{_BUILD}*")):
        try:
            if not folder.is_dir() or folder.is_symlink() or time.time() - folder.stat().st_mtime < _BUILD_GRACE_S:
                continue
            lock = FileLock(str(folder / _BUILD_LOCK), thread_local=False)
            lock.acquire(timeout=0)
        except (Timeout, OSError):
            continue  # a build in progress (or gone meanwhile)
        try:
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
        finally:
            lock.release()
    return removed


def _unoptimized_wrappers(cc) -> None:
    """pycc's C sources (its module's init and wrappers, numba's runtime and
    typed containers: nothing the kernel's loops run) compiled with ``-O0
    -g0``, after Python's ``-O3 -g`` (the last ``-O`` and ``-g`` count): 1.2 s
    of gcc instead of 2.9 s, on the 2 cores a first run keeps busy with its
    stages and the kernel's build. The kernel itself is LLVM's object file,
    optimized as before. Only with a gcc-like compiler (POSIX) and a numba
    whose ``CC`` keeps its flags in ``_extra_cflags``; otherwise nothing."""
    flags = getattr(cc, "_extra_cflags", None)
    if os.name != "posix" or not isinstance(flags, dict) or not hasattr(cc, "_get_extra_cflags"):
        return
    cc._extra_cflags = {**flags, sys.platform: [*cc._get_extra_cflags(), "-O0", "-g0"]}


@contextmanager
def _temporary_files_in(folder):
    """The system's temporary folder is ``folder`` for the block: pycc's check
    of the C compiler (``numba.pycc.platform.external_compiler_works``)
    leaves a folder with its test source behind at every build (it passes
    the file object, not its name, to ``os.remove``), and ``cc.compile``
    leaves its build folder when it fails. Here they go with ``folder``."""
    before = tempfile.tempdir
    tempfile.tempdir = str(folder)
    try:
        yield
    finally:
        tempfile.tempdir = before


def _compile(cc, build: Path) -> None:
    """``cc.compile()`` with its two independent halves side by side: the C
    compiler builds pycc's C wrappers (``_compile_mixins``: gcc in
    subprocesses, 1.2 s here, ``_unoptimized_wrappers``) while numba and
    LLVM make the kernel's object file (7-8 s), then both are linked. When
    the object file took 12.3 s and the wrappers 3.4 s, a first run's
    compiling process finished the module 3.4 s sooner (docs/speed.md). The build folder
    is inside ``build``, so a build that fails leaves nothing in the system's
    temporary folder (``cc.compile`` removes its own only when it succeeds).
    A numba whose ``CC`` lacks these steps gets ``cc.compile()`` itself."""
    steps = ("_compile_object_files", "_compile_mixins", "_toolchain", "_get_extra_ldflags", "_output_dir",
             "_output_file")
    if not all(hasattr(cc, name) for name in steps):
        cc.compile()
        return
    from .sweep import Background

    build_dir = str(build / "pycc")
    os.mkdir(build_dir)
    cc._toolchain.verbose = cc.verbose
    mixins: dict = {}

    def wrappers():
        _yield_the_cpu()
        mixins.update(objects=cc._compile_mixins(build_dir))
    background = Background(warm=wrappers)
    try:
        objects, dll_exports = cc._compile_object_files(build_dir)
    except BaseException:  # the object file's error is the one to report; the wrappers' build is let end
        background.thread.join()
        raise
    background.result()  # raises what the wrappers' build raised
    tc = cc._toolchain
    tc.link_shared(os.path.join(cc._output_dir, cc._output_file), objects + mixins["objects"],
                   tc.get_python_libraries(), tc.get_python_library_dirs(), export_symbols=dll_exports,
                   extra_ldflags=cc._get_extra_ldflags())


def _yield_the_cpu() -> None:
    """Lower the priority of the calling thread and of the processes it starts
    (Linux: a thread's nice value is its own, and its children inherit it).
    The C wrappers' build has about 6 s of slack beside the object file; at nice 10
    it takes a core only when the run's stages and numba leave one free
    (a first run has three CPU-bound tasks for the 2 cores then). The thread
    itself only starts gcc and waits for it: it holds the interpreter's lock
    for moments between two gcc calls, so numba's thread, at the usual
    priority, does not wait on it for long. Elsewhere ``os.nice`` would lower
    the whole process: nothing is done."""
    if sys.platform.startswith("linux"):
        try:
            os.nice(10)
        except OSError:
            pass


def _remove_older(path: Path, code: int, early_stop: bool) -> None:
    """Remove this environment's modules (and sidecars, failure records) of the
    kernel ``(code, early_stop)`` other than ``path``'s: those of older sources.
    Other interpreters, numbas or machines sharing the folder keep theirs."""
    keep = {path.name, _sidecar(path).name}
    for old in CACHE.glob(f"lanes_{int(code)}_{int(bool(early_stop))}_{_environment()}_*"):
        if old.name not in keep:
            old.unlink(missing_ok=True)


def cached(kind: str, payload) -> bool:
    """The job's kernel is compiled: the sweep's, ahead of time
    (``lanes_module`` exists); the impact integrator's, a fresh entry in
    numba's cache: an index at numba's cache location whose source stamp is
    the source file's now (numba's own check,
    ``IndexDataCacheFile._load_index``: empty when missing or stale)."""
    if kind == "sweep":
        path = lanes_module(*_kernel_of(payload[0]))
        return (path.exists() and _sidecar(path).exists()) or _failed(path).exists()
    from .physics.integrator import _free_run as disp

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
            try:
                build_lanes(*payload)
            except Exception as exc:  # noqa: BLE001 - no compiler, a read-only folder: the sweep uses numba's JIT
                marker = _failed(lanes_module(*_kernel_of(payload[0])))
                try:
                    marker.write_text(f"{type(exc).__name__}: {exc}"[:2000])
                except OSError:
                    pass
                continue
        elif kind == "impact":
            from .physics.integrator import free_response

            structure, law = payload
            free_response(structure, law, q0=np.zeros(2), v0=np.zeros(2), dt=1e-5, n_steps=2)
        print(kind, flush=True)
