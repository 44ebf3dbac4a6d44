"""Stage `timedomain`: the store contract, resume after SIGKILL, refusal to mix
configurations, cluster errors, bad input, a worker dying mid-task (docs/model.md section 7).

The sweeps here are small plumbing grids (a coarse dt where only the plumbing
matters); the physics of one cut is tested in tests/physics/test_simulate.py.
"""
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import zarr

import pipeline.cluster
from pipeline.config import ConfigError
from pipeline.physics.joints import HertzJoint
from pipeline.physics.cut import simulate_cuts
from pipeline.physics.structure import Slide
from pipeline.run import run as run_pipeline
from pipeline.timedomain import TEST_CRASH_ENV
from stages import timedomain

from ..conftest import REPO, SWEEP_GRID, context, make_cfg, store_path

DATA_VARS = [*timedomain.VARIABLES, "done"]

#: the small sweep grid at dt 2e-4 s (50 steps/rev at 6000 rpm)
PLUMBING = [*SWEEP_GRID, "timedomain.dt=2e-4"]


def cfg_at(root, *overrides):
    return make_cfg(f"store.root={root}", "stage=timedomain", *PLUMBING, *overrides)


def run_sweep(cfg):
    return timedomain.STAGE.run(context(cfg))


def load(cfg) -> xr.Dataset:
    return xr.open_zarr(store_path(cfg, "timedomain"), consolidated=True).load()


def assert_same_results(a: xr.Dataset, b: xr.Dataset):
    for name in DATA_VARS:
        xr.testing.assert_identical(a[name], b[name])


def tree(path: Path) -> dict:
    return {str(p.relative_to(path)): (p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The plumbing sweep, run once without disturbance: (cfg, result, dataset)."""
    cfg = cfg_at(tmp_path_factory.mktemp("reference") / "data")
    res = run_sweep(cfg)
    return cfg, res, load(cfg)


def test_store_follows_the_contract(reference):
    cfg, res, ds = reference
    assert res.numbers["computed"] == 110 and res.numbers["already_done"] == 0
    assert res.numbers["chunks"] == res.numbers["chunks_run"] == 9
    proc = subprocess.run([sys.executable, "-m", "pipeline", "check", cfg.store.root], capture_output=True,
                          text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stdout
    assert ", 0 problems" in proc.stdout
    assert dict(ds.sizes) == {"chip_width": 10, "spindle_speed": 11}
    assert ds.chip_width.attrs["units"] == "mm" and ds.spindle_speed.attrs["units"] == "rpm"
    np.testing.assert_allclose(ds.spindle_speed, np.arange(3000, 6001, 300))
    np.testing.assert_allclose(ds.chip_width, np.arange(0.5, 5.01, 0.5))
    units = {"max_deflection": "m", "amplitude": "m", "chatter_frequency": "Hz", "lost_contact": "1",
             "stable": "1", "done": "1"}
    for name, unit in units.items():
        assert ds[name].dims == ("chip_width", "spindle_speed")
        assert ds[name].attrs["units"] == unit and ds[name].attrs["long_name"]
    for name in ("lost_contact", "stable", "done"):
        assert ds[name].dtype == bool
    assert ds.attrs["config"].startswith("feed: 0.04") and ds.attrs["pipeline_version"]
    assert ds.attrs["input_key"] == context(cfg).key("timedomain")
    assert bool(ds.done.all())
    assert np.isfinite(ds.max_deflection).all() and np.isfinite(ds.amplitude).all()
    assert 0 < float(ds.stable.mean()) < 1  # the grid crosses the stability boundary
    # the zarr chunks are the task blocks, and the metadata are consolidated
    path = store_path(cfg, "timedomain")
    for name in DATA_VARS:
        assert zarr.open_array(str(path / name), mode="r").chunks == (4, 4)
    assert zarr.open_consolidated(str(path), mode="r") is not None
    # a rerun finds everything done and starts no cluster
    again = run_sweep(cfg)
    assert again.numbers["computed"] == 0 and again.numbers["already_done"] == 110
    assert again.numbers["workers"] == "no workers needed"


def test_stage_passes_the_physics_in_si_units(reference):
    """A few stored cuts equal simulate_cuts called directly with the paper's values in SI."""
    _, _, ds = reference
    slide = Slide(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3)
    picks = [(0, 0), (4, 3), (9, 10), (6, 7)]
    n = np.array([float(ds.spindle_speed[j]) for _, j in picks])
    b = np.array([float(ds.chip_width[i]) for i, _ in picks]) * 1e-3
    out = simulate_cuts(slide, HertzJoint(k=7.55e9, preload=140.0), ks=3500e6,
                        direction=math.sin(math.radians(30.0)), feed=0.04e-3, speeds_rpm=n, chip_widths=b,
                        dt=2e-4, groove_depth=2.4e-3, r1=1.0, r0=1e-6, start="step")
    for k, (i, j) in enumerate(picks):
        for name in ("max_deflection", "amplitude", "stable", "lost_contact"):
            assert ds[name].values[i, j] == out[name][k], (name, i, j)


def test_results_do_not_depend_on_the_chunking(reference, tmp_path):
    _, _, ds = reference
    cfg = cfg_at(tmp_path / "data", "timedomain.chunk=3")
    assert run_sweep(cfg).numbers["chunks"] == 16
    assert_same_results(load(cfg), ds)


def cli(root, *overrides):
    return [sys.executable, "-m", "pipeline", "stage=timedomain", f"store.root={root}", *overrides]


#: slow enough to interrupt: 19 x 21 = 399 cuts in 49 blocks of 3 x 3, 600 revolutions each
#: (~14 ms per cut, ~3-4 s of sweep on 2 workers)
SLOW = ["timedomain.spindle_speed.step=150", "timedomain.chip_width.step=0.25", "timedomain.chunk=3",
        "timedomain.groove_depth=24"]


def done_count(path: Path) -> int:
    try:
        return int(np.count_nonzero(zarr.open_array(str(path / "done"), mode="r")[...]))
    except (FileNotFoundError, KeyError, ValueError, OSError):
        return 0  # template not there yet


def live_members(pgid: int) -> list[int]:
    """Processes of a process group that are not zombies (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def test_sigkill_then_rerun_computes_only_the_rest(tmp_path):
    root = tmp_path / "data"
    path = store_path(make_cfg(f"store.root={root}", "stage=timedomain", *SLOW), "timedomain")
    total = 399
    proc = subprocess.Popen(cli(root, *SLOW), cwd=REPO, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while done_count(path) < total // 5:  # some blocks written
            assert proc.poll() is None, "the sweep ended before it could be interrupted"
            assert time.monotonic() < deadline, "no progress"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the runner, the scheduler and the worker processes
        proc.wait()
    killed_at = done_count(path)
    assert 0 < killed_at < total, killed_at
    deadline = time.monotonic() + 10
    while live_members(proc.pid):  # nothing of the group survives (zombies aside)
        assert time.monotonic() < deadline, live_members(proc.pid)
        time.sleep(0.1)
    # done is written per block after its data: every done cut has its data
    ds = xr.open_zarr(path, consolidated=False).load()
    assert np.isfinite(ds.max_deflection.values[ds.done.values]).all()
    # a notebook's load refuses the interrupted sweep (its cuts not yet run read as unstable), and opens it on
    # request with what is not done as NaN
    import pipeline
    from pipeline.store import IncompleteStore

    params = {"timedomain.spindle_speed.step": 150.0, "timedomain.chip_width.step": 0.25,
              "timedomain.groove_depth": 24.0}
    # `list` shows the killed sweep as incomplete (the run never reached its own record of the stage)
    row = pipeline.experiments(root).set_index("feed").loc[0.04]
    assert row["incomplete"] == "timedomain" and "timedomain" not in row["complete"].split(), row
    listed = subprocess.run([sys.executable, "-m", "pipeline", "list", f"store.root={root}"], cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert listed.returncode == 0 and "same command resumes" in listed.stdout, listed.stdout
    with pytest.raises(IncompleteStore, match=rf"incomplete \({killed_at} of {total} done\).*incomplete=True"):
        pipeline.load("timedomain", feed=0.04, root=root, **params)
    part = pipeline.load("timedomain", feed=0.04, root=root, incomplete=True, **params).load()
    assert np.isnan(part.stable.values[~ds.done.values]).all()
    np.testing.assert_array_equal(part.stable.values[ds.done.values], ds.stable.values[ds.done.values])
    assert part.stable.attrs["units"] == ds.stable.attrs["units"]

    rerun = subprocess.run(cli(root, *SLOW), cwd=REPO, capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    m = re.search(r"(\d+) cuts computed .*?, (\d+) already done", rerun.stdout)
    assert m, rerun.stdout
    assert (int(m.group(1)), int(m.group(2))) == (total - killed_at, killed_at)

    ref_cfg = make_cfg(f"store.root={tmp_path / 'uninterrupted'}", "stage=timedomain", *SLOW)
    run_sweep(ref_cfg)
    resumed = xr.open_zarr(path, consolidated=True).load()
    assert bool(resumed.done.all())
    assert_same_results(resumed, load(ref_cfg))


@pytest.mark.parametrize("override", ["timedomain.dt=1e-4", "timedomain.spindle_speed.step=250",
                                      "structure.mass=90"])
def test_another_configuration_is_another_experiment(reference, override):
    """Results of another configuration go to their own experiment; the first sweep is untouched."""
    cfg, _, _ = reference
    path = store_path(cfg, "timedomain")
    before = tree(path)
    other = cfg_at(cfg.store.root, override)
    assert store_path(other, "timedomain") != path
    assert context(other).experiment_id != context(cfg).experiment_id
    assert tree(path) == before


def test_a_store_of_another_format_is_refused_and_untouched(reference, monkeypatch):
    """Within one experiment, a sweep written by another version of the stage is refused with the reason."""
    import dataclasses

    cfg, _, _ = reference
    path = store_path(cfg, "timedomain")
    before = tree(path)
    monkeypatch.setattr(timedomain, "STAGE", dataclasses.replace(timedomain.STAGE, format=99))
    with pytest.raises(ConfigError, match=r"format.*99 now.*Delete .*store\.root"):
        run_sweep(cfg)
    assert tree(path) == before


def test_a_chunk_beyond_the_grid_makes_one_block_of_the_grid(tmp_path, reference):
    """timedomain.chunk=100000 on the 10 x 11 grid: one block, its zarr chunks cut to the grid (made
    100000 x 100000 and written whole, they took 16 GiB before the first block was done)."""
    cfg = cfg_at(tmp_path / "data", "timedomain.chunk=100000")
    res = run_sweep(cfg)
    assert res.numbers["chunks"] == res.numbers["chunks_run"] == 1
    path = store_path(cfg, "timedomain")
    for name in DATA_VARS:
        assert zarr.open_array(str(path / name), mode="r").chunks == (11, 11)
    assert_same_results(load(cfg), reference[2])
    again = run_sweep(cfg_at(tmp_path / "data", "timedomain.chunk=1000"))  # the same block: no note of another
    assert again.numbers["already_done"] == 110 and "chunk 11 kept" not in again.summary


def test_unreachable_cluster_address_fails_fast_and_writes_nothing(tmp_path):
    root = tmp_path / "data"
    t0 = time.monotonic()
    proc = subprocess.run(cli(root, *PLUMBING, "cluster.address=tcp://127.0.0.1:1"), cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    elapsed = time.monotonic() - t0
    assert proc.returncode != 0
    assert "cluster.address='tcp://127.0.0.1:1'" in proc.stderr and "no dask scheduler answered" in proc.stderr
    # the way out names the local cluster this run would get (threads by default, not processes)
    assert "cluster.address=null for a local cluster (cluster.n_workers threads of this process)" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert elapsed < 12, elapsed  # 5 s connect timeout + the interpreter's start-up
    assert not list(root.rglob("timedomain.zarr*"))  # no store, no lock file
    assert not list(root.rglob("*.lock"))


def test_a_scheduler_without_workers_is_refused_after_the_connect_timeout_and_writes_nothing(tmp_path):
    """A scheduler that answers but has no worker: the run said nothing and sat at 0/110 cut/s forever."""
    from distributed import LocalCluster

    root = tmp_path / "data"
    with LocalCluster(n_workers=0, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address=":0") as empty:
        address = empty.scheduler_address
        t0 = time.monotonic()
        proc = subprocess.run(cli(root, *PLUMBING, f"cluster.address={address}", "cluster.connect_timeout=1"),
                              cwd=REPO, capture_output=True, text=True, timeout=60)
        elapsed = time.monotonic() - t0
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert f"cluster.address={address!r}" in proc.stderr and "has no workers" in proc.stderr
    assert f"dask worker {address}" in proc.stderr and "Traceback" not in proc.stderr
    assert "waiting up to 1 s" in proc.stdout + proc.stderr
    assert elapsed < 20, elapsed
    assert not list(root.rglob("timedomain.zarr*")) and not list(root.rglob("*.lock"))


@pytest.mark.parametrize("override,key", [
    ("timedomain.dt=1e-3", "timedomain.dt"),                       # 10 steps per revolution at 6000 rpm
    ("timedomain.chunk=0", "timedomain.chunk"),
    ("timedomain.spindle_speed.stop=2000", "timedomain.spindle_speed"),  # empty grid
    ("timedomain.chip_width.step=0", "timedomain.chip_width.step"),
    ("timedomain.start=kick", "timedomain.start"),
    ("timedomain.groove_depth=0.2", "timedomain.groove_depth"),     # 5 revolutions
])
def test_bad_input_is_refused_before_any_worker_starts(tmp_path, monkeypatch, override, key):
    def no_cluster(*_, **__):
        raise AssertionError("a cluster was started")

    monkeypatch.setattr(pipeline.cluster, "connect", no_cluster)
    root = tmp_path / "data"
    with pytest.raises(ConfigError, match=re.escape(key)):
        run_pipeline(cfg_at(root, override), echo=lambda *_: None)
    assert not root.exists()


def test_dead_worker_process_is_replaced_and_its_block_recomputed(reference, tmp_path, monkeypatch):
    _, _, ds = reference
    marker = tmp_path / "crashed"
    monkeypatch.setenv(TEST_CRASH_ENV, f"exit:{marker}")  # test-only hook: one task os._exit()s
    cfg = cfg_at(tmp_path / "data", "cluster.processes=true")
    res = run_sweep(cfg)
    assert marker.exists()  # a worker process did die mid-task
    assert res.numbers["computed"] == 110
    assert_same_results(load(cfg), ds)


def test_a_failing_task_on_the_thread_workers_is_retried(reference, tmp_path, monkeypatch):
    _, _, ds = reference
    marker = tmp_path / "failed"
    monkeypatch.setenv(TEST_CRASH_ENV, f"raise:{marker}")  # test-only hook: one task raises
    cfg = cfg_at(tmp_path / "data")  # the default: threads of this process
    assert not cfg.cluster.processes
    res = run_sweep(cfg)
    assert marker.exists()
    assert res.numbers["computed"] == 110
    assert_same_results(load(cfg), ds)



def test_the_local_cluster_keeps_its_housekeeping_off_the_kernels_cores(tmp_path):
    """distributed's defaults sample every worker thread's stack every 10 ms for the dashboard's
    profile, check the event loop every 20 ms and the system every 0.5 s: 5 % of a core idle, taken
    from the sweep's kernel threads on a 2-core machine. The local cluster runs without the profile
    and with the slower checks; the caller's own dask configuration is left as it was, also while the
    cluster runs."""
    import dask
    import distributed  # noqa: F401 - its configuration defaults

    from pipeline.cluster import connect

    before = dask.config.get("distributed.worker.profile.enabled")
    with connect(cfg_at(tmp_path / "data")) as client:
        assert dask.config.get("distributed.worker.profile.enabled") == before  # set only while it was made
        worker = client.run(lambda dask_worker: {k: v.callback_time for k, v in dask_worker.periodic_callbacks.items()})
        sched = client.run_on_scheduler(lambda dask_scheduler: {k: v.callback_time
                                                                for k, v in dask_scheduler.periodic_callbacks.items()})
    (callbacks,) = worker.values()
    assert "profile" not in callbacks and "heartbeat" in callbacks, callbacks
    assert callbacks["tick"] >= 200 and callbacks["monitor"] >= 2000, callbacks
    assert sched["tick"] >= 200 and sched["monitor"] >= 2000, sched
    assert dask.config.get("distributed.worker.profile.enabled") == before

def ctrl_c_answered():
    """In the child before it starts: Ctrl-C does what it does in a terminal, also when the tests
    themselves run where it is ignored (started with ``&`` by a shell without job control, which
    every child would inherit)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_prints_one_message_and_keeps_the_work(tmp_path):
    root = tmp_path / "data"
    path = store_path(make_cfg(f"store.root={root}", "stage=timedomain", *SLOW), "timedomain")
    proc = subprocess.Popen(cli(root, *SLOW), cwd=REPO, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=ctrl_c_answered)
    deadline = time.monotonic() + 60
    while done_count(path) < 40:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends: the whole process group
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    lines = [line for line in err.replace("\r", "\n").splitlines() if line.strip() and "cut/s" not in line
             and not line.startswith("timedomain feed")]
    assert len(lines) == 1, lines
    assert re.match(r"interrupted: \d+ of 399 cuts are done and kept; rerun the same command", lines[0])
    assert done_count(path) >= 40
