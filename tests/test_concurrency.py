"""Two runs on one store never lose cache updates; the store locks are safe.

- ``stage=slop feed=0.16`` and ``stage=slop feed=0.08`` run at the same time as
  two ``python -m pipeline`` processes on one fresh store root, 20 rounds with
  their start order and offset varied (the original failures: caches ending
  inconsistent, ``linearization`` covering 0..700 N while ``lobes`` covered
  0..1400 N, "cannot reshape array of size 2801 into shape (1401,)", "loads
  140..1400 N are outside the cached range 0..700 N"). Every round must end
  with both caches covering the larger feed's largest load, the same loads in
  both, both SLOP maps, and everything bit-identical to a single-process run.
- A symlink planted where a lock file goes makes the pipeline refuse, and its
  target is never written or created.
- The locks are ``filelock`` locks (no fcntl or os.kill of our own): a lock
  held through filelock is respected, and a holder killed with SIGKILL leaves
  no stale lock. (An unreachable ``cluster.address`` leaving no lock file is
  tested in tests/stages/test_timedomain.py.)
"""
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from filelock import FileLock

from pipeline import contract, store
from pipeline.run import run
from pipeline.store import StoreBusy

from .conftest import REPO, context, make_cfg, store_path

#: 10 chip widths x 26 speeds, loads every 5 N: feed 0.08 needs 0..700 N, feed 0.16 0..1400 N (each run
#: takes ~1 s after ~1.7 s of start-up, so that 20 rounds of two runs take about a minute on two cores)
GRID = ["grid.spindle_speed.step=120", "grid.chip_width.step=0.5", "lobes.df=2", "lobes.load_step=5"]
FEEDS = (0.16, 0.08)
ROUNDS = 20


def cfg_at(root, *overrides):
    return make_cfg(f"store.root={root}", *GRID, *overrides)


def quiet(cfg):
    lines = []
    return run(cfg, echo=lines.append), lines


def data_of(path: Path) -> xr.Dataset:
    return xr.open_zarr(path, consolidated=None, chunks=None).load()


def identical(a: xr.Dataset, b: xr.Dataset) -> bool:
    return sorted(a.data_vars) == sorted(b.data_vars) and all(
        a[n].reset_coords(drop=True).identical(b[n].reset_coords(drop=True)) for n in a.data_vars)


def places(root) -> dict:
    """The two caches and the two SLOP maps of the configuration, relative to its store root (the
    same in every root: cache keys and experiment folders depend on the configuration only)."""
    out = {name: store_path(cfg_at(root), name) for name in ("linearization", "lobes")}
    for feed in FEEDS:
        out[f"slop {feed:g}"] = store_path(cfg_at(root, f"feed={feed}"), "slop")
    return {name: path.relative_to(root) for name, path in out.items()}


def results(root, rel) -> dict:
    """The stores ``rel`` (name: path relative to ``root``), checked whole and loaded."""
    out = {}
    for name, path in rel.items():
        store.verify(root / path)
        out[name] = data_of(root / path)
    return out


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    """Single-process runs in both orders. The caches hold the static solutions of the loads as
    first computed: all at once when feed 0.16 comes first, or 0..700 N and then 702..1400 N
    (which differ from the former in the last bits, as allowed by tests/stages/test_slop_stage.py),
    so a concurrent round must equal one of the two, bit for bit."""
    refs = {}
    for order in (FEEDS, FEEDS[::-1]):
        root = tmp_path_factory.mktemp("reference") / "data"
        for feed in order:
            quiet(cfg_at(root, "stage=slop", f"feed={feed}"))
        rel = places(root)
        refs[order] = results(root, rel)
    return rel, refs


def cli(root, feed):
    return [sys.executable, "-m", "pipeline", f"store.root={root}", "stage=slop", f"feed={feed}", *GRID]


@pytest.mark.slow
def test_two_feeds_at_once_never_lose_cache_updates(references, tmp_path):
    rel, references = references
    top = float(next(iter(references.values()))["linearization"]["load"].max())
    assert top == 1400.0
    orders_seen = set()
    for i in range(ROUNDS):
        root = tmp_path / f"round-{i}" / "data"
        first, second = FEEDS if i % 2 == 0 else FEEDS[::-1]
        delay = 0.15 * ((i // 2) % 5)  # 0 .. 0.6 s: the second run meets the first at another stage
        procs = [subprocess.Popen(cli(root, first), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True)]
        time.sleep(delay)
        procs.append(subprocess.Popen(cli(root, second), cwd=REPO, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True))
        outs = [p.communicate(timeout=120)[0] for p in procs]
        for p, out in zip(procs, outs):
            assert p.returncode == 0, f"round {i}:\n{out}"
            assert "Traceback" not in out and not re.search(r"^error", out, re.M), out
        got = results(root, rel)  # every store present and whole
        lin, lob = got["linearization"], got["lobes"]
        # consistent caches covering both feeds: the same loads, up to the larger feed's largest
        np.testing.assert_array_equal(lin["load"].values, lob["load"].values, err_msg=f"round {i}")
        assert float(lin["load"].max()) == top, f"round {i}: caches cover 0..{float(lin['load'].max()):g} N"
        # ... and everything equal to one single-process order, bit for bit
        match = [order for order, ref in references.items() if identical(lin, ref["linearization"])]
        assert match, f"round {i}: the linearization cache equals no single-process run"
        ref = references[match[0]]
        for name, ds in got.items():
            assert identical(ds, ref[name]), f"round {i}: {name} differs from the single-process run"
        orders_seen.add(match[0])
        assert not list(root.rglob("*.tmp-*")) and not list(root.rglob("*.old-*"))
        assert contract.check(root)[1] == []
    print(f"{ROUNDS} rounds; cache histories seen: {sorted(orders_seen)}")


# ---------------------------------------------------------------------------
# symlinks where lock files go
# ---------------------------------------------------------------------------
def lock_of(kind: str, cfg) -> Path:
    ctx = context(cfg)
    if kind == "catalogue":
        return ctx.root / "catalog.json.lock"
    if kind == "experiment in use":
        return ctx.root / ".locks" / f"{ctx.experiment_id}.db"
    return Path(f"{store_path(cfg, kind)}.lock")


@pytest.mark.parametrize("kind,refusal", [
    ("linearization", StoreBusy), ("lobes", StoreBusy), ("slop", StoreBusy), ("catalogue", StoreBusy),
    ("experiment in use", StoreBusy),  # refused by name before filelock's ReadWriteLock (O_NOFOLLOW: ELOOP)
])
def test_symlink_at_a_lock_is_refused_and_its_target_untouched(tmp_path, kind, refusal):
    root = tmp_path / "data"
    cfg = cfg_at(root, "stage=slop")
    quiet(cfg)  # the store exists; the lock files are in place
    lock = lock_of(kind, cfg)
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me\n")
    for target in (victim, tmp_path / "not-there"):  # an existing file, and a dangling link
        lock.unlink(missing_ok=True)
        lock.symlink_to(target)
        with pytest.raises(refusal) as info:
            quiet(cfg)
        assert str(lock) in str(info.value)
        if refusal is StoreBusy:
            assert "symbolic link" in str(info.value)
        assert victim.read_text() == "keep me\n"
        assert not (tmp_path / "not-there").exists()
        assert lock.is_symlink()


def test_symlink_at_the_sweep_lock_is_refused_on_the_command_line(tmp_path):
    root = tmp_path / "data"
    overrides = ["stage=timedomain", "timedomain.spindle_speed.step=1500", "timedomain.chip_width.step=2.25",
                 "timedomain.chunk=2", "timedomain.dt=2e-4"]
    lock = Path(f"{store_path(cfg_at(root, *overrides), 'timedomain')}.lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me\n")
    lock.symlink_to(victim)
    proc = subprocess.run([sys.executable, "-m", "pipeline", f"store.root={root}", *GRID, *overrides], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert re.search(rf"error: {re.escape(str(lock))} is a symbolic link; refusing", proc.stderr), proc.stderr
    assert "Traceback" not in proc.stderr
    assert victim.read_text() == "keep me\n"
    assert not lock.with_suffix("").exists()  # no sweep store was started


# ---------------------------------------------------------------------------
# the locks are filelock's
# ---------------------------------------------------------------------------
def test_no_lock_code_of_our_own():
    for src in [*(REPO / "pipeline").rglob("*.py"), *(REPO / "stages").glob("*.py")]:
        text = src.read_text()
        assert not re.search(r"^\s*(import fcntl|from fcntl)", text, re.M), src
        assert "os.kill(" not in text and "os.killpg(" not in text, src


def test_a_lock_held_through_filelock_is_respected(tmp_path):
    path = tmp_path / "cache" / "x.zarr"
    path.parent.mkdir(parents=True)
    other = FileLock(f"{path}.lock", thread_local=False)
    other.acquire(timeout=0)
    try:
        with pytest.raises(StoreBusy, match="being written by another run"):
            with store.lock(path, wait=0):
                pass
        t0 = time.monotonic()
        with pytest.raises(StoreBusy, match="stayed locked"):
            with store.lock(path, wait=0.3, echo=lambda *_: None):
                pass
        assert time.monotonic() - t0 >= 0.3
    finally:
        other.release()
    with store.lock(path, wait=0):
        pass


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
    path = tmp_path / "cache" / "x.zarr"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from pipeline import store\n"
                               f"with store.lock({str(path)!r}):\n"
                               "    print('held', flush=True); time.sleep(120)"],
        cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(StoreBusy):
            with store.lock(path, wait=0):
                pass
    finally:
        holder.kill()  # SIGKILL: no release code runs
        holder.wait()
    with store.lock(path, wait=0):  # the kernel dropped the dead holder's lock
        pass
    assert not Path(f"{path}.lock").is_symlink()


# ---------------------------------------------------------------------------
# a finished sweep whose lock another run holds for a moment
# ---------------------------------------------------------------------------
SWEEP = ["timedomain.spindle_speed.step=1500", "timedomain.chip_width.step=2.25", "timedomain.chunk=2",
         "timedomain.dt=2e-4"]


def hold_briefly(path: Path, seconds: float) -> subprocess.Popen:
    """Another process holding the lock of ``path`` for ``seconds``, as a second run of the same
    configuration does while it checks the finished sweep's blocks, or while it consolidates it."""
    holder = subprocess.Popen(
        [sys.executable, "-c", "import time; from pipeline import store\n"
                               f"with store.lock({str(path)!r}):\n"
                               f"    print('held', flush=True); time.sleep({seconds})"],
        cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    return holder


def test_a_run_waits_for_another_that_only_checks_a_finished_sweep(tmp_path):
    """Two runs of one configuration: once the sweep is finished, the other run holds its lock only to check
    its blocks or to consolidate it, for a moment. The stages that read the finished sweep (the sweep stage
    itself, which finds nothing to compute, and the comparison) took its lock without waiting and refused
    "being written by another run (a time-domain sweep)", so a run whose results were all there failed."""
    root = tmp_path / "data"
    cfg = cfg_at(root, "stage=compare", *SWEEP)
    first, _ = quiet(cfg)
    sweep_path = store_path(cfg, "timedomain")
    before = data_of(store_path(cfg, "comparison"))
    for stage in ("timedomain", "compare"):
        holder = hold_briefly(sweep_path, 1.5)
        try:
            t0 = time.monotonic()
            results, lines = quiet(cfg_at(root, f"stage={stage}", *SWEEP))
            waited = time.monotonic() - t0
        finally:
            holder.kill()
            holder.wait()
        assert waited >= 1.0, f"{stage}: did not wait for the lock ({waited:.2f} s)"
        assert "0 cuts computed" in results["timedomain"].summary
    assert identical(data_of(store_path(cfg, "comparison")), before)
    # every cut done, the store not yet consolidated (the other run is about to): waited for too, and
    # this run finishes it
    from pipeline import regions

    regions.consolidate(sweep_path, complete=False)
    holder = hold_briefly(sweep_path, 1.5)
    try:
        t0 = time.monotonic()
        results, _ = quiet(cfg_at(root, "stage=timedomain", *SWEEP))
        waited = time.monotonic() - t0
    finally:
        holder.kill()
        holder.wait()
    assert waited >= 1.0 and "0 cuts computed" in results["timedomain"].summary
    assert store.root_attrs(sweep_path)["complete"] is True
    # cuts still to do: the other run is computing them, and a second sweep of the store is refused at once
    import zarr

    regions.consolidate(sweep_path, complete=False)
    zarr.open_group(str(sweep_path), mode="r+", zarr_format=3)["done"][0:2, 0:2] = False
    holder = hold_briefly(sweep_path, 30)
    try:
        t0 = time.monotonic()
        with pytest.raises(StoreBusy, match=r"being written by another run \(a time-domain sweep\)"):
            quiet(cfg_at(root, "stage=timedomain", *SWEEP))
        assert time.monotonic() - t0 < 10
    finally:
        holder.kill()
        holder.wait()


def test_a_study_run_waits_for_another_that_only_checks_the_finished_study(tmp_path):
    """The same for a study (the red-team's leftover): its store's locks were taken without waiting, so a
    rerun of a finished study failed while another run held the lock to check or finish it; a study with
    points still to do is refused at once, as a sweep is."""
    from pipeline import regions
    from pipeline.study import store_path as study_path

    root = tmp_path / "data"
    args = ["stage=study", "study=preload", "study.parameters.joint.preload.values=[80.0,140.0]",
            "robust.width_margin=0", "robust.speed_margin=0"]  # the coarse GRID resolves no margin
    first, _ = quiet(cfg_at(root, *args))
    assert first["study"].numbers["computed"] == 2
    path = study_path(context(cfg_at(root, *args)))
    holder = hold_briefly(path, 1.5)
    try:
        t0 = time.monotonic()
        again, _ = quiet(cfg_at(root, *args))
        waited = time.monotonic() - t0
    finally:
        holder.kill()
        holder.wait()
    assert waited >= 1.0, f"did not wait for the lock ({waited:.2f} s)"
    assert again["study"].numbers["computed"] == 0 and again["study"].numbers["complete"]
    # a point still to do: the other run is computing it, and a second computation is refused at once
    import zarr

    regions.consolidate(path, complete=False)
    zarr.open_group(str(path), mode="r+", zarr_format=3)["done"][0] = False
    holder = hold_briefly(path, 30)
    try:
        t0 = time.monotonic()
        with pytest.raises(StoreBusy, match=r"being written by another run \(a study\)"):
            quiet(cfg_at(root, *args))
        assert time.monotonic() - t0 < 10
    finally:
        holder.kill()
        holder.wait()
