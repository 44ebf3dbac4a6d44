"""Damaged stores are never read as good data.

Each damage users hit (a deleted chunk file, which zarr would read as the fill
value; a flipped bit in a compressed chunk; a truncated or garbage
``zarr.json``; a truncated ``feed-<h>/stages.json``) is done to a copy of an
undamaged store root, for a cache store (``linearization``, ``lobes``) and for
the sweep store (``timedomain``). Then:

- ``pipeline.load`` and the contract check (``python -m pipeline check``)
  report it, naming the store and the file;
- the next run either gives the right answer, bit-identical to an undamaged
  run (a cache is rebuilt and the run says so; a sweep's damaged blocks are
  marked not done and recomputed), or refuses with ``DamagedStore`` naming the
  store and the file, and leaves the store as it was.

Also: ``report.html`` and ``stages.json`` are written atomically.

Small grids throughout; the sweep is a plumbing grid (coarse dt) as in
tests/stages/test_timedomain.py.
"""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import pipeline
from pipeline import contract, store
from pipeline.experiment_store import gc
from pipeline.run import run
from pipeline.store import DamagedStore
from pipeline.timedomain import VARIABLES

from .conftest import REPO, SWEEP_GRID, context, make_cfg, store_path

#: the cache grid: 19 chip widths x 51 speeds, loads every 2 N (0..350 N at feed 0.04)
CACHE = ["grid.spindle_speed.step=60", "grid.chip_width.step=0.25", "lobes.df=1", "lobes.load_step=2"]
#: the small sweep grid (the last row and column of blocks smaller) at dt 2e-4 s
PLUMBING = [*SWEEP_GRID, "timedomain.dt=2e-4"]
SWEEP_VARS = [*VARIABLES, "done"]


def cfg_at(root, *overrides):
    return make_cfg(f"store.root={root}", *CACHE, *PLUMBING, *overrides)


def quiet(cfg):
    lines = []
    return run(cfg, echo=lines.append), lines


def copy_root(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


def data_of(path: Path) -> xr.Dataset:
    return xr.open_zarr(path, consolidated=None, chunks=None).load()


def assert_same_data(a: xr.Dataset, b: xr.Dataset, names=None):
    """Bit-identical values (NaN where NaN) and coordinates of the variables ``names`` (default: all)."""
    if names is None:
        assert sorted(a.data_vars) == sorted(b.data_vars)
        names = list(a.data_vars)
    for name in names:
        xr.testing.assert_identical(a[name].reset_coords(drop=True), b[name].reset_coords(drop=True))


def tree(path: Path) -> dict:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


# -- the damages ---------------------------------------------------------------
def delete(store_dir: Path, rel: str) -> str:
    (store_dir / rel).unlink()
    return rel


def flip_bit(store_dir: Path, rel: str) -> str:
    f = store_dir / rel
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x10
    f.write_bytes(bytes(data))
    return rel


def truncate(store_dir: Path, rel: str) -> str:
    f = store_dir / rel
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    return rel


def garbage(store_dir: Path, rel: str) -> str:
    f = store_dir / rel
    f.write_bytes(b"\x00\x9f not json {" + b"x" * 40)
    return rel


def plant(store_dir: Path, rel: str) -> str:
    """A chunk file where the store has none (copied from a neighbour): a chunk left at its fill
    value is never written, and one planted there would be read as data."""
    f = store_dir / rel
    assert not f.exists()
    source = next(p for p in sorted((store_dir / rel.split("/")[0] / "c").rglob("*")) if p.is_file())
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_bytes(source.read_bytes())
    return rel


DAMAGE = {"deleted chunk": delete, "flipped bit": flip_bit, "truncated zarr.json": truncate,
          "garbage zarr.json": garbage, "planted chunk": plant}


def reported(root: Path, path: Path, rel: str, kind: str, capsys, **load_args):
    """``pipeline.load`` and the contract check (its command-line entry) both name the store and the file."""
    with pytest.raises(DamagedStore) as info:
        pipeline.load(kind, root=root, **load_args)
    assert info.value.path == path and info.value.file == rel, info.value
    assert str(path) in str(info.value) and rel in str(info.value)
    capsys.readouterr()
    assert contract.main([str(root)]) == 1
    out = capsys.readouterr().out
    line = next((ln for ln in out.splitlines() if str(path) in ln), "")
    assert line and (rel in line or "marked done but damaged" in line), out


# ---------------------------------------------------------------------------
# caches: rebuilt, and the run says so
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    """``base``: a root after stage=slop feed=0.04; ``ref``: a copy of it after feed=0.03 too (no damage);
    ``fresh``: a root where only feed=0.03 ran (its linearization cache: loads 0..max of feed 0.03 at once)."""
    tmp = tmp_path_factory.mktemp("caches")
    base = tmp / "base" / "data"
    quiet(cfg_at(base, "stage=slop", "feed=0.04"))
    ref = copy_root(base, tmp / "ref" / "data")
    res, _ = quiet(cfg_at(ref, "stage=slop", "feed=0.03"))
    fresh = tmp / "fresh" / "data"
    quiet(cfg_at(fresh, "stage=slop", "feed=0.03"))
    return {"base": base, "ref": ref, "fresh": fresh, "numbers": res["slop"].numbers}


#: (store, stage, damage, file)
CACHE_CASES = [
    ("lobes", "lobes", "deleted chunk", "b_lim/c/0/0"),
    ("lobes", "lobes", "flipped bit", "b_lim/c/0/0"),
    ("lobes", "lobes", "truncated zarr.json", "zarr.json"),
    ("lobes", "lobes", "garbage zarr.json", "b_lim/zarr.json"),
    ("lobes", "lobes", "planted chunk", "b_lim/c/9/9/9"),
    ("linearization", "linearize", "deleted chunk", "stiffness/c/0/0"),
    ("linearization", "linearize", "flipped bit", "stiffness/c/0/0"),
    ("linearization", "linearize", "truncated zarr.json", "zarr.json"),
    ("linearization", "linearize", "garbage zarr.json", "load/zarr.json"),
]


@pytest.mark.parametrize("name,stage,damage,rel", CACHE_CASES,
                         ids=[f"{c[0]}-{c[2].replace(' ', '-')}" for c in CACHE_CASES])
def test_damaged_cache_is_reported_then_rebuilt_with_the_same_answer(caches, tmp_path, capsys, name, stage,
                                                                     damage, rel):
    root = copy_root(caches["base"], tmp_path / "data")
    cfg = cfg_at(root, "stage=slop", "feed=0.03")
    path = store_path(cfg, name)
    DAMAGE[damage](path, rel)
    reported(root, path, rel, name, capsys)

    res, lines = quiet(cfg)
    # the run says which store was damaged, in which file, and that it rebuilt it
    line = next(ln for ln in lines if ln.startswith(f"[{stage:>10}]"))
    assert f"{path} is damaged: {rel}" in line and "rebuilt" in line, line
    assert res[stage].numbers["reused"] == 0
    store.verify(path)  # whole again
    # the right answer: the SLOP map of an undamaged run, bit for bit, and its headline numbers
    slop = store_path(cfg, "slop")
    assert_same_data(data_of(slop), data_of(store_path(cfg_at(caches["ref"], "feed=0.03"), "slop")))
    for key in ("unstable_share", "min_b_crit_mm"):
        assert res["slop"].numbers[key] == caches["numbers"][key]
    # the rebuilt cache holds what an undamaged run computes: the lobes of the cached linearizations at
    # this run's loads, or the linearizations of this run's loads computed at once
    rebuilt = data_of(path)
    if name == "lobes":
        ref = data_of(store_path(cfg_at(caches["ref"]), name))
        assert_same_data(rebuilt, ref.sel(load=rebuilt["load"].values))
    else:
        assert_same_data(rebuilt, data_of(store_path(cfg_at(caches["fresh"]), name)))
    # and nothing is left to report
    assert contract.check(root)[1] == []
    again, lines = quiet(cfg)
    assert again[stage].numbers["computed"] == 0 and " is damaged" not in " ".join(lines)


def test_damaged_manifest_of_a_cache_is_rebuilt(caches, tmp_path):
    root = copy_root(caches["base"], tmp_path / "data")
    cfg = cfg_at(root, "stage=slop", "feed=0.03")
    path = store_path(cfg, "lobes")
    truncate(path, "manifest.json")
    res, lines = quiet(cfg)
    assert any(f"{path} is damaged: manifest.json" in ln and "rebuilt" in ln for ln in lines), lines
    store.verify(path)
    assert_same_data(data_of(store_path(cfg, "slop")), data_of(store_path(cfg_at(caches["ref"], "feed=0.03"),
                                                                          "slop")))


def with_its_manifest_entry(damage):
    """``damage``, then the store's manifest entry of the file made to match it (a chunk changed together with
    its entry, or after the store was checked): only the chunk's own CRC-32C can tell."""
    def done(store_dir: Path, rel: str) -> str:
        damage(store_dir, rel)
        man = json.loads((store_dir / "manifest.json").read_text())
        man["files"][rel] = store.manifest_entry((store_dir / rel).read_bytes())
        (store_dir / "manifest.json").write_text(json.dumps(man))
        return rel
    return done


#: (dataset, its load() arguments, chunk file, the stage that writes it)
LAZY_CASES = [("lobes", {}, "b_lim/c/0/0", "lobes"), ("slop", {"feed": 0.04}, "b_crit/c/0", "slop")]


@pytest.mark.parametrize("damage", ["flipped bit", "deleted chunk"])
@pytest.mark.parametrize("name,args,rel,stage", LAZY_CASES, ids=[c[0] for c in LAZY_CASES])
def test_a_chunk_damaged_after_a_lazy_load_is_refused_at_its_compute_naming_the_store_and_the_variable(
        caches, tmp_path, name, args, rel, stage, damage):
    """``pipeline.load`` opens lazily, after checking the store; a chunk damaged after that (a flipped bit, a
    deleted file) was found only when the notebook computed it, and zarr's codec said "Stored and computed
    checksum do not match" without naming the store (a deleted chunk read as NaN). The error at the later
    ``.load()`` names the store, the chunk file, the variable and what to do."""
    import warnings

    root = copy_root(caches["base"], tmp_path / "data")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the only experiment, not the defaults': said, and meant
        ds = pipeline.load(name, root=root, **args)
    path = store_path(cfg_at(root, f"feed={args.get('feed', 0.04)}"), name)
    DAMAGE[damage](path, rel)
    with pytest.raises(DamagedStore) as info:
        ds.load()
    assert info.value.path == path and info.value.file == rel, info.value
    text = str(info.value)
    assert str(path) in text and repr(rel.split("/")[0]) in text, text
    assert f"the next run of its stage ({stage}) computes the store again" in text, text


def test_a_chunk_changed_with_its_manifest_entry_is_named_when_a_stage_reads_it_and_rebuilt(caches, tmp_path):
    """The manifest cannot see a chunk changed together with its entry; its CRC-32C can. A stage reading
    it named ``zarr.json`` ("cannot be opened as a zarr dataset") instead of the chunk; it now names the
    chunk and the variable, and the cache is rebuilt to the right answer. ``pipeline.load`` refuses it
    likewise at the compute."""
    root = copy_root(caches["base"], tmp_path / "data")
    cfg = cfg_at(root, "stage=slop", "feed=0.03")
    path = store_path(cfg, "lobes")
    with_its_manifest_entry(flip_bit)(path, "b_lim/c/0/0")
    store.verify(path)  # the manifest holds
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        lazy = pipeline.load("lobes", root=root)
    with pytest.raises(DamagedStore, match="b_lim/c/0/0: chunk .* of the variable 'b_lim'"):
        lazy.b_lim.values
    res, lines = quiet(cfg)
    line = next(ln for ln in lines if ln.startswith(f"[{'lobes':>10}]"))
    assert f"{path} is damaged: b_lim/c/0/0" in line and "'b_lim'" in line and "rebuilt" in line, line
    assert_same_data(data_of(store_path(cfg, "slop")), data_of(store_path(cfg_at(caches["ref"], "feed=0.03"),
                                                                          "slop")))


def test_truncated_stages_log_of_a_cache_run_is_started_afresh(caches, tmp_path):
    """A truncated ``feed-<h>/stages.json`` no longer fails every later run of that feed."""
    root = copy_root(caches["base"], tmp_path / "data")
    cfg = cfg_at(root, "stage=slop", "feed=0.04")
    log = context(cfg).feed_dir() / "stages.json"
    truncate(log.parent, log.name)
    res, lines = quiet(cfg)
    assert any("stages.json" in ln and "started afresh" in ln for ln in lines), lines
    entries = json.loads(log.read_text())
    assert {"linearize", "lobes", "slop"} <= set(entries)
    assert entries["slop"]["key"] == context(cfg).key("slop")
    assert res["slop"].numbers["computed"] == 0  # the stores themselves were whole
    assert (log.parent / "report.html").is_file()
    assert contract.check(root)[1] == []


def test_report_and_stages_log_are_written_atomically(caches, tmp_path, monkeypatch):
    root = copy_root(caches["base"], tmp_path / "data")
    cfg = cfg_at(root, "stage=slop", "feed=0.04")
    feed_dir = context(cfg).feed_dir()
    finals = {"report.html", "stages.json"}
    through = []
    real_write_text = store.write_text

    def spy(path, text):
        through.append(Path(path).name)
        return real_write_text(path, text)

    def direct(self, *args, **kwargs):
        assert self.name not in finals, f"{self} written in place"
        return real_path_write(self, *args, **kwargs)

    real_path_write = Path.write_text
    monkeypatch.setattr(store, "write_text", spy)
    monkeypatch.setattr(Path, "write_text", direct)
    quiet(cfg)
    assert finals <= set(through)

    # a writer that dies before its rename leaves the old files whole
    before = {n: (feed_dir / n).read_bytes() for n in finals}
    real_replace = os.replace

    def dies(src, dst, *args, **kwargs):
        if Path(dst).name in finals:
            raise OSError("no space left on device")
        return real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", dies)
    with pytest.raises(OSError, match="no space left"):
        quiet(cfg)
    assert {n: (feed_dir / n).read_bytes() for n in finals} == before
    json.loads(before["stages.json"])


# ---------------------------------------------------------------------------
# the sweep: damaged blocks recomputed, damaged metadata refused
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    """``base``: a root after stage=timedomain (complete); ``ref``: a copy after stage=compare too."""
    tmp = tmp_path_factory.mktemp("sweeps")
    base = tmp / "base" / "data"
    quiet(cfg_at(base, "stage=timedomain"))
    ref = copy_root(base, tmp / "ref" / "data")
    res, _ = quiet(cfg_at(ref, "stage=compare"))
    return {"base": base, "ref": ref, "agreement": res["compare"].numbers["agreement"]}


def sweep_of(root) -> Path:
    return store_path(cfg_at(root), "timedomain")


#: (damage, file, cuts in its block): block (1, 1) has 4 x 4 cuts, block (2, 2) 2 x 3, block (0, 2) 4 x 3
BLOCK_CASES = [
    ("deleted chunk", "stable/c/1/1", 16),
    ("deleted chunk", "max_deflection/c/2/2", 6),
    ("flipped bit", "amplitude/c/2/2", 6),
    ("flipped bit", "done/c/0/2", 12),
    ("deleted chunk", "done/c/1/1", 16),  # a finished sweep: a block not done lost its chunk
]


@pytest.mark.parametrize("damage,rel,cuts", BLOCK_CASES,
                         ids=[f"{c[0].replace(' ', '-')}-{c[1].split('/')[0]}" for c in BLOCK_CASES])
def test_damaged_sweep_block_is_reported_then_recomputed(sweeps, tmp_path, capsys, damage, rel, cuts):
    root = copy_root(sweeps["base"], tmp_path / "data")
    path = sweep_of(root)
    DAMAGE[damage](path, rel)
    reported(root, path, rel, "timedomain", capsys, feed=0.04)

    res, lines = quiet(cfg_at(root, "stage=timedomain"))
    td = res["timedomain"]
    assert "damaged block(s)" in td.summary and rel.split("/")[0] in td.summary, td.summary
    assert "marked not done and recomputed" in td.summary
    assert (td.numbers["computed"], td.numbers["already_done"]) == (cuts, 110 - cuts)
    assert td.numbers["complete"]
    # the right answer: the undamaged sweep, bit for bit
    assert_same_data(data_of(path), data_of(sweep_of(sweeps["base"])), SWEEP_VARS)
    store.verify(path)
    assert contract.check(root)[1] == []


def test_deleted_stable_chunk_no_longer_changes_the_agreement(sweeps, tmp_path):
    """The issue's case: one deleted chunk of ``stable`` left those cuts "already done" and the
    comparison used the fill value (False: unstable) there."""
    root = copy_root(sweeps["base"], tmp_path / "data")
    delete(sweep_of(root), "stable/c/0/0")
    res, _ = quiet(cfg_at(root, "stage=compare"))
    assert res["timedomain"].numbers["computed"] == 16
    assert res["compare"].numbers["agreement"] == sweeps["agreement"]
    cmp_path = store_path(cfg_at(root), "comparison")
    assert_same_data(data_of(cmp_path), data_of(store_path(cfg_at(sweeps["ref"]), "comparison")))


@pytest.mark.parametrize("damage,rel", [("deleted chunk", "stable/c/1/1"), ("deleted chunk", "done/c/0/0"),
                                        ("flipped bit", "amplitude/c/2/2")])
def test_a_sweep_chunk_damaged_after_a_lazy_load_is_refused_at_its_compute(sweeps, tmp_path, damage, rel):
    """A sweep store's manifest lists no data chunk, so ``store.open_zarr`` expected none: a chunk of a
    finished block deleted after ``pipeline.load`` (lazy) read as the fill value at the later ``.load()``
    (``stable`` False: 16 cuts turned unstable, silently), against README's "a chunk deleted meanwhile is
    never read as the fill value". The chunks of the blocks marked done are expected, as the sweep's own
    check expects them."""
    import warnings

    root = copy_root(sweeps["base"], tmp_path / "data")
    path = sweep_of(root)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the only experiment, not the defaults'
        ds = pipeline.load("timedomain", root=root, feed=0.04)
    DAMAGE[damage](path, rel)
    with pytest.raises(DamagedStore) as info:
        ds.load()
    assert info.value.path == path and info.value.file == rel, info.value
    assert f"the variable {rel.split('/')[0]!r}" in str(info.value)


#: metadata and coordinates of the sweep: not recomputable block by block, so refused
META_CASES = [
    ("truncated zarr.json", "zarr.json"),
    ("garbage zarr.json", "stable/zarr.json"),
    ("deleted chunk", "spindle_speed/c/0"),  # a coordinate: zarr would read NaN speeds
    ("flipped bit", "chip_width/c/0"),
    ("truncated zarr.json", "manifest.json"),
]


@pytest.mark.parametrize("damage,rel", META_CASES, ids=[f"{c[0].replace(' ', '-')}-{c[1]}" for c in META_CASES])
def test_damaged_sweep_metadata_is_refused_naming_the_store_and_the_file(sweeps, tmp_path, capsys, damage, rel):
    root = copy_root(sweeps["base"], tmp_path / "data")
    path = sweep_of(root)
    DAMAGE[damage](path, rel)
    reported(root, path, rel, "timedomain", capsys, feed=0.04)
    before = tree(path)
    with pytest.raises(DamagedStore) as info:
        quiet(cfg_at(root, "stage=timedomain"))
    assert info.value.path == path and info.value.file == rel
    assert str(path) in str(info.value) and rel in str(info.value)
    assert tree(path) == before  # refused: nothing changed
    # the comparison refuses it too, rather than reading fill values
    with pytest.raises(DamagedStore, match=rel.replace(".", r"\.")):
        quiet(cfg_at(root, "stage=compare"))


def test_command_line_refuses_a_truncated_sweep_zarr_json_without_a_traceback(sweeps, tmp_path):
    root = copy_root(sweeps["base"], tmp_path / "data")
    path = sweep_of(root)
    truncate(path, "zarr.json")
    proc = subprocess.run([sys.executable, "-m", "pipeline", "stage=timedomain", f"store.root={root}", *CACHE,
                           *PLUMBING], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert f"error: {path} is damaged: zarr.json" in proc.stderr
    assert "Traceback" not in proc.stderr and "JSONDecodeError" not in proc.stderr
    check = subprocess.run([sys.executable, "-m", "pipeline", "check", str(root)], cwd=REPO, capture_output=True,
                           text=True, timeout=60)
    assert check.returncode == 1 and f"{path} is damaged: zarr.json" in check.stdout, check.stdout


def test_truncated_stages_log_of_a_sweep_run_is_started_afresh(sweeps, tmp_path):
    root = copy_root(sweeps["base"], tmp_path / "data")
    cfg = cfg_at(root, "stage=timedomain")
    log = context(cfg).feed_dir() / "stages.json"
    truncate(log.parent, log.name)
    res, lines = quiet(cfg)
    assert any("stages.json" in ln and "started afresh" in ln for ln in lines), lines
    assert res["timedomain"].numbers["computed"] == 0 and res["timedomain"].numbers["complete"]
    entries = json.loads(log.read_text())
    assert entries["timedomain"]["key"] == context(cfg).key("timedomain")
    assert_same_data(data_of(sweep_of(root)), data_of(sweep_of(sweeps["base"])), SWEEP_VARS)


def test_undamaged_sweep_loads_and_checks_clean(sweeps):
    """The checks above do not cry wolf: the undamaged stores verify and load."""
    root = sweeps["ref"]
    ds = pipeline.load("timedomain", feed=0.04, root=root)
    assert bool(ds.done.all()) and np.isfinite(ds.spindle_speed.values).all()
    assert contract.check(root)[1] == []
    man = store.read_manifest(sweep_of(root))
    assert man.get("sweep") is True and "spindle_speed/c/0" in man["files"]  # kept by finish


# ---------------------------------------------------------------------------
# permissions: what is written atomically is readable as a plain open() makes it
# ---------------------------------------------------------------------------
@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(old)


@pytest.mark.skipif(os.name != "posix", reason="POSIX file modes")
def test_atomically_written_files_get_the_mode_of_a_plain_open(tmp_path, umask_022):
    """``write_text`` and ``write_atomic`` used to create through ``mkstemp`` /
    ``mkdtemp`` (0600 / 0700, kept by the rename): report.html, slop.csv,
    stages.json, catalog.json, every store's manifest.json and the store itself
    were unreadable to the others sharing a store root."""
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert plain.stat().st_mode & 0o777 == 0o644
    for name, text in (("report.html", "<html></html>"), ("stages.json", "{}"), ("slop.csv", b"a,b\n")):
        path = store.write_text(tmp_path / "feed-0.04" / name, text)
        assert path.stat().st_mode & 0o777 == 0o644, name
    # replacing an existing file: the new one has the same mode
    path = store.write_text(tmp_path / "feed-0.04" / "stages.json", '{"slop": {}}')
    assert path.stat().st_mode & 0o777 == 0o644 and json.loads(path.read_text()) == {"slop": {}}
    # a whole store: its folder as mkdir makes it, its files (manifest.json, zarr.json, chunks) as open()
    ds = xr.Dataset({"b": store.variable(("n",), np.arange(3.0), "mm", "b")},
                    coords={"n": store.variable(("n",), np.arange(3), "rpm", "n")})
    target = tmp_path / "feed-0.04" / "slop.zarr"
    with store.lock(target):
        store.write_atomic(ds, target)
        store.write_atomic(ds, target)  # replacing an old one too
    assert target.stat().st_mode & 0o777 == 0o755
    for p in [target, *target.rglob("*")]:
        assert p.stat().st_mode & 0o777 == (0o755 if p.is_dir() else 0o644), p
    assert {"manifest.json", "zarr.json"} <= {p.name for p in target.iterdir()}
    # no temporary is left, and the umask is followed, not a fixed mode
    assert not list(tmp_path.rglob("*.tmp-*"))
    os.umask(0o077)
    assert store.write_text(tmp_path / "private.json", "{}").stat().st_mode & 0o777 == 0o600
    assert store.fresh_dir(tmp_path / "private.zarr", "tmp").stat().st_mode & 0o777 == 0o700


@pytest.mark.skipif(os.name != "posix", reason="POSIX file modes")
def test_a_store_root_written_under_umask_022_is_readable_by_others(tmp_path, umask_022):
    """A whole run (stage=slop): every file and folder it leaves is readable by
    others (but the experiments' in-use locks, ``.locks/<id>.db``: filelock's
    ReadWriteLock creates its SQLite file 0600, outside the store's writers)."""
    root = tmp_path / "data"
    quiet(cfg_at(root, "stage=slop", "feed=0.04"))
    names = set()
    for p in [root, *root.rglob("*")]:
        if p.parent.name == ".locks" and p.suffix == ".db":
            continue
        names.add(p.name)
        want = 0o055 if p.is_dir() else 0o044
        assert p.stat().st_mode & want == want, f"{p}: mode {p.stat().st_mode & 0o777:o}"
    assert {"report.html", "slop.csv", "stages.json", "catalog.json", "experiment.json", "manifest.json",
            "zarr.json", "slop.zarr"} <= names


def test_a_finished_sweep_with_a_block_a_reader_marked_not_done_is_damaged(sweeps, tmp_path, capsys):
    """A reader that finds a damaged block marks it not done (``state(repair=True)``, what the
    comparison does); the store still says complete, so that block is damage for ``load`` and
    the check until its stage recomputes it, not a finished store with holes."""
    root = copy_root(sweeps["base"], tmp_path / "data")
    path = sweep_of(root)
    flip_bit(path, "amplitude/c/1/1")
    from pipeline.sweep import state
    from pipeline.timedomain import VARIABLES

    assert state(path, VARIABLES).damaged  # found and repaired: block (1, 1) now reads not done
    reported(root, path, "done/c/1/1", "timedomain", capsys, feed=0.04)
    res, _ = quiet(cfg_at(root, "stage=timedomain"))
    td = res["timedomain"]
    assert td.numbers["computed"] == 16 and "damaged block(s)" in td.summary
    assert_same_data(data_of(path), data_of(sweep_of(sweeps["base"])), SWEEP_VARS)
    assert contract.check(root)[1] == []


def _to_zarr_files(ds) -> dict:
    """The files xarray's own ``to_zarr`` writes for ``ds`` (what ``store.encode`` must give)."""
    from zarr.storage import MemoryStore

    ds = ds.copy(deep=False)
    for var in ds.variables.values():
        var.encoding = {}
    held = {}
    ds.to_zarr(MemoryStore(held), mode="w", zarr_format=3, consolidated=True,
               encoding=store.checksummed_encoding(ds))
    return {key: buf.to_bytes() for key, buf in held.items()}


def _synthetic() -> xr.Dataset:
    """What the stores hold, and more: floats with NaN, booleans, int64, a 3-D array, a scalar
    coordinate and a non-dimension coordinate along one dim, numpy values in the attributes."""
    rng = np.random.default_rng(7)
    a = rng.normal(size=(3, 40, 17))
    a[0, 2, 3] = np.nan
    return xr.Dataset(
        {"b_lim": (("branch", "load", "spindle_speed"), a, {"units": "mm", "long_name": "limit"}),
         "stable": (("load", "spindle_speed"), a[0] > 0, {"units": "1", "long_name": "verdict"}),
         "lobe_number": (("load", "spindle_speed"), rng.integers(-1, 9, size=(40, 17)),
                         {"units": "1", "long_name": "lobe", "levels": np.arange(3)})},
        coords={"branch": [0, 1, 2], "load": np.linspace(0, 78, 40), "spindle_speed": np.arange(17.0) * 12 + 3000,
                "feed": ((), 0.04, {"units": "mm/rev", "long_name": "feed"}),
                "speed_hz": ("spindle_speed", (np.arange(17.0) * 12 + 3000) / 60, {"units": "Hz", "long_name": "f"})},
        attrs={"stage": "test", "format": np.int64(2), "headline": '{"a": 1}', "share": np.float64(0.25)})


def test_encode_writes_the_bytes_of_xarrays_to_zarr_for_every_store_written_whole(sweeps, tmp_path):
    """``store.encode`` (xarray's encoding, zarr's arrays written concurrently: half the time of
    ``to_zarr``) gives, file for file, the bytes xarray's ``to_zarr`` writes: for each kind of store
    the pipeline writes whole (linearization, lobes, SLOP map, comparison), for a synthetic dataset
    with every dtype and kind of coordinate they use, and for one with a string variable (which
    ``to_zarr`` itself writes). What is read back is the dataset written."""
    kinds = {}
    for path in sorted(Path(sweeps["ref"]).rglob("*.zarr")):
        man = store.read_manifest(path)
        if not store._is_sweep(man):
            kinds[path.name.split(".")[0] if "cache" not in path.parts else path.parent.name] = path
    assert {"linearization", "lobes", "slop", "comparison"} <= set(kinds), kinds
    datasets = {name: data_of(path) for name, path in kinds.items()}
    datasets["synthetic"] = _synthetic()
    datasets["with a string variable"] = _synthetic().assign(label=("branch", np.array(["a", "bb", "c"])))
    from zarr.storage import MemoryStore

    for name, ds in datasets.items():
        files = store.encode(ds)
        assert files == _to_zarr_files(ds), name
        plain = ds.copy(deep=False)
        for var in plain.variables.values():
            var.encoding = {}
        concurrent = store._encode_concurrently(plain, store.checksummed_encoding(plain), MemoryStore({}))
        assert concurrent is (name != "with a string variable"), name  # the path compared is the fast one
        out = tmp_path / f"encoded-{name.replace(' ', '-')}"
        for rel, data in files.items():
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            (out / rel).write_bytes(data)
        xr.testing.assert_identical(xr.open_zarr(out, consolidated=True).load(), ds.load())


def test_a_template_holds_the_bytes_of_xarrays_to_zarr(tmp_path):
    """A sweep's and a study's template (``regions.write_template``, through ``store.encode``
    with the template's chunks and fill values, unconsolidated; the data variables, at their fill
    values, have no chunk to write) are, file for file, what ``to_zarr`` writes with the same
    encoding; and a template whose data is not all fill values has its chunks written too."""
    from zarr.storage import MemoryStore

    from pipeline import regions, sweep
    from pipeline.timedomain import VARIABLES

    chip, speed = np.round(0.5 + 0.25 * np.arange(7), 10), np.round(3000.0 + 500 * np.arange(5), 10)
    sweep_ds = sweep.template(VARIABLES, chip, speed).assign_attrs(stage="timedomain", chunk=4)
    study_ds = xr.Dataset({"done": (("point",), np.zeros(6, bool), {"units": "1", "long_name": "done"}),
                           "b_lim": (("point",), np.full(6, np.nan), {"units": "mm", "long_name": "b"}),
                           "n": (("point",), np.full(6, -1, dtype=np.int64), {"units": "1", "long_name": "n"}),
                           "given": (("point",), np.arange(6.0), {"units": "N", "long_name": "not a fill"})},
                          coords={"point": ("point", np.arange(6), {"units": "1", "long_name": "point"})})
    for ds, chunks in ((sweep_ds, {name: (4, 4) for name in sweep_ds.data_vars}),
                       (study_ds, {name: (4,) for name in study_ds.data_vars})):
        enc = store.checksummed_encoding(ds)
        for name, extra in regions.template_encoding(ds, chunks).items():
            enc[name] = {**enc.get(name, {}), **extra}
        held = {}
        store._unencoded(ds).to_zarr(MemoryStore(held), mode="w", zarr_format=3, consolidated=False,
                                     encoding=enc)
        expected = {key: buf.to_bytes() for key, buf in held.items()}
        path = tmp_path / f"{len(chunks)}.zarr"
        regions.write_template(ds, path, chunks)
        written = {p.relative_to(path).as_posix(): p.read_bytes() for p in path.rglob("*")
                   if p.is_file() and p.name != store.MANIFEST}
        assert written == expected
        assert store.read_manifest(path)["files"] == store.manifest_entries(path)
    assert "given/c/0" in written and not any(k.startswith("b_lim/c") for k in written)


@pytest.mark.parametrize("which", ["timedomain, per feed", "robust, flags, per feed", "timedomain, no feed"])
def test_a_sweep_template_made_without_xarray_holds_the_bytes_of_the_xarray_one(tmp_path, which):
    """``sweep.template_files`` (what a sweep starts on, without importing
    xarray) writes, file for file and with the same manifest, what
    ``write_template`` writes for the xarray template with the same
    attributes, flags and feed coordinate: the conventions it repeats
    (``coordinates``, ``_FillValue``, fill values, chunks, codecs) are
    xarray's own."""
    from pipeline import robust, sweep
    from pipeline.context import FEED

    chip, speed = np.round(0.5 + 0.25 * np.arange(7), 10), np.round(3000.0 + 500 * np.arange(5), 10)
    variables, flags = (robust.VARIABLES, robust.FLAGS) if which.startswith("robust") else (VARIABLES, None)
    feed = None if "no feed" in which else 0.16
    attrs = {"dt": 5e-5, "dt_units": "s", "r1": 1.5, "complete": False, "chunk": 4, "config": "feed: 0.16\n",
             "revolutions": np.int64(60), "rho": np.float64(1e-3), "band": np.array([0.5, 2.0]),
             "format": 2, "input": json.dumps({"a": [1, 2]}), "experiment": "abc", "flag": True,
             **({"feed": feed, "feed_units": "mm/rev"} if feed is not None else {})}
    ds = sweep.template(variables, chip, speed)
    ds.attrs.update(attrs)
    for name, (values, meanings) in (flags or {}).items():
        ds[name].attrs.update({"flag_values": values, "flag_meanings": meanings})
    if feed is not None:
        ds = ds.assign_coords(feed=store.variable((), feed, *FEED))
    sweep.write_template(ds, tmp_path / "xarray.zarr", 4)
    sweep.write_files(sweep.template_files(variables, chip, speed, 4, attrs=attrs, flags=flags, feed=feed),
                      tmp_path / "direct.zarr")

    def files(path):
        return {p.relative_to(path).as_posix(): p.read_bytes() for p in path.rglob("*") if p.is_file()}
    expected, written = files(tmp_path / "xarray.zarr"), files(tmp_path / "direct.zarr")
    assert sorted(written) == sorted(expected)
    for rel in expected:
        assert written[rel] == expected[rel], rel
    assert "feed/zarr.json" in written if feed is not None else "feed/zarr.json" not in written


def test_a_sweep_starts_without_importing_xarray(tmp_path):
    """The template a sweep writes before its first task needs neither xarray
    nor dask.array (their import is most of a warm sweep's start)."""
    code = (
        "import sys, numpy as np\n"
        "from pipeline import sweep\n"
        "from pipeline.timedomain import VARIABLES\n"
        f"sweep.write_files(sweep.template_files(VARIABLES, np.arange(1.0, 3.0), np.arange(3000.0, 3003.0), 4, "
        f"attrs={{'a': 1}}, feed=0.04), {str(tmp_path / 't.zarr')!r})\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('xarray', 'pandas', 'dask')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert out.stdout.strip() == "[]", out.stdout
    assert xr.open_zarr(tmp_path / "t.zarr", consolidated=False).feed.attrs["units"] == "mm/rev"


def test_a_whole_sweep_process_imports_no_xarray_pandas_dask_array_or_scipy(tmp_path):
    """``python -m pipeline stage=timedomain`` into a fresh store, from its start
    to its exit (the template, the tasks, the writes, the consolidation, the
    report and the index): none of xarray, pandas, dask.array or scipy is
    imported, and the store reads back whole (docs/speed.md: their imports
    were most of a warm sweep's start). The names are taken at exit, by an
    atexit handler, as the run's own ``_leave`` runs them. (Where the sweep's
    kernel cannot be compiled ahead of time, no C compiler, numba's JIT is
    imported instead, and numba imports scipy: then scipy is allowed.)"""
    root = tmp_path / "data"
    code = ("import atexit, runpy, sys\n"
            "def heavy():\n"
            "    names = ('xarray', 'pandas', 'dask.array') + (() if 'numba' in sys.modules else ('scipy',))\n"
            "    return sorted(m for m in sys.modules if m in names or m.startswith(tuple(n + '.' for n in names)))\n"
            "atexit.register(lambda: print('imported:', heavy()))\n"
            "sys.argv = ['pipeline'] + sys.argv[1:]\n"
            "runpy.run_module('pipeline', run_name='__main__', alter_sys=True)\n")
    proc = subprocess.run([sys.executable, "-c", code, "stage=timedomain", f"store.root={root}", *PLUMBING],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "imported: []" in proc.stdout, proc.stdout
    assert "110 cuts computed" in proc.stdout, proc.stdout
    assert contract.check(root)[1] == []


@pytest.mark.parametrize("case", ["-0.0 at fill 0.0", "int coordinate 0", "float coordinate all NaN",
                                  "bool all False", "int at fill -1", "NaN, write_empty_chunks in zarr's config",
                                  "NaN, write_empty_chunks in the encoding"])
def test_encode_leaves_out_only_the_chunks_zarr_does_not_write(case):
    """``encode`` skips writing a variable that is its fill value throughout only where zarr itself
    would write no chunk: by zarr's comparison (-0.0 is not the fill value 0.0; NaN is NaN) and its
    ``write_empty_chunks``, from the encoding or from zarr's configuration: the bytes are
    ``to_zarr``'s."""
    import contextlib

    import zarr
    from zarr.storage import MemoryStore

    nan3 = xr.Dataset({"x": ("a", np.full(3, np.nan))})
    ds, extra = {
        "-0.0 at fill 0.0": (xr.Dataset({"x": ("a", np.array([-0.0, -0.0]))}), {"x": {"fill_value": 0.0}}),
        "int coordinate 0": (xr.Dataset({"x": ("a", [1.0])}, coords={"a": ("a", np.array([0]))}), {}),
        "float coordinate all NaN": (xr.Dataset({"x": ("a", [1.0, 2.0])}, coords={"c": ("a", [np.nan] * 2)}), {}),
        "bool all False": (xr.Dataset({"x": ("a", np.zeros(3, bool))}), {}),
        "int at fill -1": (xr.Dataset({"x": ("a", np.full(3, -1))}), {"x": {"fill_value": -1}}),
        "NaN, write_empty_chunks in zarr's config": (nan3, {}),
        "NaN, write_empty_chunks in the encoding": (nan3, {"x": {"write_empty_chunks": True}}),
    }[case]
    setting = (zarr.config.set({"array.write_empty_chunks": True}) if "zarr's config" in case
               else contextlib.nullcontext())
    with setting:
        ours = store.encode(ds, extra, consolidated=False)
        enc = store.checksummed_encoding(ds)
        for name, more in extra.items():
            enc[name] = {**enc.get(name, {}), **more}
        held = {}
        store._unencoded(ds).to_zarr(MemoryStore(held), mode="w", zarr_format=3, consolidated=False, encoding=enc)
    assert ours == {key: buf.to_bytes() for key, buf in held.items()}


def test_the_region_writer_writes_the_chunk_files_zarr_writes(tmp_path):
    """``RegionWriter`` has zarr encode a region's chunks in memory and writes the files itself:
    file for file the bytes zarr writes into the store (every chunk, also one at the fill value,
    a variable with a trailing dim, the ``done`` chunk), and nothing else changes in the store."""
    import shutil

    import zarr

    from pipeline import regions

    ds = xr.Dataset({"done": (("a", "b"), np.zeros((6, 5), bool), {"units": "1", "long_name": "done"}),
                     "x": (("a", "b"), np.full((6, 5), np.nan), {"units": "m", "long_name": "x"}),
                     "n": (("a", "b"), np.full((6, 5), -1, dtype=np.int64), {"units": "1", "long_name": "n"}),
                     "f": (("a", "b", "k"), np.full((6, 5, 3), np.nan), {"units": "Hz", "long_name": "f"})},
                    coords={"a": ("a", np.arange(6.0), {"units": "mm", "long_name": "a"}),
                            "b": ("b", np.arange(5.0), {"units": "rpm", "long_name": "b"})})
    ours, theirs = tmp_path / "ours.zarr", tmp_path / "theirs.zarr"
    regions.write_template(ds, ours, {"done": (4, 4), "x": (4, 4), "n": (4, 4), "f": (4, 4, 3)})
    shutil.copytree(ours, theirs)
    rng = np.random.default_rng(3)
    writer = regions.RegionWriter(ours, ["x", "n", "f"])
    group = zarr.open_group(str(theirs), mode="r+", zarr_format=3)
    direct = {name: group[name].with_config({"write_empty_chunks": True}) for name in ("x", "n", "f", "done")}
    for k, region in enumerate(regions.regions((6, 5), (4, 4))):
        shape = tuple(s.stop - s.start for s in region)
        res = {"x": np.full(shape, np.nan) if k == 1 else rng.random(shape),  # one chunk at the fill value
               "n": rng.integers(0, 9, shape), "f": rng.random((*shape, 3))}
        writer.write(res, region)
        for name in ("x", "n", "f"):
            direct[name][region] = res[name]
        direct["done"][region] = np.ones(shape, bool)
    files = {p.relative_to(theirs).as_posix(): p.read_bytes() for p in theirs.rglob("*") if p.is_file()}
    assert {p.relative_to(ours).as_posix(): p.read_bytes() for p in ours.rglob("*") if p.is_file()} == files
    assert "x/c/0/1" in files and len([k for k in files if k.startswith("f/c/")]) == 4
    assert not writer.held.keys() - writer.metadata  # nothing kept in memory after a write


def _line_store(tmp_path, n: int, names=("x",)):
    """A store written by regions along one dim of ``n`` cells in chunks of 4: ``done`` and float
    variables ``names`` at NaN; (its path, a RegionWriter of it)."""
    from pipeline import regions

    ds = xr.Dataset({"done": (("a",), np.zeros(n, bool), {"units": "1", "long_name": "done"}),
                     **{name: (("a",), np.full(n, np.nan), {"units": "m", "long_name": name}) for name in names}},
                    coords={"a": ("a", np.arange(float(n)), {"units": "mm", "long_name": "a"})})
    path = tmp_path / "s.zarr"
    regions.write_template(ds, path, {name: (4,) for name in ("done", *names)})
    return path, regions.RegionWriter(path, list(names))


def test_the_region_writer_refuses_a_region_that_is_not_one_whole_chunk(tmp_path):
    """A region is encoded from its own values alone: one that is not exactly one chunk (part of
    one, or two) would overwrite its neighbours with fill values, and is refused, writing nothing."""
    from pipeline import regions

    path, writer = _line_store(tmp_path, 10)
    before = sorted(p.relative_to(path).as_posix() for p in path.rglob("*"))
    for region in ((slice(0, 2),), (slice(0, 8),), (slice(2, 6),), (slice(8, 9),)):
        n = region[0].stop - region[0].start
        with pytest.raises(ValueError, match="not one chunk"):
            writer.write({"x": np.ones(n)}, region)
    assert sorted(p.relative_to(path).as_posix() for p in path.rglob("*")) == before
    writer.write({"x": np.ones(2)}, (slice(8, 10),))  # the last, shorter chunk is whole
    assert regions.state(path, ["x"], repair=False).done.tolist() == [False] * 8 + [True] * 2


def test_the_region_writer_writes_the_done_chunk_after_every_data_chunk(tmp_path, monkeypatch):
    """A cell is never marked done without its data: of a region's files, the ``done`` chunk is
    written last."""
    from pipeline import regions

    path, writer = _line_store(tmp_path, 8, ("z", "x", "y"))
    real, order = regions.write_text, []
    monkeypatch.setattr(regions, "write_text", lambda target, data, **kw: (order.append(target), real(target, data, **kw))[1])
    for region in ((slice(4, 8),), (slice(0, 4),)):
        order.clear()
        writer.write({name: np.arange(4.0) for name in ("x", "y", "z")}, region)
        rel = [p.relative_to(path).as_posix() for p in order]
        assert len(rel) == 4 and rel[-1] == f"done/c/{region[0].start // 4}", rel


def test_a_region_write_that_failed_leaves_nothing_for_the_next_one(tmp_path, monkeypatch):
    """A region whose files could not all be written (here: its first file fails) is not done, and
    what zarr had encoded for it (its done chunk) is not written with the next region."""
    from pipeline import regions

    path, writer = _line_store(tmp_path, 8)
    real, calls = regions.write_text, []

    def failing(target, data, **kw):
        calls.append(target)
        if len(calls) == 1:
            raise OSError("disk full")
        return real(target, data, **kw)

    monkeypatch.setattr(regions, "write_text", failing)
    with pytest.raises(OSError):
        writer.write({"x": np.arange(4.0)}, (slice(0, 4),))
    monkeypatch.setattr(regions, "write_text", real)
    writer.write({"x": np.arange(4.0) + 10}, (slice(4, 8),))
    assert not (path / "done" / "c" / "0").exists()  # the failed region is not done
    st = regions.state(path, ["x"], repair=False)
    assert st.done.tolist() == [False] * 4 + [True] * 4
    assert sorted(p.relative_to(path).as_posix() for p in path.rglob("c/*")) == ["a/c/0", "done/c/1", "x/c/1"]


@pytest.mark.parametrize("whole_read", [True, False])
def test_a_damaged_block_is_found_whether_its_variable_is_read_whole_or_by_region(sweeps, tmp_path, monkeypatch,
                                                                                   whole_read):
    """``regions.state`` reads a small variable whole once, a large one (above
    ``WHOLE_READ_BYTES``: a big study's) region by region: either way the damaged block, and only
    it, comes back not done."""
    from pipeline import regions
    from pipeline.timedomain import VARIABLES

    if not whole_read:
        monkeypatch.setattr(regions, "WHOLE_READ_BYTES", 0)
    root = copy_root(sweeps["base"], tmp_path / "data")
    path = sweep_of(root)
    flip_bit(path, "amplitude/c/1/2")
    st = regions.state(path, VARIABLES, repair=False)
    assert [(tuple(s.start for s in region), names) for region, names in st.damaged] == [((4, 8), ["amplitude"])]
    assert st.damaged_file() == "amplitude/c/1/2"
    assert not st.done[4:8, 8:11].any() and st.done.sum() == st.done.size - 4 * 3


def test_a_study_store_gets_the_mode_of_a_plain_mkdir(tmp_path, umask_022):
    """A store written by regions (here a study's) is created as a plain ``mkdir`` would
    (0755 under umask 022), its files as a plain ``open`` (0644)."""
    from pipeline import regions

    ds = xr.Dataset({"done": (("point",), np.zeros(4, bool), {"units": "1", "long_name": "done"})},
                    coords={"point": ("point", np.arange(4.0), {"units": "1", "long_name": "point"})})
    path = tmp_path / "studies" / "s.zarr"
    regions.write_template(ds, path, {"done": (2,)}, study_regions=True)
    assert (path.stat().st_mode & 0o777) == 0o755
    assert {p.stat().st_mode & 0o777 for p in path.rglob("*") if p.is_file()} == {0o644}


def test_encode_falls_back_to_to_zarr_when_xarrays_encoding_functions_move(monkeypatch):
    """An xarray whose encoding functions moved or changed (the import or the call fails, here
    halfway through) gives the same files, written by ``to_zarr`` itself."""
    ds = _synthetic()
    expected = _to_zarr_files(ds)
    real = store._encode_concurrently

    entered = []

    def moved(ds_, encoding, target, **kwargs):
        entered.append(kwargs)
        real(ds_.drop_vars("stable"), encoding, target, **kwargs)  # something written already, then it fails
        raise ImportError("cannot import name 'FillValueCoder' from 'xarray.backends.zarr'")

    monkeypatch.setattr(store, "_encode_concurrently", moved)
    assert store.encode(ds) == expected
    assert entered == [{"consolidated": True}]  # the stand-in ran, past a partial write


def _tiny_region_store(path):
    """A store written by regions: ``done`` over 6 points in regions of 2, and ``curve`` with a trailing
    dim of 3 (as a study's per-point variables)."""
    from pipeline import regions

    ds = xr.Dataset({"curve": (("point", "speed"), np.full((6, 3), np.nan), {"units": "mm", "long_name": "c"}),
                     "done": (("point",), np.zeros(6, bool), {"units": "1", "long_name": "done"})},
                    coords={"point": ("point", np.arange(6.0), {"units": "1", "long_name": "point"}),
                            "speed": ("speed", np.arange(3.0), {"units": "rpm", "long_name": "speed"})})
    regions.write_template(ds, path, {"curve": (2, 3), "done": (2,)}, sweep=True)
    return regions.RegionWriter(path, ["curve"])


def test_a_region_writer_refuses_a_result_of_another_shape(tmp_path):
    """A region's result is written as it is, or with its cells flattened into the first dim (a study's
    points); a result of any other shape (a block transposed) is refused, never reshaped into place."""
    writer = _tiny_region_store(tmp_path / "s.zarr")
    writer.write({"curve": np.arange(6.0).reshape(2, 3)}, (slice(0, 2),))
    with pytest.raises(ValueError, match=r"curve: a result of shape \(3, 2\)"):
        writer.write({"curve": np.arange(6.0).reshape(3, 2)}, (slice(2, 4),))
    ds = data_of(tmp_path / "s.zarr")
    np.testing.assert_array_equal(ds.curve.values[:2], np.arange(6.0).reshape(2, 3))
    assert ds.done.values.tolist() == [True, True, False, False, False, False]


def test_the_damaged_file_of_a_variable_with_trailing_dims_is_named_right(tmp_path):
    from pipeline import regions

    path = tmp_path / "s.zarr"
    writer = _tiny_region_store(path)
    for start in (0, 2, 4):
        writer.write({"curve": np.ones((2, 3))}, (slice(start, start + 2),))
    flip_bit(path, "curve/c/1/0")
    st = regions.state(path, ["curve"], repair=False)
    assert st.damaged_file() == "curve/c/1/0" and st.done.tolist() == [True, True, False, False, True, True]


def test_an_atomically_written_text_reaches_the_disk_before_its_rename(tmp_path, monkeypatch):
    """write_text: the temporary file is fsynced, then renamed (a rename
    without it can leave an empty file under the name after a power cut)."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.fstat(fd).st_size))
        return real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", Path(dst).name))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    store.write_text(tmp_path / "catalog.json", '{"experiments": {}}')
    assert events == [("fsync", len('{"experiments": {}}')), ("replace", "catalog.json")]



def test_region_chunks_skip_the_flush_and_an_emptied_one_is_computed_again(tmp_path, monkeypatch):
    """A region's chunk files are renamed into place without an fsync (write_text(durable=False):
    their CRC-32C is checked at every read), while the text files keep it. What a power cut can
    then leave, a chunk file of a done region empty or cut short, is found damaged and its region
    marked not done: computed again, never read as data."""
    from pipeline import regions

    path = tmp_path / "s.zarr"
    writer = _tiny_region_store(path)
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(os.fstat(fd).st_size), real_fsync(fd)))
    for start in (0, 2, 4):
        writer.write({"curve": np.full((2, 3), 1.5)}, (slice(start, start + 2),))
    assert synced == []
    store.write_text(tmp_path / "catalog.json", "{}")
    assert synced == [2]
    monkeypatch.undo()
    (path / "curve/c/1/0").write_bytes(b"")  # empty, as a rename that reached the disk before its data
    data = (path / "curve/c/2/0").read_bytes()
    (path / "curve/c/2/0").write_bytes(data[:len(data) // 2])  # cut short
    st = regions.state(path, ["curve"], repair=True)
    assert st.done.tolist() == [True, True, False, False, False, False]
    assert regions.state(path, ["curve"], repair=False).done.tolist() == [True, True, False, False, False, False]

#: a process killed (SIGKILL) in store.write_text between writing its temporary file and renaming it
KILLED_WRITE = """
import os, signal, sys
from pathlib import Path
from pipeline import store
os.replace = lambda *a: os.kill(os.getpid(), signal.SIGKILL)
store.write_text(Path(sys.argv[1]), "the new text")
"""


def killed_write(path: Path) -> Path:
    """The leftover of a write of ``path`` killed before its rename."""
    before = set(path.parent.glob(f".{path.name}.tmp-*")) if path.parent.is_dir() else set()
    proc = subprocess.run([sys.executable, "-c", KILLED_WRITE, str(path)], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == -9, proc.stderr
    (left,) = set(path.parent.glob(f".{path.name}.tmp-*")) - before
    return left


def test_a_text_write_killed_before_its_rename_leaves_a_leftover_that_is_said_and_removed(tmp_path, capsys):
    """SIGKILL between write_text's temporary file and its rename left ``.<name>.tmp-<random>`` files that
    nothing removed or explained. The next write of the file removes its leftovers; ``check`` names them
    as harmless (not a problem: exit 0), ``gc`` removes those anywhere under the root and says so."""
    root = tmp_path / "data"
    stores = root / "feed-0.04" / "slop.zarr"
    store.write_atomic(xr.Dataset({"b_crit": (("spindle_speed",), np.arange(4.0))}), stores)
    catalog = root / "catalog.json"
    store.write_text(catalog, "old")
    left = killed_write(catalog)
    assert catalog.read_text() == "old" and left.read_text() == "the new text"
    store.write_text(catalog, "newer")
    assert catalog.read_text() == "newer" and not left.exists()
    # one of a file that is not written again (a report of an experiment gc'd since), and one in a store
    report, meta = killed_write(root / "feed-0.04" / "report.html"), killed_write(stores / "zarr.json")
    store.verify(stores)  # not "a file this pipeline did not write there": never part of the store
    assert float(store.open_dataset(stores).b_crit.sum()) == 6.0
    contract.main([str(root)])
    out = capsys.readouterr().out
    assert f"check: 1 stores checked, {len(contract.check(root)[1])} problems" in out, out  # notes, not problems
    for leftover, target in ((report, "report.html"), (meta, "zarr.json")):
        assert f"note: {leftover}: the temporary file of a write of {target} killed before its rename" in out, out
    said = []
    gc(root, remove=[], echo=said.append)
    assert not report.exists() and not meta.exists()
    assert sorted(said) == sorted(f"removed {p}: the temporary file of a write killed before its rename (never "
                                  "read as data)" for p in (report, meta)), said
    assert not list(root.rglob("*.tmp-*"))


def test_gc_dry_run_names_only_the_leftovers_gc_would_remove(tmp_path):
    """``gc --dry-run`` said "would remove" of every temporary file, also of a write in progress whose
    writer holds its lock, which the real gc leaves alone: the dry run now tries the lock as gc does,
    names only the leftovers, and removes nothing."""
    root = tmp_path / "data"
    store.write_text(root / "catalog.json", "{}")
    dead = killed_write(root / "feed-0.04" / "report.html")
    live = root / ".catalog.json.tmp-inprogress"
    live.write_text("a write in progress")
    held = store._temporary_lock(live)
    held.acquire()  # as write_text holds it until its rename
    try:
        said = []
        gc(root, remove=[], dry_run=True, echo=said.append)
        assert said == [f"would remove {dead}: the temporary file of a write killed before its rename (never read "
                        "as data)"], said
        assert dead.exists() and live.read_text() == "a write in progress"  # the dry run removed nothing
        said = []
        gc(root, remove=[], echo=said.append)
        assert said == [f"removed {dead}: the temporary file of a write killed before its rename (never read "
                        "as data)"], said
        assert not dead.exists() and live.read_text() == "a write in progress"
    finally:
        held.release()


def test_no_cleanup_removes_the_temporary_file_of_a_write_in_progress(tmp_path, monkeypatch):
    """The cleaners tell a leftover from a live write by its writer's lock on it: a gc (or another write of
    the file) while a write is between its temporary file and its rename leaves it alone; one that came
    between its creation and its lock makes the writer start again with a new one. Each write ends with
    its text under the name and nothing left beside it."""
    target = tmp_path / "catalog.json"
    real_replace, real_lock = os.replace, store._temporary_lock
    seen = []

    def gc_before_the_rename(src, dst):
        seen.append(store.leftovers_under(tmp_path, remove=True))
        seen.append(store.remove_leftovers(tmp_path))
        assert Path(src).exists()
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", gc_before_the_rename)
    store.write_text(target, "first")
    assert target.read_text() == "first" and seen == [[], []]

    monkeypatch.setattr(os, "replace", real_replace)
    calls = []

    class CleanerFirst:  # the writer's first lock: a cleaner got there first
        def __init__(self, path):
            self.lock = real_lock(path)

        def acquire(self):
            if not calls:
                with monkeypatch.context() as m:
                    m.setattr(store, "_temporary_lock", real_lock)
                    calls.append(store.remove_leftovers(tmp_path))
            self.lock.acquire()

        def __getattr__(self, name):
            return getattr(self.lock, name)

    monkeypatch.setattr(store, "_temporary_lock", CleanerFirst)
    store.write_text(target, "second")
    assert len(calls[0]) == 1  # it took the unlocked file for a leftover...
    assert target.read_text() == "second"  # ... and the writer started again
    assert sorted(p.name for p in tmp_path.iterdir()) == ["catalog.json"]


def test_an_incomplete_sweep_opened_lazily_is_masked_by_what_was_done_when_opened(tmp_path, monkeypatch):
    """``load(..., incomplete=True)`` on a sweep still running: its ``done`` is read when the store is opened,
    the data when they are used. Read lazily together, a block finished in between could come with its data
    chunk from before (the fill value: ``stable`` False, an unstable cut) and its done chunk from after; now a
    block finished after the open is NaN, never a mix."""
    import numpy as np

    import pipeline
    from pipeline import regions
    from pipeline.run import run

    from .test_experiments import QUICK

    root = tmp_path / "data"
    write = regions.RegionWriter.write
    seen = []

    def interrupted_after_one(self, res, region):
        if seen:
            raise KeyboardInterrupt
        seen.append((res, region))
        write(self, res, region)

    monkeypatch.setattr(regions.RegionWriter, "write", interrupted_after_one)
    cfg = make_cfg(f"store.root={root}", *QUICK, "stage=timedomain", "cluster.n_workers=1")
    with pytest.raises(KeyboardInterrupt):
        run(cfg, echo=lambda *_: None)
    monkeypatch.setattr(regions.RegionWriter, "write", write)
    params = {k: v for k, v in (q.split("=") for q in QUICK) if not k.startswith(("figures.", "timedomain.chunk"))}
    params = {k: float(v) for k, v in params.items()}
    ds = pipeline.load("timedomain", feed=0.04, root=root, incomplete=True, **params)
    path = store_path(cfg, "timedomain")
    (res, first), = seen
    # another block finishes after the open: its data, then its done chunk
    names = [n for n in res if n in ds.data_vars and n != "done"]
    writer = regions.RegionWriter(path, names)
    second = next(r for r in regions.regions(ds.done.shape, writer.chunks) if r != first)
    shape = tuple(s.stop - s.start for s in second)
    writer.write({n: np.ones(shape + np.shape(v)[len(shape):], dtype=np.asarray(v).dtype) for n, v in res.items()
                  if n in names}, second)
    got = ds.load()
    assert got.stable.isel(chip_width=first[0], spindle_speed=first[1]).notnull().all()
    assert got.stable.isel(chip_width=second[0], spindle_speed=second[1]).isnull().all()
    assert int(got.done.sum()) == int(np.prod([s.stop - s.start for s in first]))


def _tiny_study_store(path):
    """``_tiny_region_store`` as a study's: its ``done`` chunks in the manifest with their two legal
    contents (``study.write_template``'s entries), data chunks listed only once it is whole."""
    import zarr

    from pipeline import regions

    ds = xr.Dataset({"curve": (("point", "speed"), np.full((6, 3), np.nan), {"units": "mm", "long_name": "c"}),
                     "done": (("point",), np.zeros(6, bool), {"units": "1", "long_name": "done"})},
                    coords={"point": ("point", np.arange(6.0), {"units": "1", "long_name": "point"}),
                            "speed": ("speed", np.arange(3.0), {"units": "rpm", "long_name": "speed"})})

    def entries(tmp, files):
        out = store.manifest_entries(tmp, [p for p in files if not p.relative_to(tmp).as_posix().startswith("done/c/")])
        done = zarr.open_group(str(tmp), mode="r+", zarr_format=3)["done"].with_config({"write_empty_chunks": True})
        for value in (True, False):
            done[...] = np.full(tuple(done.shape), value)
            for p in (tmp / "done" / "c").rglob("*"):
                if p.is_file():
                    rel = p.relative_to(tmp).as_posix()
                    out.setdefault(rel, []).append(store.manifest_entries(tmp, [p])[rel])
        return out

    regions.write_template(ds, path, {"curve": (2, 3), "done": (2,)}, entries=entries, study_regions=True)
    return regions.RegionWriter(path, ["curve"])


def _fsynced(monkeypatch):
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(os.readlink(f"/proc/self/fd/{fd}")), real(fd))[1])
    return synced


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="names an fd's file through /proc")
def test_a_study_flushes_what_its_manifest_records_before_a_power_cut_can_empty_it(tmp_path, monkeypatch):
    """A study's manifest records its done chunks (and, once whole, every chunk): one of those a power cut
    empties fails the manifest check, which refuses the whole store (its stage can never recompute it), so
    they reach the disk before the manifest trusts them; the data chunks of an unfinished study need not
    (an emptied one marks its region not done)."""
    from pipeline import regions, study

    path = tmp_path / "st.zarr"
    writer = _tiny_study_store(path)
    synced = _fsynced(monkeypatch)
    for start in (0, 2, 4):
        writer.write({"curve": np.full((2, 3), 1.5)}, (slice(start, start + 2),))
    names = [Path(p).relative_to(path).as_posix() for p in synced]
    # (fsync'd as their temporary files .<name>.tmp-<random>, before the rename)
    assert sorted(n.replace("/.", "/").split(".tmp-")[0] for n in names) == ["done/c/0", "done/c/1", "done/c/2"], names
    synced.clear()
    study.finish(path, None, complete=True)
    flushed = {Path(p).relative_to(path).as_posix() for p in synced}
    assert {f"curve/c/{i}/0" for i in range(3)} <= flushed, flushed
    monkeypatch.undo()
    assert regions.state(path, ["curve"], repair=False).done.all()


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="names an fd's file through /proc")
def test_a_study_repair_and_template_flush_the_done_chunks_their_manifest_records(tmp_path, monkeypatch):
    """The template's files (a study's done chunks among them, in its manifest) reach the disk before the
    folder is renamed into place, and a damaged region's done chunk the repair rewrites is flushed before its
    rename too, written as write_text does (never zarr's own ``<chunk>.<uuid>.partial``, which a killed
    write would leave where the study's manifest refuses an unlisted file)."""
    from pipeline import regions

    synced = _fsynced(monkeypatch)
    path = tmp_path / "st.zarr"
    writer = _tiny_study_store(path)
    assert {"done/c/0", "done/c/1", "done/c/2"} <= {"/".join(Path(p).parts[-3:]) for p in synced}, synced
    for start in (0, 2, 4):
        writer.write({"curve": np.full((2, 3), 1.5)}, (slice(start, start + 2),))
    (path / "curve/c/1/0").write_bytes(b"")
    synced.clear()
    assert regions.state(path, ["curve"], repair=True).done.tolist() == [True, True, False, False, True, True]
    assert [Path(p).relative_to(path).as_posix().split(".tmp-")[0] for p in synced] == ["done/c/.1"], synced
    monkeypatch.undo()
    assert not list(path.rglob("*.partial"))
    assert regions.state(path, ["curve"], repair=False).done.tolist() == [True, True, False, False, True, True]


@pytest.mark.parametrize("kind", ["sweep", "unfinished study"])
def test_a_region_store_copied_to_object_storage_refuses_a_done_regions_chunk_gone(tmp_path, kind):
    """pipeline.open_remote of a store written region by region: a sweep (its manifest lists no data chunk)
    or a study copied before it finished (its data chunks in no manifest yet). The chunks of the regions
    marked done are checked when it is opened and required at every later read, as ``open_zarr`` requires
    them locally, so a chunk deleted after a lazy open is refused by name, not read as its fill value (NaN
    here; False, "unstable", for a sweep's ``stable``)."""
    import fsspec

    path = tmp_path / "s.zarr"
    writer = (_tiny_region_store if kind == "sweep" else _tiny_study_store)(path)
    for start in (0, 2):
        writer.write({"curve": np.full((2, 3), 2.5)}, (slice(start, start + 2),))
    mem = fsspec.filesystem("memory")
    mem.put(str(path), f"/{kind[:5]}/s.zarr", recursive=True)
    url = f"memory://{kind[:5]}/s.zarr"
    lazy = pipeline.open_remote(url)
    assert lazy.done.values.tolist() == [True] * 4 + [False] * 2
    mem.rm_file(f"/{kind[:5]}/s.zarr/curve/c/1/0")
    with pytest.raises(DamagedStore, match=rf"{url}.*curve/c/1/0.*is missing.*copy it there again"):
        lazy.curve.values
    with pytest.raises(DamagedStore, match="curve/c/1/0"):
        pipeline.open_remote(url)


def test_a_remote_store_and_its_damage_pickle_with_their_url(tmp_path):
    """A lazy remote dataset's tasks carry its CheckedFsspecStore to the workers, and a DamagedStore raised
    there comes back pickled: the store keeps what it checks, the error its URL (a Path made s3:/...)."""
    import pickle

    import fsspec

    ds = xr.Dataset({"stable": (("w",), np.arange(4.0), {"units": "1", "long_name": "x"})},
                    coords={"w": ("w", np.arange(4.0), {"units": "1", "long_name": "w"})})
    store.write_atomic(ds, tmp_path / "w.zarr")
    fsspec.filesystem("memory").put(str(tmp_path / "w.zarr"), "/pk/w.zarr", recursive=True)
    pipeline.open_remote("memory://pk/w.zarr")
    s = store._checked_fsspec_store("memory://pk/w.zarr", expected={"stable/c/0"})
    again = pickle.loads(pickle.dumps(s))
    assert (again.where, again.checked, again.expected, again.read_only) == (s.where, s.checked, s.expected, True)
    assert "stable" in again.checked
    err = pickle.loads(pickle.dumps(DamagedStore("s3://bucket/w.zarr", "stable/c/0", "is missing")))
    assert str(err).startswith("s3://bucket/w.zarr is damaged")
