"""The lane kernel compiled ahead of time (pipeline.compile) and numba imported
only when a kernel first runs (pipeline.physics.jit)."""
from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import sysconfig
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline import compile as compile_kernels
from pipeline.physics import cut
from pipeline.physics.joints import HertzJoint
from pipeline.physics.kernel_laws import HERTZ
from pipeline.physics.structure import Slide
from pipeline.timedomain import simulate

ROOT = Path(__file__).resolve().parents[2]
SLIDE = Slide(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3)
HERTZ_LAW = HertzJoint(k=7.55e9, preload=140.0)


def _problem(start="step", early_stop=False):
    return {"structure": SLIDE, "law": HERTZ_LAW, "ks": 3500e6, "direction": math.sin(math.radians(30.0)),
            "feed": 0.04e-3, "dt": 5e-5, "groove_depth": 2.4e-3, "start": start, "early_stop": early_stop}


def _python(code: str) -> list[str]:
    """The words a fresh interpreter prints running ``code`` in the repository."""
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return res.stdout.split()


def _c_compiler_here() -> bool:
    """Python's C compiler (what pycc calls) is on this machine."""
    cc = sysconfig.get_config_var("CC")
    return shutil.which(cc.split()[0] if cc else "cc") is not None


def _pycc(name: str):
    """``numba.pycc.<name>``, imported without numba's pending-deprecation warning of pycc."""
    import importlib
    import warnings

    from numba.core.errors import NumbaPendingDeprecationWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumbaPendingDeprecationWarning)
        return importlib.import_module(f"numba.pycc.{name}")


@pytest.fixture(scope="module")
def ahead():
    """The Hertz lane kernel compiled ahead of time, where the pipeline keeps it
    (built here when no run has built it yet for these sources)."""
    prob = _problem()
    if compile_kernels.lane_kernels(HERTZ, False) is None:
        if not _c_compiler_here():
            pytest.skip("no C compiler here: the lane kernel cannot be compiled ahead of time "
                        "(the sweeps use numba's JIT)")
        compile_kernels.build_lanes(prob, [0.5], [6000.0])
    kernels = compile_kernels.lane_kernels(HERTZ, False)
    assert kernels is not None
    return kernels


# a few hundred cuts of the paper grid: every other chip width 0.5-5 mm at 6 speeds across 3000-6000 rpm
WIDTHS = np.round(0.5 + 0.1 * np.arange(46), 10)
SPEEDS = np.array([3000.0, 3550.0, 4125.0, 4700.0, 5275.0, 6000.0])


@pytest.mark.parametrize("start", ["step", "static"])
def test_the_kernel_compiled_ahead_gives_numbas_bits(ahead, start):
    prob = _problem(start)
    mine = simulate(prob, WIDTHS, SPEEDS, kernels=compile_kernels.lane_kernels)
    numbas = simulate(prob, WIDTHS, SPEEDS, kernels=None)
    assert mine["steps"] == numbas["steps"] > 0
    for name in numbas:
        assert np.array_equal(mine[name], numbas[name], equal_nan=True), name
    # and it ran: the module's kernel, not numba's (a recording stand-in sees the call)
    calls = []
    groups, hann = ahead

    def counting(code, early):
        return (lambda *a: calls.append(1) or groups(*a)), hann
    again = simulate(prob, WIDTHS[:2], SPEEDS[:1], kernels=counting)
    assert calls and np.array_equal(again["stable"], mine["stable"][:2, :1])


def test_arguments_the_module_was_not_compiled_for_go_to_numbas_jit(ahead):
    """The module would read another dtype or a strided array as the types it
    was compiled for: such a call goes to numba's JIT, with a warning."""
    from pipeline.physics import lanes

    groups, hann = ahead
    win = np.zeros(16)
    hann(16, win)
    expected = 0.5 - 0.5 * np.cos(2.0 * np.pi * (np.arange(16) + 0.5) / 16)
    assert np.allclose(win, expected, rtol=0, atol=1e-15)
    for bad in (np.zeros(16, dtype=np.float32), np.zeros(32)[::2]):  # another dtype; strided
        with pytest.warns(RuntimeWarning, match="argument 1 is"):
            hann(16, bad)
        ref = np.zeros(16, dtype=bad.dtype)
        lanes._hann(16, ref)
        assert np.array_equal(bad, ref) and bad.any()
    with pytest.warns(RuntimeWarning, match="2 arguments, compiled for"), pytest.raises(Exception):
        groups(1, 2)  # numba's JIT refuses what nothing was compiled for


def test_the_kernel_compiled_ahead_releases_the_interpreter_lock(ahead):
    """Worker threads run it side by side: while one thread is inside the
    kernel, this thread keeps running Python."""
    prob = _problem()
    started, done = threading.Event(), threading.Event()
    seen, call = [], {}
    groups, hann = ahead

    def marking(code, early):
        def run(*args):
            started.set()
            call["t0"] = time.perf_counter()
            try:
                return groups(*args)
            finally:
                call["t1"] = time.perf_counter()
                done.set()
        return run, hann

    worker = threading.Thread(target=lambda: seen.append(
        simulate(prob, np.round(0.5 + 0.05 * np.arange(96), 10), np.array([3000.0]), kernels=marking)))
    worker.start()
    assert started.wait(60)
    ticks = [time.perf_counter()]
    while not done.is_set():
        ticks.append(time.perf_counter())
    worker.join()
    assert seen and seen[0]["steps"] > 0
    # a kernel that held the lock would stop this loop for the whole call (one gap as long as the
    # call); released, the loop runs on beside it, its gaps only the OS's scheduling (machine-speed
    # independent: the gaps are compared with the call's own duration)
    inside = np.array([t for t in ticks if call["t0"] <= t <= call["t1"]])
    duration = call["t1"] - call["t0"]
    gaps = np.diff(np.concatenate([[call["t0"]], inside, [call["t1"]]]))
    assert inside.size > 100, (inside.size, duration)
    assert gaps.max() < 0.5 * duration, (gaps.max(), duration)


def test_a_sweep_process_with_the_kernel_compiled_ahead_never_imports_numba(ahead):
    code = (
        "import sys, math, numpy as np\n"
        "from pipeline.timedomain import simulate\n"
        "from pipeline.physics.joints import HertzJoint\n"
        "from pipeline.physics.structure import Slide\n"
        "prob = {'structure': Slide(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3),\n"
        "        'law': HertzJoint(k=7.55e9, preload=140.0), 'ks': 3500e6,\n"
        "        'direction': math.sin(math.radians(30.0)), 'feed': 0.04e-3, 'dt': 5e-5,\n"
        "        'groove_depth': 2.4e-3, 'start': 'step', 'early_stop': False}\n"
        "out = simulate(prob, [1.0, 3.0], [4000.0])\n"
        "print(int(out['steps']), bool(out['stable'][0, 0]), 'numba' in sys.modules)\n"
    )
    steps, stable, imported = _python(code)
    ref = simulate(_problem(), [1.0, 3.0], [4000.0], kernels=None)
    assert int(steps) == ref["steps"] and (stable == "True") == bool(ref["stable"][0, 0])
    assert imported == "False"


def test_without_a_module_for_this_kernel_numbas_is_used(ahead, monkeypatch, tmp_path):
    """Another machine, another numba or changed sources: no module is found
    (its name is another digest), and the results are numba's JIT's."""
    monkeypatch.setattr(compile_kernels, "CACHE", tmp_path)
    assert compile_kernels.lane_kernels(HERTZ, False) is None
    assert not compile_kernels.cached("sweep", (_problem(), None, None))
    out = simulate(_problem(), [1.0], [4000.0])
    ref = simulate(_problem(), [1.0], [4000.0], kernels=None)
    assert all(np.array_equal(out[k], ref[k], equal_nan=True) for k in ref)


def test_the_modules_name_changes_with_the_sources_and_the_machine(tmp_path, monkeypatch):
    physics = tmp_path / "physics"
    shutil.copytree(ROOT / "pipeline" / "physics", physics, ignore=shutil.ignore_patterns("__pycache__"))
    first = compile_kernels._fingerprint(physics)
    assert compile_kernels._fingerprint(physics) == first == compile_kernels._fingerprint()
    lanes = physics / "lanes.py"
    lanes.write_text(lanes.read_text() + "\n# a comment\n")
    second = compile_kernels._fingerprint(physics)
    assert second != first and second.split("_")[0] == first.split("_")[0]  # same environment
    # the process keeps the digest of what it imported, whatever the disk says later
    assert compile_kernels._fingerprint() == first
    for change in (lambda: monkeypatch.setattr(compile_kernels, "_cpu", lambda: "another machine"),
                   lambda: monkeypatch.setenv("NUMBA_OPT", "0")):
        compile_kernels._environment.cache_clear()
        change()
        assert compile_kernels._fingerprint(physics).split("_")[0] != first.split("_")[0]
        monkeypatch.undo()
        compile_kernels._environment.cache_clear()
    assert compile_kernels._fingerprint(physics) == second


def test_a_build_keeps_the_modules_of_other_environments(tmp_path, monkeypatch):
    """Other interpreters, numbas or machines sharing the folder keep their
    modules; only this environment's modules of older sources are replaced
    (what build_lanes does once its module is in place)."""
    monkeypatch.setattr(compile_kernels, "CACHE", tmp_path)
    path = compile_kernels.lanes_module(HERTZ, False)
    env, src = compile_kernels._fingerprint().split("_")
    other_env = tmp_path / f"lanes_{HERTZ}_0_00000000_{src}{compile_kernels._EXT}"
    older = tmp_path / f"lanes_{HERTZ}_0_{env}_{'0' * 16}{compile_kernels._EXT}"
    older_sidecar = compile_kernels._sidecar(older)
    other_kernel = tmp_path / f"lanes_{HERTZ}_1_{env}_{'0' * 16}{compile_kernels._EXT}"
    for f in (path, compile_kernels._sidecar(path), other_env, older, older_sidecar, other_kernel):
        f.write_bytes(b"a module")
    compile_kernels._remove_older(path, HERTZ, False)
    assert path.exists() and compile_kernels._sidecar(path).exists()
    assert other_env.exists() and other_kernel.exists()
    assert not older.exists() and not older_sidecar.exists()


def test_the_sidecar_lists_the_types_the_module_was_compiled_for(ahead):
    path = compile_kernels.lanes_module(HERTZ, False)
    kinds = json.loads(compile_kernels._sidecar(path).read_text())
    assert kinds["hann"] == [["int"], ["array", "<f8", 1, True]]
    from pipeline.physics.lanes import kernel_of

    assert len(kinds["groups"]) == kernel_of(HERTZ, False).py_func.__code__.co_argcount
    assert kinds["groups"][0] == ["tuple", [["float"]] * 12]  # the structure


def test_numba_is_imported_only_when_a_kernel_first_runs():
    code = (
        "import sys\n"
        "import pipeline.timedomain, pipeline.robust, pipeline.physics.lanes as lanes\n"
        "from pipeline.physics import cut, jit\n"
        "import inspect\n"
        "assert str(inspect.signature(cut.criterion)) == '(mx, af, ae, ap, r1, r0)'\n"
        "import copy, pickle\n"
        "assert pickle.loads(pickle.dumps(cut.criterion)) is cut.criterion is copy.copy(cut.criterion)\n"
        "before = 'numba' in sys.modules\n"
        "placeholder = type(cut.criterion).__name__\n"
        "assert cut.criterion(1.0, 1.0, 1.0, 1.0, 1.0, 0.0) in (True, False)\n"
        "import numba\n"
        "from numba.core.registry import CPUDispatcher\n"
        "replaced = all(isinstance(f, CPUDispatcher) for f in (cut.criterion, lanes.criterion, lanes._hann,\n"
        "                                                     cut._run_cut))\n"
        "replaced = replaced and pickle.loads(pickle.dumps(lanes.criterion)) is cut.criterion\n"
        "print(before, placeholder, jit.materialized(), replaced)\n"
    )
    assert _python(code) == ["False", "Lazy", "True", "True"]


def test_the_engines_still_agree_with_numba_imported_lazily():
    """The placeholders change nothing in what numba compiles: the two engines
    give the same bits on a few cuts."""
    kw = dict(_problem(), speeds_rpm=np.array([3300.0, 5100.0, 5100.0]), chip_widths=np.array([1e-3, 2e-3, 4e-3]))
    kw.pop("early_stop")
    structure, law = kw.pop("structure"), kw.pop("law")
    a = cut.simulate_cuts(structure, law, engine="lanes", **kw)
    b = cut.simulate_cuts(structure, law, engine="scalar", **kw)
    assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


@pytest.mark.parametrize("damage", ["module", "sidecar"])
def test_a_damaged_module_or_sidecar_falls_back_to_numba(ahead, monkeypatch, tmp_path, damage):
    """A truncated module (a full disk, a killed copy) or an unreadable sidecar
    is never loaded: a warning names the file, and numba's JIT gives the results."""
    real = compile_kernels.lanes_module(HERTZ, False)
    monkeypatch.setattr(compile_kernels, "CACHE", tmp_path)
    monkeypatch.setattr(compile_kernels, "_modules", {})
    path = compile_kernels.lanes_module(HERTZ, False)
    shutil.copy(real, path)
    shutil.copy(compile_kernels._sidecar(real), compile_kernels._sidecar(path))
    if damage == "module":
        path.write_bytes(path.read_bytes()[:4096])
    else:
        compile_kernels._sidecar(path).write_text('{"groups": [')
    with pytest.warns(RuntimeWarning, match=path.name):
        assert compile_kernels.lane_kernels(HERTZ, False) is None
    with pytest.warns(RuntimeWarning):
        out = simulate(_problem(), [1.0], [4000.0])
    ref = simulate(_problem(), [1.0], [4000.0], kernels=None)
    assert all(np.array_equal(out[k], ref[k], equal_nan=True) for k in ref)


def test_a_placeholder_held_outside_the_package_is_typed_as_numbas_dispatcher():
    """Code outside pipeline/ that imported a kernel before numba was needed,
    then calls it from its own numba function once the kernels are numba's."""
    code = (
        "from pipeline.physics.cut import criterion\n"
        "from pipeline.physics import jit\n"
        "held = type(criterion).__name__\n"
        "jit.materialize()\n"
        "import numba\n"
        "@numba.njit\n"
        "def mine(a):\n"
        "    return criterion(1.0, 1.0, a, 1.0, 1.0, 0.0)\n"
        "print(held, mine(0.5), mine(2.0))\n"
    )
    assert _python(code) == ["Lazy", "True", "False"]


def test_a_cached_kernel_is_compiled_again_when_a_function_it_inlines_changes(tmp_path):
    """numba keys a cached kernel by its own file only; a kernel that inlines a
    function of another file of its package (the joint laws) must not come back
    from the cache with the old function once only that file changed."""
    pkg = tmp_path / "kernels"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "law.py").write_text(
        "from pipeline.physics.jit import njit\n"
        "@njit(cache=True)\n"
        "def force(d):\n"
        "    return 1.0 * d\n")
    (pkg / "engine.py").write_text(
        "from pipeline.physics.jit import njit\n"
        "from .law import force\n"
        "@njit(cache=True)\n"
        "def run(d):\n"
        "    return force(d) + 0.5\n")
    code = (f"import sys; sys.path.insert(0, {str(tmp_path)!r})\n"
            "from kernels.engine import run\n"
            "print(run(2.0), sum(run.stats.cache_hits.values()))\n")
    assert _python(code) == ["2.5", "0"]
    assert _python(code) == ["2.5", "1"]  # from the cache
    (pkg / "law.py").write_text((pkg / "law.py").read_text().replace("1.0 * d", "3.0 * d"))
    assert _python(code) == ["6.5", "0"]  # engine.py unchanged: numba alone would load 2.5's code
    # the files change between the import and the first compile (a pull during a long run): that run
    # computes with the code it imported, and a later process must not load it as the new files' code
    during = code.replace("print(", f"p = {str(pkg / 'law.py')!r}\n"
                          "text = open(p).read()\n"
                          "open(p, 'w').write(text.replace('3.0 * d', '5.0 * d'))\nprint(", 1)
    assert _python(during)[0] == "6.5"
    assert _python(code) == ["10.5", "0"]


def test_the_first_run_notice_looks_for_kernels_of_these_sources(tmp_path, monkeypatch):
    """cold(): no cached kernel at all, or only kernels of other sources (after
    a pull), means compiling; a kernel of these sources means not."""
    assert cut.criterion(1.0, 1.0, 1.0, 1.0, 1.0, 0.0) in (True, False)  # compiled or loaded: indexed now
    digest = compile_kernels.sources_digest(compile_kernels.PHYSICS).encode()
    ours = [f for f in compile_kernels.CACHE.glob("*.nbi") if digest in f.read_bytes()]
    assert ours and not compile_kernels.cold()
    monkeypatch.setattr(compile_kernels, "CACHE", tmp_path)
    assert compile_kernels.cold()
    tag = f"py{sys.version_info[0]}{sys.version_info[1]}"
    (tmp_path / f"old-1.{tag}.nbi").write_bytes(ours[0].read_bytes().replace(digest, b"0" * len(digest)))
    shutil.copy(ours[0], tmp_path / "other_python-1.py29.nbi")  # another interpreter's index
    lines = []
    from pipeline.run import _announce_compile

    _announce_compile(lines.append)
    assert compile_kernels.cold() and len(lines) == 1 and "compiling" in lines[0]
    shutil.copy(ours[0], tmp_path / f"ours-1.{tag}.nbi")
    _announce_compile(lines.append)
    assert not compile_kernels.cold() and len(lines) == 1


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a thread's own nice value is Linux's")
def test_the_wrappers_build_yields_the_cpu_but_the_object_files_does_not():
    """_yield_the_cpu lowers the priority of its thread and of what that thread
    starts (the C compiler), not of the thread that runs numba and LLVM."""
    import os

    before = os.getpriority(os.PRIO_PROCESS, 0)
    if before >= 10:
        pytest.skip(f"the tests run at nice {before}: 10 more is the most there is, 19")
    seen = {}

    def wrappers():
        compile_kernels._yield_the_cpu()
        seen["thread"] = os.getpriority(os.PRIO_PROCESS, 0)
        seen["child"] = subprocess.run([sys.executable, "-c", "import os; print(os.nice(0))"],
                                       capture_output=True, text=True, check=True).stdout.strip()
    t = threading.Thread(target=wrappers)
    t.start()
    t.join()
    assert seen == {"thread": before + 10, "child": str(before + 10)}
    assert os.getpriority(os.PRIO_PROCESS, 0) == before


@pytest.fixture
def compiler_checked_afresh():
    """numba.pycc remembers its check of the C compiler for the process
    (``external_compiler_works``, lru_cache): forgotten before and after a
    test that changes the compiler, so that no other test inherits its answer."""
    forget = getattr(_pycc("platform").external_compiler_works, "cache_clear", lambda: None)
    forget()
    yield
    forget()


def test_a_build_that_fails_here_is_recorded_and_not_tried_again(ahead, tmp_path, monkeypatch,
                                                                   compiler_checked_afresh):
    """No C compiler (or a read-only folder): the compiling process records why,
    later runs do not start it again for these sources, and the sweep runs
    numba's JIT. The failed build leaves no folder behind, in the cache or in
    the system's temporary folder (pycc removes its own only on success)."""
    import io
    import pickle
    import tempfile

    system_tmp = tmp_path / "system-tmp"
    system_tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(system_tmp))
    monkeypatch.setattr(compile_kernels, "CACHE", tmp_path / "cache")
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    payload = (_problem(), [0.5], [6000.0])
    assert not compile_kernels.cached("sweep", payload)
    stdin = type("Stdin", (), {"buffer": io.BytesIO(pickle.dumps({"sweep": payload}))})()
    monkeypatch.setattr(sys, "stdin", stdin)
    compile_kernels.main()  # the compiling process's work, here: it says nothing for a job it failed
    why = compile_kernels.build_failure(_problem())
    assert why and "Error" in why.split(":")[0], why
    assert compile_kernels.cached("sweep", payload)  # so no process is started for it again
    assert compile_kernels.start({"sweep": payload}).proc is None
    assert compile_kernels.lane_kernels(HERTZ, False) is None
    assert not list(tmp_path.rglob("*.so"))
    assert not list(system_tmp.iterdir())
    left = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert left and all(name.endswith(".failed") for name in left), left  # the record of why, nothing else


@pytest.mark.skipif(sys.platform == "win32", reason="gcc-like flags")
def test_pycc_s_c_sources_are_compiled_without_optimization(tmp_path, compiler_checked_afresh):
    """The module's C sources (pycc's wrappers, numba's runtime; not the
    kernel, which is LLVM's object file) go to gcc with -O0 -g0 after
    Python's own -O and -g flags, so those are the ones that count."""
    if not _c_compiler_here():
        pytest.skip("no C compiler here: nothing is compiled ahead of time")
    with compile_kernels._temporary_files_in(tmp_path):  # CC() checks the C compiler in a temporary folder
        cc = _pycc("cc").CC("flags_probe")
    if not isinstance(getattr(cc, "_extra_cflags", None), dict):
        pytest.skip("this numba's CC keeps no _extra_cflags: its C sources are compiled as numba sets them")
    compile_kernels._unoptimized_wrappers(cc)
    commands = []
    cc._toolchain._compiler.spawn = lambda cmd, **kw: commands.append(cmd)  # gcc's command lines, not run
    cc._compile_mixins(str(tmp_path))
    assert commands
    for cmd in commands:
        assert [a for a in cmd if a.startswith("-O")][-1] == "-O0", cmd
        assert [a for a in cmd if a.startswith("-g")][-1] == "-g0", cmd


def test_a_killed_builds_folder_is_removed_and_a_live_one_kept(tmp_path):
    """A build killed before its end (SIGKILL: its TemporaryDirectory is never cleaned up) left its
    ``.build-*`` folder of object files in the cache for good. The next build removes such folders:
    those whose lock (held by their builder for the whole build) is free, once older than a minute;
    one whose builder still runs, and a folder just made, are kept."""
    import os
    import subprocess
    import sys
    import time

    from pipeline import compile as aot

    dead, young, live = (tmp_path / f".build-{n}" for n in ("dead", "young", "live"))
    for folder in (dead, young, live):
        folder.mkdir()
        (folder / "kernel.o").write_bytes(b"\0" * 1000)
    old = time.time() - 3600
    for folder in (dead, live):
        os.utime(folder, (old, old))
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from filelock import FileLock; "
                               f"held = FileLock({str(live / '.lock')!r}); held.acquire(); print('held', flush=True); "
                               "time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        os.utime(live, (old, old))  # (its lock file made it young): kept for its lock alone
        assert aot.remove_dead_builds(tmp_path) == [dead]
        assert not dead.exists() and young.is_dir() and live.is_dir() and (live / "kernel.o").is_file()
    finally:
        holder.kill()
        holder.wait()
    assert aot.remove_dead_builds(tmp_path) == [live]  # its builder is gone
    assert young.is_dir()
