"""The runner and the cache: reuse across feeds, stale caches, output lines, the contract."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from pipeline.run import run
from stages import plan

from .conftest import CONF, open_store, run_stages, store_path


def quiet(cfg):
    lines = []
    return run(cfg, echo=lines.append), lines


def test_plan_brings_dependencies_first():
    assert plan("slop") == ["linearize", "lobes", "slop"]
    assert plan("linearize") == ["linearize"]
    assert plan("all")[:3] == ["linearize", "lobes", "slop"]


def test_new_feed_computes_only_loads_above_the_cached_maximum(cfg_factory):
    # small grid: chip widths 0.5..5 mm step 0.1, load step 1 N
    r1, lines = quiet(cfg_factory("feed=0.04", "stage=slop"))
    n1 = r1["linearize"].numbers["computed"]
    assert n1 == int(np.ceil(350 / 1.0)) + 1  # loads 0..350 N (Ks b h sin(beta) at b = 5 mm)
    assert r1["linearize"].numbers["reused"] == 0
    # a larger feed: only the loads above 350 N, up to 1400 N, are new
    r2, _ = quiet(cfg_factory("feed=0.16", "stage=slop"))
    assert r2["linearize"].numbers == {"computed": 1400 - 350, "reused": n1, "seconds": r2["linearize"].numbers["seconds"]}
    assert r2["lobes"].numbers["computed"] == 1400 - 350
    assert r2["lobes"].numbers["reused"] == n1
    # an equal or lower maximum computes nothing
    for feed in (0.16, 0.08, 0.02):
        r3, _ = quiet(cfg_factory(f"feed={feed}", "stage=slop"))
        assert r3["linearize"].numbers["computed"] == 0
        assert r3["lobes"].numbers["computed"] == 0
        assert r3["linearize"].numbers["reused"] == 1401
    # the reused surface is the one a cold run at that feed computes
    cold_cfg = cfg_factory("feed=0.08", "stage=slop")
    cold_cfg.store.root = cold_cfg.store.root + "-cold"
    quiet(cold_cfg)
    warm = open_store(cfg_factory("feed=0.08"), "slop")
    cold = open_store(cold_cfg, "slop")
    xr.testing.assert_equal(warm.stable, cold.stable)
    xr.testing.assert_allclose(warm.b_crit, cold.b_crit)


def test_a_stage_run_alone_refuses_inputs_its_input_stages_did_not_make(cfg_factory):
    """alone=true (what DVC runs): a stage reads its inputs and computes none of
    them; a cache short of what it needs is refused naming the stage to run, and
    nothing is written."""
    from pipeline.context import MissingInput

    quiet(cfg_factory("feed=0.04", "stage=slop"))  # caches up to 350 N
    lobes = store_path(cfg_factory(), "lobes")
    before = sorted(p.name for p in lobes.rglob("*"))
    with pytest.raises(MissingInput, match=r"linearize cache holds loads up to 350 N; this stage needs loads up to "
                                           r"1400 N.*run stage=linearize first"):
        quiet(cfg_factory("feed=0.16", "stage=lobes", "alone=true"))
    assert sorted(p.name for p in lobes.rglob("*")) == before
    with pytest.raises(MissingInput, match=r"lobes cache holds loads 0\.\.350 N.*run stage=lobes first"):
        quiet(cfg_factory("feed=0.16", "stage=slop", "alone=true"))
    assert not store_path(cfg_factory("feed=0.16"), "slop").exists()
    # in DVC's order each stage finds what it needs
    for stage in ("linearize", "lobes", "slop"):
        quiet(cfg_factory("feed=0.16", f"stage={stage}", "alone=true"))
    assert store_path(cfg_factory("feed=0.16"), "slop").exists()
    # on the command line (not alone) a stage brings its inputs up to date first
    r, _ = quiet(cfg_factory("feed=0.2", "stage=slop"))
    assert r["linearize"].numbers["computed"] > 0


def test_changed_structure_never_reuses_a_stale_cache(cfg_factory):
    quiet(cfg_factory("stage=slop"))
    first = store_path(cfg_factory(), "linearization")
    r, lines = quiet(cfg_factory("stage=slop", "structure.mass=120"))
    assert r["linearize"].numbers["reused"] == 0
    assert r["lobes"].numbers["reused"] == 0
    # a new cache beside the first, which stays (another experiment uses it); the run says why
    note = next(line for line in lines if line.startswith("[ linearize] note:"))
    assert "new cache" in note and "structure.mass" in note
    assert store_path(cfg_factory("structure.mass=120"), "linearization") != first and first.is_dir()
    ds = open_store(cfg_factory("structure.mass=120"), "linearization")
    assert "mass: 120" in ds.attrs["config"]
    # the heavier slide has lower natural frequencies than the 85 kg one
    assert float(ds.natural_frequency.sel(load=0, mode=1)) < 76.0
    # a cutting coefficient changes the lobes but not the linearizations
    r, _ = quiet(cfg_factory("stage=slop", "structure.mass=120", "cutting.ks=3000"))
    assert r["linearize"].numbers["computed"] == 0
    assert r["lobes"].numbers["reused"] == 0


def test_stores_follow_the_contract_and_no_temporary_is_left(cfg_factory, tmp_path):
    cfg = cfg_factory("stage=slop")
    quiet(cfg)
    root = Path(cfg.store.root)
    assert not list(root.rglob("*.tmp-*")) and not list(root.rglob("*.old-*"))
    proc = subprocess.run([sys.executable, "-m", "pipeline", "check", str(root)], capture_output=True, text=True,
                          cwd=CONF.parent)
    assert proc.returncode == 0, proc.stdout
    assert ", 0 problems" in proc.stdout
    lin = open_store(cfg, "linearization")
    for name, var in {**lin.data_vars, **lin.coords}.items():
        assert "units" in var.attrs and "long_name" in var.attrs, name
    assert "pipeline_version" in lin.attrs and "input_key" in lin.attrs
    # the cache is not keyed by the feed, and its configuration does not name one
    assert not any(line.startswith(("feed:", "stage:")) for line in lin.attrs["config"].splitlines())
    slop_cfg = open_store(cfg, "slop").attrs["config"]
    assert "feed: 0.04" in slop_cfg.splitlines()


def test_command_line_prints_each_stage(tmp_path):
    root = tmp_path / "data"
    proc = subprocess.run([sys.executable, "-m", "pipeline", f"store.root={root}", "stage=slop",
                           "grid.spindle_speed.step=60", "grid.chip_width.step=0.25", "lobes.df=1"],
                          cwd=CONF.parent, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for stage in ("linearize", "lobes", "slop"):
        line = next(l for l in proc.stdout.splitlines() if f"[{stage:>10}]" in l)
        assert " s -> " in line and str(root) in line
    assert "loads computed" in proc.stdout


def test_notebook_loader_opens_each_dataset_by_name(cfg_factory):
    import pytest

    import pipeline

    cfg = cfg_factory("stage=slop", "feed=0.08")
    quiet(cfg)
    root = cfg.store.root
    slop = pipeline.load("slop", feed=0.08, root=root)
    assert slop.stable.dims == ("chip_width", "spindle_speed")
    assert slop.attrs["feed"] == 0.08
    assert set(pipeline.load("lobes", root=root).b_lim.dims) == {"load", "spindle_speed"}
    assert "natural_frequency" in pipeline.load("linearization", root=root)
    with pytest.raises(ValueError, match="needs the feed"):
        pipeline.load("slop", root=root)
    with pytest.raises(FileNotFoundError, match="run `python -m pipeline"):
        pipeline.load("slop", feed=0.5, root=root)
    # a feed a hair off the one run: both as their folders name them (with %g both read 0.08)
    with pytest.raises(FileNotFoundError, match=r"has feeds 0\.08 mm/rev; run `python -m pipeline feed=0\.080000001`"):
        pipeline.load("slop", feed=0.080000001, root=root)
    with pytest.raises(ValueError, match="unknown dataset 'slopp': allowed are .*robust"):
        pipeline.load("slopp", root=root)
    # a feed given for a dataset that has none is refused, not ignored (it read as "the lobes at 0.16")
    for name in ("lobes", "linearization", "impact", "study"):
        with pytest.raises(ValueError, match=f"load\\('{name}', feed=0.16\\): {name} does not depend on the feed"):
            pipeline.load(name, feed=0.16, root=root)


@pytest.mark.slow
def test_multirun_feeds_share_one_cache(tmp_path):
    root = tmp_path / "data"
    proc = subprocess.run([sys.executable, "-m", "pipeline", "-m", "feed=0.08,0.04,0.02", "stage=slop",
                           f"store.root={root}", "grid.spindle_speed.step=60", "grid.chip_width.step=0.25",
                           "lobes.df=1"], cwd=CONF.parent, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    from .conftest import make_cfg

    for feed in ("0.08", "0.04", "0.02"):
        assert store_path(make_cfg(f"feed={feed}", f"store.root={root}", "grid.spindle_speed.step=60",
                                   "grid.chip_width.step=0.25", "lobes.df=1"), "slop").is_dir()
    lines = [l for l in proc.stdout.splitlines() if "[ linearize]" in l]
    assert len(lines) == 3
    assert "0 reused" in lines[0]
    assert all(l.split("]")[1].strip().startswith("0 loads computed") for l in lines[1:])


def test_a_writer_killed_between_its_renames_loses_nothing(cfg_factory):
    """The window of write_atomic where the old store is moved aside and the new one
    not yet in place: the next run restores the old store and drops the leftovers."""
    import shutil

    cfg = cfg_factory("stage=slop")
    quiet(cfg)
    path = store_path(cfg, "slop")
    dead = 2**22 + 12345  # a PID that is not running
    path.rename(path.with_name(f"{path.name}.old-{dead}"))
    shutil.copytree(path.with_name(f"{path.name}.old-{dead}"), path.with_name(f"{path.name}.tmp-{dead}"))
    res = run_stages(cfg, "slop")["slop"]  # restores the old store under its lock, finds it up to date
    assert "up to date" in res.summary
    restored = open_store(cfg, "slop")
    assert "stable" in restored
    assert not list(path.parent.glob("slop.zarr.*-*"))


def test_a_second_writer_of_the_same_sweep_store_is_refused(tmp_path):
    import pytest

    from pipeline.store import StoreBusy, lock

    target = tmp_path / "feed-0.04" / "timedomain.zarr"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from pipeline.store import lock\n"
        f"with lock({str(target)!r}, wait=0):\n    print('locked', flush=True); time.sleep(30)")],
        stdout=subprocess.PIPE, text=True, cwd=CONF.parent)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(StoreBusy, match="being written by another run"):
            with lock(target, wait=0):
                pass
    finally:
        holder.kill()
        holder.wait()
    with lock(target, wait=0):  # released when its holder died
        pass


def test_the_report_marks_what_another_configuration_made(cfg_factory):
    """pipeline/report.py compares each store's, stage line's and figure record's
    key with the one this run's configuration gives: figures drawn at another
    ``figures.dpi`` (not part of the experiment's identity, so the same
    experiment and report) and a store whose recorded key is not the run's are
    marked; what matches is not."""
    import re

    import xarray as xr

    from pipeline import report
    from pipeline.store import lock, write_atomic

    from .conftest import context

    feeds = "figures.feeds=[0.04]"
    quiet(cfg_factory("stage=figures", "figures.dpi=30", feeds))
    page = store_path(cfg_factory(), "slop").parent / "report.html"
    html = page.read_text()
    assert 'class="stale"' not in html and "another configuration" not in html
    assert html.count("<figure") >= 6

    cfg = cfg_factory("stage=slop", "figures.dpi=31", feeds)  # the same experiment, another figures key
    quiet(cfg)
    assert page.read_text().count('<figure class="stale">') == html.count("<figure")
    html = page.read_text()
    assert html.count("drawn from another configuration than this run's") == html.count("<figure")
    rows = {m.group(1): m.group(0) for m in re.finditer(r"<tr[^>]*><td>(\w+)</td>.*?</tr>", html)}
    assert 'class="stale"' in rows["figures"] and "(made from another configuration" in rows["figures"]
    assert all('class="stale"' not in rows[s] for s in ("linearize", "lobes", "slop"))
    assert "These numbers were made from another configuration" not in html

    # one stale store: slop.zarr recorded with another key (as another configuration or format left it)
    path = store_path(cfg, "slop")
    ds = xr.open_zarr(path, consolidated=None, chunks=None).load()
    assert ds.attrs["input_key"] == context(cfg).key("slop")
    ds.attrs["input_key"] = "0" * len(ds.attrs["input_key"])
    with lock(path):
        write_atomic(ds, path)
    report.write(context(cfg))
    html = page.read_text()
    section = re.search(r"<h2>SLOP map</h2>\s*(.*?)<table>", html, re.S)
    assert section and "These numbers were made from another configuration than this run's: slop.zarr" in \
        section.group(1), html
    assert html.count("These numbers were made from another configuration") == 1


def test_a_first_run_compiles_the_kernels_in_a_second_process(cfg_factory, monkeypatch, tmp_path):
    """On a cold cache each integrating stage's kernel is compiled by a second
    process (pipeline.compile) while the run does its other stages; a kernel
    whose cache entry is there and newer than its source starts nothing."""
    import numpy as np

    from pipeline import compile as compile_kernels
    from pipeline.physics.integrator import free_response
    from pipeline.timedomain import warm_kernel
    from pipeline.run import COMPILES, _compile_jobs

    from .conftest import context

    ctx = context(cfg_factory())
    jobs = _compile_jobs(ctx, ["linearize", "lobes", "slop", "timedomain", "impact"])
    assert set(jobs) == {"sweep", "impact"} and set(COMPILES.values()) == set(jobs)
    assert _compile_jobs(ctx, ["linearize", "lobes", "slop"]) == {}
    warm_kernel(*jobs["sweep"])  # run (and so cache) both kernels here
    free_response(*jobs["impact"], q0=np.zeros(2), v0=np.zeros(2), dt=1e-5, n_steps=2)
    for kind, payload in jobs.items():
        assert compile_kernels.cached(kind, payload), kind
    assert compile_kernels.start(jobs).proc is None
    # a kernel whose cache entry is missing or stale (a fresh clone, a pull that changed it): compiled ahead
    monkeypatch.setattr(compile_kernels, "cached", lambda kind, payload: kind != "impact")
    compiling = compile_kernels.start(jobs)
    assert compiling.pending == {"impact"}
    assert compiling.wait("impact") is True  # it ran the kernel (loading it from the cache here) and said so
    assert compiling.wait("sweep") is None
    compiling.stop()
    monkeypatch.setattr(compile_kernels, "cached", lambda kind, payload: False)
    compiling = compile_kernels.start(jobs)
    assert compiling.wait("sweep") is True and compiling.wait("impact") is True  # in order, in one process
    compiling.stop()
    # a job whose process fails says nothing: the stage compiles for itself
    compiling = compile_kernels.start({"impact": ("not a structure", None)})
    assert compiling.wait("impact") is False
    compiling = compile_kernels.start({"impact": jobs["impact"]})
    compiling.stop()  # a run that ends first kills what is still compiling
    assert compiling.proc is None and compiling.wait("impact") is None
