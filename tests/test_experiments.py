"""The experiment store: configurations side by side, found by their parameters,
never overwritten; the catalogue, the listing, stacking, reports per
experiment and the index, housekeeping, multiruns over any key, store roots
as URLs."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

import pipeline
from pipeline.experiment_store import gc
from pipeline.run import run

from .conftest import REPO, context, make_cfg, open_store, store_path

#: a whole run in a few seconds: small SLOP grid, a 2 x 2-block sweep at a coarse step
QUICK = ["grid.spindle_speed.step=60", "grid.chip_width.step=0.25", "lobes.df=1", "figures.wide_speed.step=500",
         "timedomain.spindle_speed.step=750", "timedomain.chip_width.step=1.5", "timedomain.chunk=2",
         "timedomain.dt=2e-4", "impact.length=0.5", "figures.dpi=40"]


def quiet(cfg):
    return run(cfg, echo=lambda *_: None)


def cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def test_experiments_live_side_by_side_and_share_their_caches(tmp_path):
    root = tmp_path / "data"
    base = [f"store.root={root}", *QUICK, "stage=slop"]
    quiet(make_cfg(*base))
    quiet(make_cfg(*base, "cutting.ks=2000"))
    quiet(make_cfg(*base, "joint.preload=280"))
    a, b, c = (make_cfg(*base), make_cfg(*base, "cutting.ks=2000"), make_cfg(*base, "joint.preload=280"))
    ids = {context(x).experiment_id for x in (a, b, c)}
    assert len(ids) == 3
    # ks changes the lobes, not the linearizations: one linearization cache for a and b
    assert store_path(a, "linearization") == store_path(b, "linearization") != store_path(c, "linearization")
    assert len({store_path(x, "lobes") for x in (a, b, c)}) == 3
    # going back to the first configuration reuses everything and changes nothing
    before = open_store(a, "slop")
    res = quiet(make_cfg(*base))
    assert res["slop"].summary.endswith("up to date") and res["linearize"].numbers["computed"] == 0
    np.testing.assert_array_equal(open_store(a, "slop").stable.values, before.stable.values)
    assert not np.array_equal(open_store(b, "slop").stable.values, before.stable.values)


def test_the_default_experiment_lives_at_the_root(tmp_path):
    """The shipped defaults' results keep the simple paths notebook users type."""
    from pipeline.experiment_store import identity_params

    root = tmp_path / "data"
    cfg = make_cfg(f"store.root={root}", "stage=linearize")
    ctx = context(cfg)
    assert ctx.experiment_dir == root
    assert ctx.output("slop") == root / "feed-0.04" / "slop.zarr"
    assert ctx.output("impact") == root / "impact.zarr"
    assert json.loads((root / "experiment.json").read_text())["params"] == identity_params(cfg)


def test_an_experiment_recorded_before_a_new_stage_keeps_its_folder(tmp_path):
    """A stage added since (new identity keys) does not orphan the experiments
    already made: one recorded without the robust stage's keys is the same
    experiment when ours are the defaults there, and another one when not."""
    from pipeline.experiment_store import CATALOG, experiment_id

    root = tmp_path / "data"
    quiet(make_cfg(f"store.root={root}", "stage=linearize"))
    cat = json.loads((root / CATALOG).read_text())
    (eid, entry), = cat["experiments"].items()
    old = {k: v for k, v in entry["params"].items() if not k.startswith("robust.")}
    assert len(old) < len(entry["params"])
    old_id = experiment_id(old)
    cat["experiments"] = {old_id: {**entry, "params": old}}
    (root / CATALOG).write_text(json.dumps(cat))
    ctx = context(make_cfg(f"store.root={root}", "stage=linearize"))
    assert ctx.experiment_id == eid and ctx.experiment_dir == root
    assert json.loads((root / "experiment.json").read_text())["was"] == old_id
    # a non-default value of a new key is another experiment
    other = context(make_cfg(f"store.root={root}", "stage=linearize", "robust.rho=0.2"))
    assert other.experiment_dir != root and other.experiment_id != eid


def test_found_by_parameters_listed_and_stacked(tmp_path):
    root = tmp_path / "data"
    for ks in (2000, 3500):
        quiet(make_cfg(f"store.root={root}", *QUICK, "stage=slop", f"cutting.ks={ks}"))
    df = pipeline.experiments(root=root)
    assert len(df) == 2 and set(df["cutting.ks"].fillna(3500.0)) == {2000.0, 3500.0}
    assert (df["complete"].str.contains("slop")).all()
    assert df.attrs["total_bytes"] > 0
    assert all(np.isfinite(df.unstable_share)) and all(np.isfinite(df.min_b_crit_mm))
    # no experiment has the default grids: the only one with ks = 2000 is opened, with a warning naming
    # the keys in which it differs from the defaults (never another configuration without a word)
    with pytest.warns(UserWarning, match=r"differs from the defaults in grid\.chip_width\.step=0\.25"):
        slow = pipeline.load("slop", feed=0.04, root=root, **{"cutting.ks": 2000})
    assert "cutting:\n  ks: 2000.0" in slow.attrs["config"] or "ks: 2000" in slow.attrs["config"]
    # the defaults of the rest are taken: these two differ from conf/ only in the grids and ks
    with pytest.raises(ValueError, match="differ in cutting.ks"):
        pipeline.load("slop", feed=0.04, root=root, **{"grid.chip_width.step": 0.25})
    with pytest.raises(FileNotFoundError, match="no experiment with cutting.ks=1000"):
        pipeline.load("slop", feed=0.04, root=root, **{"cutting.ks": 1000})
    with pytest.raises(FileNotFoundError, match="feeds 0.04 mm/rev"):
        pipeline.load("slop", feed=0.16, root=root, **{"cutting.ks": 2000})
    with pytest.raises(ValueError, match="unknown parameter"):
        pipeline.load("slop", feed=0.04, root=root, **{"cutting.kss": 2000})
    # a feed in m/rev is refused as such: it said "run `python -m pipeline feed=0.00016`", which is refused
    with pytest.raises(ValueError, match=r"the feed is in mm/rev, from 0.001 to 2 .*0.00016 m/rev is feed=0.16 mm/rev"):
        pipeline.load("slop", feed=0.00016, root=root, **{"cutting.ks": 2000})
    stacked = pipeline.stack("slop", along="cutting.ks", feed=0.04, root=root)
    assert stacked.b_crit.dims == ("ks", "spindle_speed")
    assert stacked.ks.attrs["units"] == "MPa" and list(stacked.ks.values) == [2000.0, 3500.0]
    np.testing.assert_array_equal(stacked.b_crit.sel(ks=2000).values, slow.b_crit.values)
    # a larger cutting coefficient is less stable: the lower b_crit
    assert np.nanmean(stacked.b_crit.sel(ks=3500)) < np.nanmean(stacked.b_crit.sel(ks=2000))
    listing = cli("list", "--root", str(root))
    assert listing.returncode == 0 and "2 experiments" in listing.stdout and "cutting.ks=2000" in listing.stdout


def test_a_stack_over_a_key_of_another_stage_has_that_keys_units(tmp_path):
    """The units of the stacked coordinate are its key's, from the schema: timedomain.spindle_speed.step
    (an identity key the SLOP maps do not depend on) was labelled "1" (UNITS.get(key, "1")), as were
    grid.*, robust.* and impact.*; it is in rpm."""
    root = tmp_path / "data"
    quick = [q for q in QUICK if not q.startswith("timedomain.spindle_speed")]
    for step in (750, 1000):
        quiet(make_cfg(f"store.root={root}", *quick, "stage=slop", f"timedomain.spindle_speed.step={step}"))
    stacked = pipeline.stack("slop", along="timedomain.spindle_speed.step", feed=0.04, root=root)
    assert list(stacked.step.values) == [750.0, 1000.0]
    assert stacked.step.attrs == {"units": "rpm", "long_name": "configuration key timedomain.spindle_speed.step"}
    np.testing.assert_array_equal(stacked.b_crit.sel(step=750).values, stacked.b_crit.sel(step=1000).values)


def test_stack_refuses_experiments_on_different_grids(tmp_path):
    """Two spindle-speed steps are two grids: stacked as they were, xarray's outer join had filled the speeds
    one lacks with NaN (b_crit NaN reads "no unstable chip width", ``stable`` became floats): refused, naming
    the dimension and each grid. The caches' loads (a smaller ks reaches fewer) are cut to the common loads."""
    import warnings

    root = tmp_path / "data"
    quick = [q for q in QUICK if not q.startswith("grid.spindle_speed")]
    for extra in (["grid.spindle_speed.step=60"], ["grid.spindle_speed.step=100"],
                  ["grid.spindle_speed.step=60", "cutting.ks=2000"]):
        quiet(make_cfg(f"store.root={root}", *quick, "stage=slop", *extra))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no silent alignment (xarray's FutureWarning on join) either
        with pytest.raises(ValueError, match=r"spindle_speed grids differ .*step 60.*step 100.*not stacked"):
            pipeline.stack("slop", along="grid.spindle_speed.step", feed=0.04, root=root, **{"cutting.ks": 3500})
    with pytest.warns(UserWarning, match="stacked on the .* loads all of them hold"):
        lobes = pipeline.stack("lobes", along="cutting.ks", root=root, **{"grid.spindle_speed.step": 60})
    soft = pipeline.load("lobes", root=root, **{"grid.spindle_speed.step": 60, "cutting.ks": 2000})
    hard = pipeline.load("lobes", root=root, **{"grid.spindle_speed.step": 60, "cutting.ks": 3500})
    assert soft.sizes["load"] < hard.sizes["load"] and lobes.sizes["load"] == soft.sizes["load"]
    assert not lobes.b_lim.isnull().any()
    np.testing.assert_array_equal(lobes.b_lim.sel(ks=3500).values, hard.b_lim.isel(load=slice(0, soft.sizes["load"])))


def test_the_catalogue_is_rebuilt_from_the_stores_when_missing_or_damaged(tmp_path):
    root = tmp_path / "data"
    for ks in (2000, 3500):
        quiet(make_cfg(f"store.root={root}", *QUICK, "stage=slop", f"cutting.ks={ks}"))
    want = pipeline.experiments(root=root).drop(columns=["updated", "size_mb"])
    for damage in ("delete", "truncate"):
        cat = root / "catalog.json"
        if damage == "delete":
            cat.unlink()
        else:
            cat.write_text(cat.read_text()[:50])
        got = pipeline.experiments(root=root)
        assert got.attrs["rebuilt"]
        got = got.drop(columns=["updated", "size_mb"])
        assert sorted(got.experiment) == sorted(want.experiment)
        np.testing.assert_allclose(sorted(got.unstable_share), sorted(want.unstable_share))
        quiet(make_cfg(f"store.root={root}", *QUICK, "stage=slop", "cutting.ks=2000"))  # writes it anew
        assert not pipeline.experiments(root=root).attrs["rebuilt"]


def test_reports_per_experiment_and_the_index(tmp_path):
    root = tmp_path / "data"
    for ks in (2000, 3500):
        quiet(make_cfg(f"store.root={root}", *QUICK, "stage=figures", f"cutting.ks={ks}"))
    index = (root / "index.html").read_text()
    links = [line.split('href="', 1)[1].split('"', 1)[0] for line in index.splitlines() if 'href="' in line]
    assert len(links) == 2
    for link, ks in zip(sorted(links), ("2000", "3500")):
        page = (root / link).read_text()
        assert (root / link).is_file()
        assert f"ks: {ks}.0" in page  # its own configuration
        other = "3500" if ks == "2000" else "2000"
        assert f"ks: {other}.0" not in page  # nothing from the other experiment
    assert "cutting.ks=2000" in index


def test_gc_removes_what_is_named_or_old_but_never_an_experiment_being_written(tmp_path):
    root = tmp_path / "data"
    cfgs = [make_cfg(f"store.root={root}", *QUICK, "stage=slop", f"cutting.ks={ks}") for ks in (2000, 2500, 3000)]
    for cfg in cfgs:
        quiet(cfg)
    ids = [context(c).experiment_id for c in cfgs]
    folders = [context(c).experiment_dir for c in cfgs]
    lobes = [store_path(c, "lobes") for c in cfgs]
    holder = subprocess.Popen([sys.executable, "-c", (
        "import time; from pipeline.experiment_store import in_use\n"
        f"with in_use({str(root)!r}, {ids[1]!r}):\n    print('held', flush=True); time.sleep(30)")],
        stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert holder.stdout.readline().strip() == "held"
        said = []
        removed = gc(root, remove=[ids[0], ids[1]], echo=said.append)
    finally:
        holder.kill()
        holder.wait()
    assert removed == [ids[0]]
    assert any("skipped" in s and ids[1] in s for s in said)
    assert not folders[0].exists() and folders[1].exists() and folders[2].exists()
    assert not lobes[0].exists() and lobes[1].exists()  # its own lobe cache went with it
    assert ids[0] not in set(pipeline.experiments(root=root).experiment)
    # by age: nothing is older than a day; everything is older than no time at all
    assert gc(root, older_than_days=1, echo=said.append) == []
    assert sorted(gc(root, older_than_days=0, echo=said.append)) == sorted(ids[1:])
    assert len(pipeline.experiments(root=root)) == 0


@pytest.mark.slow
def test_a_two_by_two_multirun_of_the_whole_pipeline(tmp_path):
    root = tmp_path / "data"
    args = ["-m", "cutting.ks=2000,3500", "joint.preload=105,140", f"store.root={root}", *QUICK]
    first = cli(*args)
    assert first.returncode == 0, first.stderr[-3000:]
    assert first.stdout.count("[  multirun] #") == 4
    df = pipeline.experiments(root=root)
    assert len(df) == 4
    for _, row in df.iterrows():
        assert "compare" in row.complete and "impact" in row.complete
    for ks in (2000, 3500):
        for fp in (105, 140):
            cfg = make_cfg(f"store.root={root}", *QUICK, f"cutting.ks={ks}", f"joint.preload={fp}")
            recorded = open_store(cfg, "comparison").attrs["config"]
            assert f"ks: {ks}.0" in recorded and f"preload: {fp}.0" in recorded
    # caches shared where the key allows: one linearization per preload, one lobe surface per job
    assert len(list((root / "cache" / "linearization").glob("*.zarr"))) == 2
    assert len(list((root / "cache" / "lobes").glob("*.zarr"))) == 4
    again = cli(*args)
    assert again.returncode == 0, again.stderr[-3000:]
    assert " 0 cuts computed" in again.stdout and "loads computed, " in again.stdout
    for line in again.stdout.splitlines():
        if line.startswith(("[ linearize]", "[     lobes]")):
            assert line.split("]", 1)[1].strip().startswith("0 loads computed"), line
        if line.startswith(("[      slop]", "[   compare]", "[    impact]")):
            assert "up to date" in line, line


def test_store_roots_as_urls(tmp_path):
    """A file:// root is a local store; a store copied to other storage opens read-only and is checked."""
    import fsspec

    root = tmp_path / "data"
    cfg = make_cfg(f"store.root=file://{root}", *QUICK, "stage=slop")
    quiet(cfg)
    assert (root / "catalog.json").is_file()
    path = store_path(make_cfg(f"store.root={root}", *QUICK), "slop")
    mem = fsspec.filesystem("memory")
    mem.put(str(path), "/copies/slop.zarr", recursive=True)
    ds = pipeline.open_remote("memory://copies/slop.zarr")
    np.testing.assert_array_equal(ds.stable.values, open_store(cfg, "slop").stable.values)
    chunk = next(p for p in mem.find("/copies/slop.zarr") if "/stable/c/" in p)
    data = bytearray(mem.cat_file(chunk))
    data[-1] ^= 1
    mem.pipe_file(chunk, bytes(data))
    with pytest.raises(pipeline.store.DamagedStore, match="stable/c/"):
        pipeline.open_remote("memory://copies/slop.zarr")
    from pipeline.config import ConfigError

    # damaged after it was opened (lazily, as a notebook does): the later read names the chunk and the
    # variable, where zarr said only "Stored and computed checksum do not match"; a chunk gone since is
    # refused, not read as the fill value
    mem.pipe_file(chunk, bytes(data[:-1]) + bytes([data[-1] ^ 1]))  # whole again
    lazy = pipeline.open_remote("memory://copies/slop.zarr").chunk()
    mem.pipe_file(chunk, bytes(data))
    with pytest.raises(pipeline.store.DamagedStore, match=r"memory://copies/slop.zarr.*stable/c/.*'stable'.*CRC-32C"):
        lazy.stable.values
    mem.pipe_file(chunk, bytes(data[:-1]) + bytes([data[-1] ^ 1]))
    lazy = pipeline.open_remote("memory://copies/slop.zarr").chunk()
    mem.rm_file(chunk)
    with pytest.raises(pipeline.store.DamagedStore, match=r"stable/c/.*is missing"):
        lazy.stable.values

    with pytest.raises(ConfigError, match="only local folders"):
        quiet(make_cfg("store.root=s3://bucket/data", *QUICK, "stage=slop"))


def test_the_root_is_found_from_a_notebook_folder_and_by_the_environment(tmp_path, monkeypatch):
    from pipeline.experiment_store import find_root

    project = tmp_path / "project"
    (project / "conf").mkdir(parents=True)
    (project / "conf" / "config.yaml").write_text("feed: 0.04\n")
    (project / "pipeline").mkdir()
    (project / "notebooks" / "deep").mkdir(parents=True)
    monkeypatch.chdir(project / "notebooks" / "deep")
    monkeypatch.delenv("SLOP_STORE", raising=False)
    assert find_root() == project / "data"
    monkeypatch.setenv("SLOP_STORE", str(tmp_path / "elsewhere"))
    assert find_root() == tmp_path / "elsewhere"
    assert find_root(tmp_path / "given") == tmp_path / "given"


def test_a_run_records_its_stages_in_one_edit_and_before_a_sweep(tmp_path, monkeypatch):
    """The catalogue and the feed's stages.json get one edit per run with every stage's record
    (what makes a new feed cheap), one at once after a stage that made a cache the experiment does
    not record yet, and one before a stage that integrates, so that a listing during a sweep shows
    what is done. A run whose stage fails still records the stages that finished before it."""
    from dataclasses import replace
    from pathlib import Path

    import stages
    import stages.timedomain
    from pipeline import store
    from pipeline.config import ConfigError

    root = tmp_path / "data"
    base = [f"store.root={root}", *QUICK]
    writes = []
    real = store.write_text
    monkeypatch.setattr(store, "write_text",
                        lambda path, text: (writes.append(Path(path).name), real(path, text))[1])
    quiet(make_cfg(*base, "stage=slop"))
    # the new experiment; each new cache's record at once (linearize, lobes: no gc may take them as
    # unused); then the rest
    assert writes.count("catalog.json") == 4 and writes.count("stages.json") == 3
    writes.clear()
    quiet(make_cfg(*base, "stage=slop", "feed=0.03"))  # a new feed of that experiment
    assert writes.count("catalog.json") == 1 and writes.count("stages.json") == 1
    cat = json.loads((root / "catalog.json").read_text())
    ((eid, entry),) = cat["experiments"].items()
    assert set(entry["feeds"]["0.03"]) == {"slop"} and {"linearize", "lobes"} <= set(entry["stages"])

    seen = {}

    def sweep_seen(ctx):  # what a listing sees while the sweep runs; the sweep itself is left out
        seen.update(json.loads((root / "catalog.json").read_text())["experiments"][ctx.experiment_id])
        return stages.StageResult("no sweep", [], {})

    monkeypatch.setattr(stages.timedomain, "STAGE", replace(stages.timedomain.STAGE, run=sweep_seen))
    with pytest.raises(ConfigError, match="no time-domain sweep"):  # compare: the sweep store is missing
        quiet(make_cfg(*base, "stage=compare", "feed=0.05"))
    assert set(seen["feeds"]["0.05"]) == {"slop"} and {"linearize", "lobes"} <= set(seen["stages"])
    log = json.loads((root / entry["dir"] / "feed-0.05" / "stages.json").read_text())
    assert set(log) == {"linearize", "lobes", "slop", "timedomain"}  # compare failed: the rest is recorded
    assert "timedomain" in json.loads((root / "catalog.json").read_text())["experiments"][eid]["feeds"]["0.05"]


def test_records_are_written_under_the_in_use_lock_and_a_gc_keeps_the_caches_a_run_uses(tmp_path, monkeypatch):
    """Every record of a run, also those a failing stage leaves (``finally``), is written while the run
    holds its experiment's in-use lock, so a gc cannot remove the experiment in between. A cache a run
    makes, or uses for the first time, is recorded at once: a gc during the rest of the run sees it used."""
    import stages.slop
    from dataclasses import replace

    from pipeline import run as run_module
    from pipeline.config import ConfigError

    root = tmp_path / "data"
    base = [f"store.root={root}", *QUICK, "stage=slop"]
    other = make_cfg(*base, "cutting.ks=2000")
    quiet(other)  # an experiment to remove: it shares the linearization cache, and has its own lobe cache
    other_lobes = store_path(other, "lobes")
    held = []
    real = run_module._record

    def record(ctx, catalog, pending):  # is the run's in-use lock held (can gc not take it)?
        from filelock import ReadWriteLock, Timeout

        try:
            with ReadWriteLock(ctx.root / ".locks" / f"{ctx.experiment_id}.db", is_singleton=False).write_lock(
                    timeout=0, blocking=False):
                held.append(False)
        except Timeout:
            held.append(True)
        return real(ctx, catalog, pending)

    monkeypatch.setattr(run_module, "_record", record)

    def failing(ctx):  # a gc while this run is between its stages, then the stage fails
        assert gc(root, remove=[context(other).experiment_id], echo=lambda *_: None)
        raise ConfigError("slop failed")

    monkeypatch.setattr(stages.slop, "STAGE", replace(stages.slop.STAGE, run=failing))
    with pytest.raises(ConfigError, match="slop failed"):
        quiet(make_cfg(*base))
    assert held and all(held)
    cat = json.loads((root / "catalog.json").read_text())
    (entry,) = cat["experiments"].values()
    assert set(entry["caches"]) == {"linearization", "lobes"}
    for rel in entry["caches"].values():  # recorded before the gc ran, so still there
        assert (root / rel).is_dir()
    assert not other_lobes.exists()  # the removed experiment's own cache went with it
    log = json.loads((root / entry["dir"] / "feed-0.04" / "stages.json").read_text())
    assert set(log) == {"linearize", "lobes"}


def test_a_record_whose_parameters_do_not_give_its_id_is_never_trusted(tmp_path):
    """experiment.json edited by hand (cutting.ks 3500 -> 2000) and the catalogue
    deleted: the rebuilt catalogue leaves it out, `check` names the folder and
    the key, `load` and a run refuse naming the folder (never the ks = 3500
    data under ks = 2000), and it is listed again once restored. An edited
    catalogue entry is rebuilt from the records."""
    from pipeline.experiment_store import CATALOG, EXPERIMENT
    from pipeline.store import DamagedStore

    root = tmp_path / "data"
    base = [f"store.root={root}", *QUICK, "stage=slop"]
    quiet(make_cfg(*base))
    folder = context(make_cfg(*base)).experiment_dir
    record = folder / EXPERIMENT
    original = record.read_text()
    info = json.loads(original)
    assert info["params"]["cutting.ks"] == 3500.0
    record.write_text(json.dumps({**info, "params": {**info["params"], "cutting.ks": 2000.0}}))
    (root / CATALOG).unlink()
    got = pipeline.experiments(root=root)
    assert len(got) == 0 and list(got.attrs["damaged"]) == [str(folder)]
    checked = cli("check", str(root))
    assert checked.returncode == 1, checked.stdout
    assert f"experiment folder {folder}: its parameters give the id" in checked.stdout
    assert "cutting.ks is 2000 in it, 3500 in the configuration feed-0.04/slop.zarr" in checked.stdout
    grids = {"grid.spindle_speed.step": 60.0, "grid.chip_width.step": 0.25, "lobes.df": 1.0, "impact.length": 0.5,
             "timedomain.spindle_speed.step": 750.0, "timedomain.chip_width.step": 1.5, "timedomain.dt": 2e-4}
    for params in ({"cutting.ks": 2000}, {**grids, "cutting.ks": 2000}, grids):
        with pytest.raises(DamagedStore, match=rf"{re.escape(str(folder))} is damaged: experiment.json: .*cutting.ks is 2000"):
            pipeline.load("slop", feed=0.04, root=root, **params)
    with pytest.raises(DamagedStore, match=re.escape(str(folder))):
        pipeline.stack("slop", along="cutting.ks", feed=0.04, root=root)
    files = sorted(p for p in root.rglob("*") if ".lock" not in p.name)
    for ks in ("3500", "2000"):  # the record's own id, and the id its parameters give
        with pytest.raises(DamagedStore, match=re.escape(str(folder))):
            quiet(make_cfg(*base, f"cutting.ks={ks}"))
    assert sorted(p for p in root.rglob("*") if ".lock" not in p.name) == files
    assert record.read_text() != original
    listing = cli("list", "--root", str(root))
    assert listing.returncode == 0 and f"not listed: {folder}: its parameters give the id" in listing.stdout
    # another experiment writes the catalogue (with the damaged record in it); restored, it is found again
    quiet(make_cfg(*base, "cutting.ks=3000"))
    assert "damaged" in json.loads((root / CATALOG).read_text())
    record.write_text(original)
    assert sorted(pipeline.experiments(root=root)["cutting.ks"].fillna(3500.0)) == [3000.0, 3500.0]
    assert "ks: 3500.0" in pipeline.load("slop", feed=0.04, root=root, **grids, **{"cutting.ks": 3500.0}).attrs["config"]
    assert cli("check", str(root)).returncode == 0
    # an edited catalogue entry is not believed: the catalogue is rebuilt from the records
    quiet(make_cfg(*base))
    cat = json.loads((root / CATALOG).read_text())
    eid = info["id"]
    cat["experiments"][eid]["params"]["cutting.ks"] = 2000.0
    (root / CATALOG).write_text(json.dumps(cat))
    checked = cli("check", str(root))
    assert checked.returncode == 1 and f"experiment {eid} ({cat['experiments'][eid]['dir']}): its parameters" \
        in checked.stdout
    got = pipeline.experiments(root=root)
    assert got.attrs["rebuilt"] and sorted(got["cutting.ks"].fillna(3500.0)) == [3000.0, 3500.0]
    # a dataset computed with other parameters than its experiment's is refused by load
    other = context(make_cfg(*base, "cutting.ks=3000")).experiment_dir
    shutil.rmtree(other / "feed-0.04" / "slop.zarr")
    shutil.copytree(folder / "feed-0.04" / "slop.zarr", other / "feed-0.04" / "slop.zarr")
    with pytest.raises(DamagedStore, match=r"computed with cutting.ks=3500, but its experiment .* records "
                                           r"cutting.ks=3000"):
        pipeline.load("slop", feed=0.04, root=root, **grids, **{"cutting.ks": 3000.0})


def damage_record(root, folder, **params):
    """Edit the experiment.json of ``folder`` by hand (``params``: {key with ``__`` for ``.``: new value}) and
    delete the catalogue, so the rebuilt catalogue finds the record damaged; the record's id."""
    from pipeline.experiment_store import CATALOG, EXPERIMENT

    info = json.loads((folder / EXPERIMENT).read_text())
    info["params"].update({k.replace("__", "."): v for k, v in params.items()})
    (folder / EXPERIMENT).write_text(json.dumps(info))
    (root / CATALOG).unlink()
    return info["id"]


def test_gc_removes_a_damaged_record_only_by_its_folder_and_never_by_age(tmp_path):
    """A damaged record is cleaned up by naming its folder (as `list` prints it, or its name), under the
    in-use locks of its ids, and --dry-run removes nothing; its id does not remove it (it may be another
    experiment's) and --older-than skips it (its dates are its record's), each saying which folder to name.
    Without this gc said nothing and removed nothing."""
    from pipeline.experiment_store import CATALOG

    root = tmp_path / "data"
    base = [f"store.root={root}", *QUICK, "stage=slop"]
    old, bad = make_cfg(*base, "cutting.ks=3000"), make_cfg(*base, "cutting.ks=2000")
    quiet(old)
    quiet(bad)
    old_id, folder, lobes = context(old).experiment_id, context(bad).experiment_dir, store_path(bad, "lobes")
    eid = damage_record(root, folder, cutting__ks=2500.0)
    assert list(pipeline.experiments(root=root).attrs["damaged"]) == [str(folder)]
    said, missed = [], []
    assert gc(root, remove=[eid, "nosuch"], echo=said.append, missed=missed) == [] and folder.is_dir()
    assert missed == [eid, "nosuch"]  # what removed nothing: the command line exits 1
    rel = folder.relative_to(root).as_posix()
    assert any(f"not removed by the id {eid}: the damaged record {folder}" in s and f"--remove {rel}" in s
               for s in said), said
    assert any(s.startswith("nothing named nosuch") for s in said), said
    said.clear()
    assert gc(root, older_than_days=0, echo=said.append) == [old_id] and folder.is_dir()
    assert any(f"skipped the damaged record {folder}: its dates are its record's, which cannot be trusted "
               "(its parameters give the id" in s for s in said), said
    said.clear()
    assert gc(root, remove=[str(folder)], dry_run=True, echo=said.append) == [rel] and folder.is_dir()
    assert said == [f"would remove the damaged record {folder} (recorded id {eid}): its folder "
                    "(experiment.json and 1 store)"]
    holder = subprocess.Popen([sys.executable, "-c", (
        "import time; from pipeline.experiment_store import in_use\n"
        f"with in_use({str(root)!r}, {eid!r}):\n    print('held', flush=True); time.sleep(30)")],
        stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:  # a run of it that started before the record was edited
        assert holder.stdout.readline().strip() == "held"
        said.clear()
        assert gc(root, remove=[str(folder)], echo=said.append, missed=missed) == [] and folder.is_dir()
        assert missed[2:] == [str(folder)]
        assert len(said) == 1 and said[0].startswith(
            f"skipped the damaged record {folder}: a run is writing it (the in-use lock of {eid} or "), said
    finally:
        holder.kill()
        holder.wait()
    typo = cli("gc", "--root", str(root), "--remove", "nosuch")
    assert typo.returncode == 1 and "not removed: nosuch (see above)" in typo.stderr, typo.stdout + typo.stderr
    done = cli("gc", "--root", str(root), "--remove", folder.name)
    assert done.returncode == 0 and f"removed the damaged record {folder}" in done.stdout, done.stdout + done.stderr
    assert not folder.exists() and not lobes.exists()  # its own lobe cache went with it
    assert "damaged" not in json.loads((root / CATALOG).read_text())
    assert folder.name not in (root / "index.html").read_text()  # written anew: neither a row nor not listed
    got = pipeline.experiments(root=root)
    assert got.attrs["damaged"] == {} and len(got) == 0
    quiet(old)
    assert cli("check", str(root)).returncode == 0


def index_with_a_damaged_record(root):
    """A store at ``root`` with the defaults' experiment and one (cutting.ks=2000) whose record says
    2500, and the index a third run writes: (that experiment's folder, its id, the page's text)."""
    import html

    base = [f"store.root={root}", *QUICK, "stage=slop"]
    bad = make_cfg(*base, "cutting.ks=2000")
    quiet(make_cfg(*base))
    quiet(bad)
    folder, eid = context(bad).experiment_dir, context(bad).experiment_id
    damage_record(root, folder, cutting__ks=2500.0)
    quiet(make_cfg(*base))  # writes the index
    return folder, eid, html.unescape((root / "index.html").read_text())


def test_the_index_names_a_damaged_record_with_its_folder_and_problem(tmp_path):
    """The index a run writes lists what the catalogue cannot trust, with its folder, its problem and the
    command that removes it; without this the damaged experiment just went missing from the page."""
    root = tmp_path / "data"
    folder, _, page = index_with_a_damaged_record(root)
    rel = folder.relative_to(root).as_posix()
    (problem,) = pipeline.experiments(root=root).attrs["damaged"].values()
    assert "Not listed: 1 experiment folder" in page
    assert f"<td><code>{rel}</code></td><td>{problem}</td>" in page
    assert "cutting.ks is 2500 in it, 2000 in the configuration feed-0.04/slop.zarr" in problem
    assert f"python -m pipeline gc --root {root} --remove {rel}" in page
    assert page.count('">report</a>') == 1  # the trusted experiment's row, as before


def test_an_experiment_json_that_is_not_an_object_is_left_out_without_a_crash(tmp_path):
    """JSON that is not an object (a number, a string holding "id") is no record: the rebuilt catalogue
    leaves it out, as check says, instead of every listing, run and gc failing with a TypeError; gc, named
    its folder, says why it does not remove it."""
    from pipeline.experiment_store import CATALOG, EXPERIMENT

    root = tmp_path / "data"
    base = [f"store.root={root}", *QUICK, "stage=slop"]
    quiet(make_cfg(*base))
    quiet(make_cfg(*base, "cutting.ks=2000"))
    folder = context(make_cfg(*base, "cutting.ks=2000")).experiment_dir
    for text in ("5", '"idle"'):
        (folder / EXPERIMENT).write_text(text)
        (root / CATALOG).unlink(missing_ok=True)
        got = pipeline.experiments(root=root)
        assert len(got) == 1 and got.attrs["damaged"] == {}
        checked = cli("check", str(root))
        assert checked.returncode == 1 and f"{folder / EXPERIMENT}: not an experiment's identity" in checked.stdout
        said = []
        assert gc(root, remove=[folder.name], echo=said.append) == [] and folder.is_dir()
        assert said == [f"{folder} holds an experiment.json that the catalogue does not know (`python -m "
                        f"pipeline check {root}` says why), so gc does not remove it; restore the record, or remove "
                        "the folder by hand"]


def test_a_catalogue_of_another_shape_is_rebuilt_when_an_experiment_is_found(tmp_path):
    root = tmp_path / "data"
    cfg = make_cfg(f"store.root={root}", *QUICK, "stage=slop")
    quiet(cfg)
    eid = context(cfg).experiment_id
    (root / "catalog.json").write_text(json.dumps({"format": 1, "experiments": []}))
    quiet(cfg)
    assert eid in json.loads((root / "catalog.json").read_text())["experiments"]


@pytest.mark.parametrize("overrides, own", [
    (["stage=timedomain", "store.root=/elsewhere", "feed=0.16", "cluster.n_workers=1", "alone=true"], True),
    ([], True),
    (["joint.preload=105"], False),
    (["joint=linear"], False),
    (["timedomain.dt=1e-5"], False),
    (["timedomain.spindle_speed.step=15"], False),
    (["cutting=grooving"], False),
    (["hydra.searchpath=[file:///tmp]"], False),
])
def test_a_command_line_that_changes_no_identity_key_gives_its_own_identity_as_the_defaults(overrides, own):
    """The defaults (what a folder name and a listing's "differs" compare with) come without a
    second composition when the run composed conf/config.yaml from conf/ alone and its command line
    names no identity key, no group of one and no key inside one; any other run composes conf/
    without overrides (a notebook's, a test's: ``own_defaults`` is false unless the command line
    says so)."""
    from hydra import compose as hydra_compose, initialize_config_dir

    from pipeline import experiment_store as es
    from pipeline.config import CONF_DIR, compose

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        cfg = hydra_compose(config_name="config", overrides=overrides, return_hydra_config=True)
    assert es.overrides_keep_identity(cfg.hydra) is own
    marker = {"marker": 1.0}
    es._DEFAULTS.clear()
    try:
        assert es.default_params(None, run_params=marker if own else None) == (
            marker if own else es.identity_params(compose()))
    finally:
        es._DEFAULTS.clear()


def test_a_primary_config_from_elsewhere_is_never_taken_for_the_defaults(tmp_path):
    """``-cd DIR -cn mine``: a primary config of its own (conf/'s config with another preload). Its
    command line names no identity key, but its configuration is not conf/'s: the run is an
    experiment beside the defaults, and the catalogue records conf/'s own defaults (a review found
    the run taken for the defaults and its preload recorded as theirs)."""
    extra = tmp_path / "extra"
    extra.mkdir()
    (extra / "mine.yaml").write_text("defaults:\n  - config\n  - _self_\n\njoint:\n  preload: 200.0\n")
    root = tmp_path / "data"
    out = cli("-cd", str(extra), "-cn", "mine", "stage=linearize", f"store.root={root}")
    assert out.returncode == 0, out.stderr
    cat = json.loads((root / "catalog.json").read_text())
    (entry,) = cat["experiments"].values()
    assert entry["params"]["joint.preload"] == 200.0
    assert entry["dir"] == "experiments/joint.preload=200", entry["dir"]
    assert cat["defaults"]["params"]["joint.preload"] == 140.0
    out = cli("stage=linearize", f"store.root={root}")
    assert out.returncode == 0, out.stderr
    assert {e["dir"] for e in json.loads((root / "catalog.json").read_text())["experiments"].values()} == {
        entry["dir"], "."}


def test_compose_gives_confs_configuration_inside_a_hydra_app_of_another_config_dir(tmp_path):
    """``pipeline.config.compose`` (the defaults, notebooks) composes conf/ even inside a Hydra
    context whose config dir is another (here a copy of conf/ with another preload), and leaves that
    context as it was."""
    import shutil

    from hydra import compose as hydra_compose, initialize_config_dir

    from pipeline.config import CONF_DIR, compose

    other = tmp_path / "conf"
    shutil.copytree(CONF_DIR, other)
    hertz = other / "joint" / "hertz.yaml"
    hertz.write_text(hertz.read_text().replace("preload: 140.0", "preload: 200.0"))
    with initialize_config_dir(config_dir=str(other), version_base=None):
        assert hydra_compose(config_name="config").joint.preload == 200.0
        assert compose().joint.preload == 140.0
        assert compose(["joint.preload=105"]).joint.preload == 105.0
        assert hydra_compose(config_name="config").joint.preload == 200.0  # the context is as it was
    assert compose().joint.preload == 140.0


def test_a_whole_number_for_a_float_key_finds_its_experiment(tmp_path):
    """``load(..., **{"cutting.ks": 2000})`` (README's form) names the experiment run with
    cutting.ks=2000: the configuration reads it as 2000.0, and so does the lookup (the id
    hashes the values' JSON, where 2000 and 2000.0 differ), so it opens that experiment
    itself, not a fuzzy match with a warning."""
    import warnings

    root = tmp_path / "data"
    quiet(make_cfg(f"store.root={root}", "stage=slop", "cutting.ks=2000"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = pipeline.load("slop", feed=0.04, root=root, **{"cutting.ks": 2000})
    assert "ks: 2000.0" in ds.attrs["config"]


def test_discard_removes_only_an_empty_experiment_as_created_and_not_in_use(tmp_path):
    """``Catalog.discard``, what a failed run calls for the experiment it created: its record, entry,
    lock files and empty folders go; an experiment held by another run, one that records a stage,
    one whose folder holds a store or any other file, or one made again since, stays."""
    from pipeline.experiment_store import Catalog, in_use

    root = tmp_path / "data"
    catalog = Catalog(root)

    def made(*overrides):
        eid, folder, entry, new = catalog.ensure(make_cfg(f"store.root={root}", *overrides))
        assert new and not catalog.ensure(make_cfg(f"store.root={root}", *overrides))[3]
        (folder / "feed-0.04").mkdir()
        (folder / "feed-0.04" / "slop.zarr.lock").write_text("")  # a stage's lock, taken before it failed
        return eid, folder, dict(entry)

    def listed():
        return set(json.loads((root / "catalog.json").read_text())["experiments"])

    eid, folder, entry = made()  # the defaults, at the root
    assert folder == root and catalog.discard(eid, entry)
    assert sorted(p.name for p in root.iterdir()) == [".locks", "catalog.json", "catalog.json.lock"]
    eid, folder, entry = made("cutting.ks=2000")
    assert not catalog.discard(eid, {**entry, "created": "2000-01-01T00:00:00"})  # not the one it made
    with in_use(root, eid):
        assert not catalog.discard(eid, entry)
    assert catalog.discard(eid, entry) and not (root / "experiments").exists() and listed() == set()
    for name in ("feed-0.04/slop.zarr", "feed-0.04/figures/fig.png", "notes.txt"):
        eid, folder, entry = made("cutting.ks=2000")
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.mkdir() if name.endswith(".zarr") else path.write_text("x")
        assert not catalog.discard(eid, entry) and listed() == {eid} and path.exists()
        shutil.rmtree(folder)
        gc(root, remove=[eid], echo=lambda *_: None)
    eid, folder, entry = made("cutting.ks=2500")
    catalog.record(eid, [("linearize", None, {"key": "k", "complete": True, "numbers": {}, "bytes": 0}, None)])
    assert not catalog.discard(eid, entry) and (folder / "experiment.json").is_file()


def _store_files(root):
    """Every file and folder of a store root but the in-use locks and the shared caches' lock files."""
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                  if ".locks" not in p.parts and "cache" not in p.parts)


@pytest.mark.parametrize("overrides, interrupted", [([], False), (["cutting.ks=2000"], False), ([], True)],
                         ids=["defaults at the root", "experiments/", "interrupted"])
def test_a_run_refused_once_its_experiment_is_placed_leaves_no_experiment(tmp_path, monkeypatch, overrides,
                                                                          interrupted):
    """A refusal that comes after the run created its experiment (here a stage run alone without its
    inputs) left the experiment behind, empty: listed with nothing complete, its experiment.json and
    catalogue entry (and the folder's lock files) kept. The run takes back what it created; so does
    a run interrupted (Ctrl-C) before anything was written."""
    from dataclasses import replace

    import stages.slop
    from pipeline.context import MissingInput

    def ctrl_c(ctx):
        raise KeyboardInterrupt

    if interrupted:
        monkeypatch.setattr(stages.slop, "STAGE", replace(stages.slop.STAGE, run=ctrl_c))
    root = tmp_path / "data"
    said = []
    with pytest.raises(KeyboardInterrupt if interrupted else MissingInput,
                       match=None if interrupted else "lobes cache holds no loads"):  # at once: no grid to shrink
        run(make_cfg(f"store.root={root}", "stage=slop", "alone=true", *overrides), echo=said.append)
    assert json.loads((root / "catalog.json").read_text())["experiments"] == {}
    assert _store_files(root) == ["catalog.json", "catalog.json.lock"]  # no experiment.json, feed-*/, experiments/
    assert len(pipeline.experiments(root=root)) == 0
    folder = root / "experiments" / "cutting.ks=2000" if overrides else root
    assert f"({folder}) removed again: this run created it and failed before writing anything into it" in said[-1]


def test_a_failed_run_keeps_an_experiment_it_did_not_create_another_run_uses_or_that_holds_anything(
        tmp_path, monkeypatch):
    """Taking an empty experiment back never removes one that existed before the run, one another
    run of it holds (its in-use lock, as gc respects it), or one whose folder holds a store or any
    file but its record and lock files."""
    from dataclasses import replace

    import stages.slop
    from pipeline.config import ConfigError
    from pipeline.context import MissingInput
    from pipeline.experiment_store import Catalog, identity_params, in_use

    root = tmp_path / "data"

    def failing(*overrides):
        cfg = make_cfg(f"store.root={root}", *QUICK, "stage=slop", "alone=true", *overrides)
        with pytest.raises(ConfigError):
            quiet(cfg)
        return cfg

    def listed():
        return set(json.loads((root / "catalog.json").read_text())["experiments"])

    before = make_cfg(f"store.root={root}", *QUICK, "cutting.ks=2000")
    eid, folder, _, new = Catalog(root).ensure(before)  # an empty experiment from before this run
    assert new and not Catalog(root).ensure(before)[3]
    failing("cutting.ks=2000")
    assert listed() == {eid} and (folder / "experiment.json").is_file()

    used = make_cfg(f"store.root={root}", *QUICK, "cutting.ks=2500")
    used_id = pipeline.experiment_store.experiment_id(identity_params(used))
    with in_use(root, used_id):  # another run of that experiment, about to take it
        failing("cutting.ks=2500")
    assert listed() == {eid, used_id}

    def writes(name):  # a stage that wrote something, then failed before it finished
        def stage(ctx):
            path = ctx.feed_dir() / name
            path.mkdir(parents=True) if name.endswith(".zarr") else (path.parent.mkdir(parents=True),
                                                                     path.write_text("x"))
            raise MissingInput("failed after writing")
        return stage

    for ks, name in ((3000, "slop.zarr"), (3500, "figures/fig.png")):
        monkeypatch.setattr(stages.slop, "STAGE", replace(stages.slop.STAGE, run=writes(name)))
        cfg = failing(f"cutting.ks={ks}")
        assert (context(cfg).feed_dir() / name).exists()
        assert context(cfg).experiment_id in listed()
    assert len(listed()) == 4


def test_a_refused_command_line_run_and_failed_multirun_jobs_leave_no_experiment(tmp_path):
    """`stage=study study=preload cluster.address=...` with no scheduler there exited 2 with a clear
    message, yet `list` showed the experiment it had created, with nothing complete; every job of a
    multirun that fails takes its own experiment back as well."""
    root = tmp_path / "data"
    left = ["catalog.json", "catalog.json.lock"]
    proc = cli("stage=study", "study=preload", "cluster.address=tcp://127.0.0.1:1", "cluster.connect_timeout=1",
               f"store.root={root}", timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "cluster.address='tcp://127.0.0.1:1': no dask scheduler answered" in proc.stderr
    assert "a local cluster (cluster.n_workers processes)" in proc.stderr  # what a study's local cluster is
    assert "Traceback" not in proc.stderr
    from pipeline.experiment_store import experiment_id, identity_params

    defaults = experiment_id(identity_params(make_cfg()))  # the experiment of the defaults, at the root
    assert f"experiment {defaults} ({root}) removed again" in proc.stdout
    assert _store_files(root) == left
    assert len(pipeline.experiments(root=root)) == 0  # the table `python -m pipeline list` prints
    multi = cli("-m", "stage=slop", "alone=true", "cutting.ks=2000,2500", f"store.root={root}",
                f"hydra.sweep.dir={tmp_path / 'multirun'}")
    assert multi.returncode == 2, multi.stderr[-2000:]
    assert "[  multirun] 2 jobs, 2 failed" in multi.stdout and multi.stdout.count("removed again") == 2
    assert _store_files(root) == left


def test_an_experiment_a_run_made_again_after_a_gc_is_taken_back_when_the_run_fails(tmp_path, monkeypatch):
    """The run found its experiment, a gc removed it before the run took its in-use lock, and the run
    made it again (``_still_there``): that one is the run's own, and goes when the run fails."""
    from contextlib import contextmanager

    from pipeline import run as run_module
    from pipeline.context import MissingInput
    from pipeline.experiment_store import Catalog

    root = tmp_path / "data"
    cfg = make_cfg(f"store.root={root}", "stage=slop", "alone=true", "cutting.ks=2000")
    eid = Catalog(root).ensure(cfg)[0]  # from before the run: not the run's to remove
    real = run_module.in_use

    @contextmanager
    def gc_first(root_, eid_):
        assert gc(root_, remove=[eid_], echo=lambda *_: None) == [eid_]
        with real(root_, eid_):
            yield

    monkeypatch.setattr(run_module, "in_use", gc_first)
    with pytest.raises(MissingInput):
        quiet(cfg)
    assert eid not in json.loads((root / "catalog.json").read_text())["experiments"]
    assert not (root / "experiments").exists()


def test_the_defaults_experiment_a_gc_removed_before_the_run_took_it_is_made_again_at_the_root(tmp_path,
                                                                                                monkeypatch):
    """A run of the defaults (the command line's ``own_defaults``: its overrides name no identity key)
    placed its experiment at the root; a gc removed it before the run took its in-use lock, and by then
    this process's and the catalogue's defaults were for another conf/ (conf/ edited while the run
    waited: its digest changed). The run made the experiment again without ``own_defaults``: the
    defaults composed from conf/ anew, not the run's, so it came back under ``experiments/`` and the
    root's place stayed empty. Made again by the run's own placement, it is where the first one was.
    The race is played in order, in one process: gc runs inside the run's ``in_use``."""
    from contextlib import contextmanager

    from pipeline import experiment_store as es, run as run_module

    root = tmp_path / "data"
    cfg = make_cfg(f"store.root={root}", *QUICK, "stage=linearize")
    monkeypatch.setattr(es, "_DEFAULTS", {})  # this process has not composed the defaults yet
    real = run_module.in_use
    first = {}

    @contextmanager
    def gc_first(root_, eid_):
        cat = json.loads((root / "catalog.json").read_text())
        first.update(cat["experiments"][eid_])
        assert gc(root_, remove=[eid_], echo=lambda *_: None) == [eid_]
        monkeypatch.setattr(es, "conf_digest", lambda: "conf/ edited since")
        with real(root_, eid_):
            yield

    monkeypatch.setattr(run_module, "in_use", gc_first)
    run(cfg, echo=lambda *_: None, own_defaults=True)
    assert first["dir"] == "."
    (entry,) = json.loads((root / "catalog.json").read_text())["experiments"].values()
    assert entry["dir"] == ".", entry["dir"]
    assert (root / "experiment.json").is_file() and not (root / "experiments").exists()


def test_gc_keeps_a_cache_a_run_holds_and_still_forgets_what_it_removed(tmp_path):
    """A run of a new experiment holds a shared cache (its linearize stage) before its catalogue entry
    records it; a gc of the only experiment that recorded it then found the cache unused, failed to lock
    it and raised StoreBusy (a traceback on the command line) after removing the experiment's folder and
    before writing the catalogue: `list` went on listing an experiment whose results were gone."""
    from filelock import FileLock

    root = tmp_path / "data"
    cfg = make_cfg(f"store.root={root}", *QUICK, "stage=slop", "cutting.ks=2000")
    quiet(cfg)
    eid, folder = context(cfg).experiment_id, context(cfg).experiment_dir
    lin, lobes = store_path(cfg, "linearization"), store_path(cfg, "lobes")
    held = FileLock(f"{lin}.lock", thread_local=False)  # what another run's linearize stage holds
    held.acquire(timeout=0)
    said = []
    try:
        removed = gc(root, remove=[eid], echo=said.append)
    finally:
        held.release()
    assert removed == [eid]
    assert not folder.exists()
    assert json.loads((root / "catalog.json").read_text())["experiments"] == {}  # what gc did, recorded
    assert lin.exists() and any("kept the cache" in s and "a run is using it" in s for s in said), said
    assert not lobes.exists()  # the unused cache no run held went
    proc = cli("list", f"store.root={root}")
    assert proc.returncode == 0 and "0 experiments" in proc.stdout, proc.stdout + proc.stderr


def test_the_gc_command_given_for_a_store_root_with_a_space_works_when_pasted(tmp_path):
    """The index and gc's own messages give the command that removes a damaged record; on a store root with
    a space the root was pasted unquoted, and the shell split it into two arguments."""
    import shlex

    root = tmp_path / "my data"
    folder, eid, page = index_with_a_damaged_record(root)
    rel = folder.relative_to(root).as_posix()
    command = f"python -m pipeline gc --root {shlex.quote(str(root))} --remove {rel}"
    assert command in page
    said = []
    gc(root, remove=[eid], echo=said.append)  # by its id: refused, naming the command to give
    assert any(command in s for s in said), said
    proc = subprocess.run([sys.executable, *shlex.split(command)[1:]], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert not folder.exists()


@pytest.mark.parametrize("overrides,rel", [(["cutting.ks=2000"], "experiments/cutting.ks=2000"), ([], ".")])
def test_a_run_killed_between_the_record_and_the_catalogue_keeps_its_folder(tmp_path, monkeypatch, overrides, rel):
    """A run killed after writing its new experiment's experiment.json and before the catalogue: the next
    run found the folder taken and made another, `<name>-<id>` (the defaults' experiment left the root for
    experiments/defaults), and the first stayed behind, unlisted, holding a record of the same id."""
    from pipeline.experiment_store import Catalog

    root = tmp_path / "data"
    Catalog(root).ensure(make_cfg(f"store.root={root}", "cutting.ks=2500"))  # a catalogue exists
    cfg = make_cfg(f"store.root={root}", *overrides)

    def killed(self, cat):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(Catalog, "write", killed)
        with pytest.raises(KeyboardInterrupt):
            Catalog(root).ensure(cfg)
    assert (root / rel / "experiment.json").is_file()
    eid, folder, _, new = Catalog(root).ensure(cfg)
    assert new and folder == root / rel
    records = [p for p in root.rglob("experiment.json") if json.loads(p.read_text())["id"] == eid]
    assert records == [root / rel / "experiment.json"]


def test_stack_along_a_list_key_is_refused_naming_it(tmp_path):
    """impact.peak_forces is a list per experiment: the stack failed with a TypeError (unhashable list);
    refused naming the key."""
    root = tmp_path / "data"
    for peaks in ("[50,500]", "[100,1000]"):
        quiet(make_cfg(f"store.root={root}", *QUICK, "stage=slop", f"impact.peak_forces={peaks}",
                       "impact.durations=[2,2]"))
    with pytest.raises(ValueError, match=r"along='impact.peak_forces': a list-valued key"):
        pipeline.stack("slop", along="impact.peak_forces", feed=0.04, root=root)


def test_a_linearization_cache_of_the_modes_before_overdamped_pairing_is_not_grown(tmp_path, monkeypatch):
    """modes() pairs an overdamped mode's two real eigenvalues since f027d8e (before: one of them alone,
    zeta = 1); the linearization cache stores natural_frequency and damping_ratio, and a run needing higher
    loads grows it, keeping the rows it holds. A cache of the code before (format 2) was grown with
    the new rows beside its old ones: one cache, two answers for one mode (zeta 1 up to 175 N, 8.3 above),
    read by the lobes' band check and refinement. Its format makes such a cache another one."""
    import dataclasses

    import stages.linearize
    from pipeline import surface
    from pipeline.physics.structure import modes
    from pipeline.run import run

    heavy = [f"store.root={tmp_path / 'data'}", "stage=linearize", "structure.b1=9e5", "structure.b2=2e5"]

    def modes_before(structure, k):  # an overdamped mode was zeta = 1
        fn, zeta = modes(structure, k)
        return fn, np.minimum(zeta, 1.0)

    with monkeypatch.context() as m:  # the cache as the code before made it, at feed 0.02
        m.setattr(surface, "modes", modes_before)
        m.setattr(stages.linearize, "STAGE", dataclasses.replace(stages.linearize.STAGE, format=2))
        run(make_cfg(*heavy, "feed=0.02"), echo=lambda *_: None)
    cfg = make_cfg(*heavy, "feed=0.04")  # higher loads: the cache grows
    run(cfg, echo=lambda *_: None)
    lin = open_store(cfg, "linearize")
    fn, zeta = modes(context(cfg).model.structure, lin.stiffness.transpose("load", "joint").values)
    np.testing.assert_array_equal(lin.damping_ratio.transpose("load", "mode").values, zeta)
    assert (zeta > 1).all(axis=0).any()  # the overdamped mode, at every load
