"""Robust stability (stage `robust`): the pure functions against brute force
and definitions, the stage on a small grid of the paper's unsafe wedge
(0.04 mm/rev, 4500-5000 rpm) against SLOP and the step start, the reuse of
the sweep, resume after SIGKILL, refusals before any work, the recommended
cuts, and the subcritical Hopf scaling a* ~ sqrt(b_crit - b).

The paper-grid numbers (checks (a)-(e) of the issue, the cost against the
sweep) are measured by benchmarks/bench_robust.py."""
from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
import xarray as xr
import zarr

from pipeline import contract
from pipeline.config import ConfigError
from pipeline.physics import robust as rb
from pipeline.run import run as run_pipeline

from .conftest import REPO, context, make_cfg, store_path

#: 11 chip widths x 6 speeds over the unsafe wedge at 0.04 mm/rev, the paper's dt (2 x 2 blocks of 6)
WEDGE = ["timedomain.spindle_speed.start=4500", "timedomain.spindle_speed.stop=5000",
         "timedomain.spindle_speed.step=100", "timedomain.chip_width.start=1.0", "timedomain.chip_width.stop=3.5",
         "timedomain.chip_width.step=0.25", "timedomain.chunk=6", "figures.dpi=40",
         # margins this coarse grid resolves (a neighbour inside every box: 0.25 mm from 1 mm, 100 rpm from 4500);
         # the defaults (10 %, 1 %) need steps of 0.1 mm and 45 rpm here and are refused
         "robust.width_margin=0.25", "robust.speed_margin=0.025"]


def quiet(cfg):
    return run_pipeline(cfg, echo=lambda *_: None)


def cfg_at(root, *overrides, stage="robust"):
    return make_cfg(f"store.root={root}", f"stage={stage}", *WEDGE, *overrides)


def load(cfg) -> xr.Dataset:
    return xr.open_zarr(store_path(cfg, "robust"), consolidated=True).load()


# ---------------------------------------------------------------------------
# pure functions
# ---------------------------------------------------------------------------
def test_sustained_chatter_is_not_returning_to_the_equilibrium():
    a0 = np.ones(6)
    a_prev = np.array([1.0, 1.0, 1.0, 0.5, 0.05, 1.0])
    a_end = np.array([1.2, 0.995, 0.9, 0.5, 0.04, np.nan])
    got = rb.sustained(a0, a_prev, a_end, rho=0.1, delta=0.01)
    # grows; on an orbit (within delta); decays 10 % per window; on an orbit at half the start;
    # died down below rho A_0; diverged
    assert got.tolist() == [True, True, False, True, False, True]


def test_undecided_verdicts_are_the_ones_near_their_threshold():
    a0 = np.ones(5)
    q = np.array([1.05, 0.92, 0.8, 1.3, 1.0])
    assert rb.undecided_growth(a0, np.ones(5), q, 0.1).tolist() == [True, True, False, False, True]
    assert not rb.undecided_growth([1.0], [1e-4], [1e-4], 0.1)[0]  # decayed to the floor: decided
    q = np.array([0.999, 0.994, 0.9, 0.7, 0.5])
    got = rb.undecided_sustained(a0, np.ones(5), q, rho=0.1, delta=0.01, band=0.25)
    assert got.tolist() == [False, True, True, False, False]  # (0.99 / 1.25 = 0.792, 0.995)


def test_waviness_is_the_static_surface_plus_one_revolution_of_sine():
    dt, period, f, a, x0 = 1e-4, 0.0125, 80.0, 3e-6, 2e-5
    n_hist = 200
    r = rb.waviness(x0, a, f, period, dt, n_hist)
    t = (np.arange(n_hist) - n_hist) * dt
    assert r.shape == (1, n_hist)
    inside = t >= -period
    np.testing.assert_allclose(r[0, inside], -x0 + a * np.sin(2 * np.pi * f * t[inside]), rtol=0, atol=1e-18)
    np.testing.assert_array_equal(r[0, ~inside], -x0)
    assert np.max(np.abs(r[0] + x0)) <= a


def test_zones_and_their_flags():
    z = rb.zones([True, True, False, False], [False, True, False, True])
    assert z.tolist() == [rb.ROBUST, rb.UNSAFE, rb.UNSTABLE, rb.UNSTABLE] == [0, 1, 2, 2]
    assert rb.MEANINGS == ("robustly_stable", "unsafe", "unstable")


@pytest.mark.parametrize("ratio,rel", [(1000.0, 0.05), (10.0, 0.01), (1.04, 0.05)])
def test_bisection_levels_reach_the_precision(ratio, rel):
    k = rb.bisect_levels(1.0, ratio, rel)
    assert ratio ** (0.5 ** k) <= 1 + rel + 1e-12
    assert k == 0 or ratio ** (0.5 ** (k - 1)) > 1 + rel


def test_next_to_boundary_against_brute_force():
    rng = np.random.default_rng(3)
    s = rng.random((9, 7)) < 0.5
    got = rb.next_to_boundary(s)
    for i in range(9):
        for j in range(7):
            nb = s[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2]
            assert got[i, j] == bool((nb != s[i, j]).any())


def test_margins_recommendations_and_pockets_against_brute_force():
    rng = np.random.default_rng(7)
    b = np.round(np.arange(0.5, 3.01, 0.1), 6)
    n = np.arange(3000.0, 3400.0, 10.0)
    ok = rng.random((b.size, n.size)) < 0.9
    got = rb.safe_with_margins(ok, b, n, 0.1, 0.01)
    for i in range(b.size):
        for j in range(n.size):
            box_b = (b >= b[i] - 1e-12) & (b <= b[i] * 1.1 + 1e-12)
            box_n = (n >= n[j] * 0.99 - 1e-9) & (n <= n[j] * 1.01 + 1e-9)
            inside = b[i] * 1.1 <= b[-1] + 1e-12 and n[j] * 0.99 >= n[0] - 1e-9 and n[j] * 1.01 <= n[-1] + 1e-9
            # resolved: the next wider chip and both neighbouring speeds are in the box
            resolved = box_b.sum() >= 2 and box_n[j - 1] and box_n[j + 1] if inside else False
            assert got[i, j] == (inside and resolved and bool(ok[np.ix_(box_b, box_n)].all())), (i, j)
    assert not got[b < 0.99].any() and got[b >= 1.0].any()  # 0.1 mm steps resolve 10 % from 1 mm on
    rate = rb.removal_rate(b[:, None] * 1e-3, 0.04e-3, n[None, :] * np.pi * 0.1 / 60)
    recs = rb.recommend(got, b, n, rate)
    # the best of every pocket is the best of its speeds, and the first is the best of all
    assert recs[0]["rate"] == pytest.approx(np.max(np.where(got, rate, -np.inf)))
    covered = sorted(r["pocket"] for r in recs)
    assert covered[0][0] == 0 and covered[-1][1] == n.size - 1
    assert all(a[1] + 1 == b_[0] for a, b_ in zip(covered[:-1], covered[1:]))  # the pockets tile the speeds
    for rec in recs:
        lo, hi = rec["pocket"]
        assert rec["rate"] == np.max(np.where(got, rate, -1)[:, lo:hi + 1])
    assert [r["rate"] for r in recs] == sorted((r["rate"] for r in recs), reverse=True)


def test_a_margin_the_grid_does_not_resolve_is_not_claimed():
    """The reported case: 60 rpm steps at 4400-4700 rpm hold only the cut's own
    speed in its +-1 % box (4415-4505 rpm at 4460 rpm), so the unsafe cuts a finer
    grid finds at 4480-4500 rpm went unchecked. Such a box is not counted: the
    grid must put a neighbour inside each edge the box covers."""
    b = np.arange(1.0, 3.51, 0.25)
    ok = np.ones((b.size, 6), bool)
    assert not rb.safe_with_margins(ok, b, np.arange(4400.0, 4701.0, 60.0), 0.1, 0.01).any()
    n = np.arange(4400.0, 4701.0, 40.0)
    got = rb.safe_with_margins(np.ones((b.size, n.size), bool), b, n, 0.1, 0.01)
    # widths: 0.25 mm steps resolve +10 % from 2.5 mm, and the box fits up to 3.5 / 1.1 mm
    assert (got.any(axis=1) == ((b >= 2.5) & (b <= 3.5 / 1.1))).all()
    # speeds: 40 rpm resolves +-1 % (44-47 rpm) at every speed whose box fits
    assert (got.any(axis=0) == ((n * 0.99 >= 4400) & (n * 1.01 <= n[-1]))).all()  # (4400-4680 rpm)
    assert rb.margin_box(b, n, 6, 2, 0.1, 0.01) == (2.5, 2.75, 4440.0, 4520.0)
    # a margin of 0 needs no neighbour: every cut of the grid keeps it
    assert rb.safe_with_margins(np.ones((b.size, 6), bool), b, np.arange(4400.0, 4701.0, 60.0), 0.0, 0.0).all()
    assert rb.margin_steps(b, n, 0.1, 0.01) == pytest.approx((0.35 / 1.21, 46.8 / 1.0201))
    # the steps it names are enough: a uniform grid over the same range with them (or any finer
    # one) resolves the margins at some cut, at the margins of the dvc test and the defaults
    for w, s in ((0.1, 0.01), (0.15, 0.06), (0.12, 0.03), (0.25, 0.025)):
        db, dn = rb.margin_steps(np.array([0.5, 5.0]), np.array([3000.0, 6000.0]), w, s)
        for frac in (1.0, 0.93, 0.61):
            bb = np.linspace(0.5, 5.0, int(np.ceil(4.5 / (db * frac))) + 1)  # steps <= db * frac, ends kept
            nn = np.linspace(3000.0, 6000.0, int(np.ceil(3000.0 / (dn * frac))) + 1)
            safe = rb.safe_with_margins(np.ones((bb.size, nn.size), bool), bb, nn, w, s)
            assert safe.any(axis=1).any() and safe.any(axis=0).any(), (w, s, frac)


def test_speed_pockets_are_split_at_the_lobes_tips():
    # two lobes' tips (valleys at 3 and 9) between three pockets; a 1-step ripple is no tip
    reach = np.array([2, 4, 3, 1, 5, 8, 8, 7, 3, 0, 2, 6, 5, 7, 4])
    got = rb.speed_pockets(reach, prominence=2)
    assert [(p.start, p.stop) for p in got] == [(0, 3), (3, 9), (9, 15)]
    assert [(p.start, p.stop) for p in rb.speed_pockets(np.full(6, 3), 2)] == [(0, 6)]


def test_removal_rate_is_b_h_vc():
    # 2 mm x 0.1 mm at 1 m/s = 2e-7 m^3/s = 12 cm^3/min
    assert rb.removal_rate(2e-3, 0.1e-3, 1.0) * 6e7 == pytest.approx(12.0)


# ---------------------------------------------------------------------------
# the stage on the unsafe wedge
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def wedge(tmp_path_factory):
    root = tmp_path_factory.mktemp("wedge") / "data"
    cfg = cfg_at(root)
    res = quiet(cfg)["robust"]
    return cfg, res, load(cfg)


def test_the_store_follows_the_contract(wedge):
    cfg, res, ds = wedge
    assert contract.check(cfg.store.root)[1] == []
    assert ds.zone.attrs["flag_values"] == [0, 1, 2]
    assert ds.zone.attrs["flag_meanings"] == "robustly_stable unsafe unstable"
    for name in ("critical_perturbation", "chatter_amplitude"):
        assert ds[name].attrs["units"] == "m"
    assert ds.chatter_frequency.attrs["units"] == "Hz"
    assert bool(ds.done.all()) and res.numbers["complete"]


def test_zones_are_consistent_with_their_verdicts(wedge):
    _, _, ds = wedge
    z, local, a = ds.zone.values, ds.local_stable.values, ds.critical_perturbation.values
    a_max = ds.attrs["max_perturbation_m"]
    assert set(np.unique(z)) == {0, 1, 2}  # the wedge has all three
    np.testing.assert_array_equal(z == 2, ~local)
    np.testing.assert_array_equal(z == 1, local & ds.chatter_coexists.values)
    assert (a[z == 2] == 0).all() and np.isnan(a[z == 0]).all()
    assert (np.isfinite(a[z == 1]) & (a[z == 1] > 0) & (a[z == 1] <= a_max)).all()
    # (b) a locally stable cut that chatters from the step entry is in the unsafe zone
    assert (z[ds.step_chatters.values & local] == 1).all()
    # the chatter orbit reached has a size and a frequency near the seeded one
    hit = ds.seeded_chatters.values
    assert (ds.chatter_amplitude.values[hit] > 0).all()
    np.testing.assert_allclose(ds.chatter_frequency.values[hit], ds.seed_frequency.values[hit], rtol=0.1)


def test_local_stability_is_slop_on_the_same_grid(wedge):
    """(a) on the wedge: the static start's verdict equals SLOP's but next to its boundary."""
    _, res, _ = wedge
    n = res.numbers
    assert n["local_vs_slop_agreement"] >= 0.95
    assert n["differences_off_the_boundary"] == 0


def test_zones_are_converged_in_the_time_step_and_the_revolutions(wedge, tmp_path):
    """(c) on the wedge: dt / 2 and twice the revolutions (and of the reruns)
    change the zone of at most 2 % of the cuts (the paper grid: 0.18 % and
    0.02 %, benchmarks/bench_robust.py), every one next to a zone boundary."""
    _, _, ds = wedge
    finer = cfg_at(tmp_path / "data", "timedomain.dt=2.5e-5", "robust.revolutions=120",
                   "robust.refine_revolutions=120")
    quiet(finer)
    fine = load(finer)
    z, zf = ds.zone.values, fine.zone.values
    changed = z != zf
    assert changed.mean() <= 0.02, changed.sum()
    n, m = z.shape
    pad = np.pad(z, 1, mode="edge")
    near = np.zeros_like(changed)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            near |= pad[1 + di:1 + di + n, 1 + dj:1 + dj + m] != z
    assert not (changed & ~near).any()


def test_the_critical_perturbation_falls_towards_the_boundary(wedge):
    """Inside the wedge a* grows with the distance below the boundary: a column
    of the unsafe zone is (nearly) monotonic."""
    _, _, ds = wedge
    z, a = ds.zone.values, ds.critical_perturbation.values
    checked = 0
    for j in range(z.shape[1]):
        col = np.flatnonzero(z[:, j] == 1)
        run = col[col >= col.max() - 3] if col.size else col
        if run.size >= 3 and np.all(np.diff(run) == 1) and z[run[-1] + 1, j] == 2:
            assert np.all(np.diff(a[run, j]) < 0.1 * a[run, j].max()), a[run, j]
            assert a[run[-1], j] < a[run[0], j]
            checked += 1
    assert checked >= 1


def test_recommended_cuts_csv_and_figures(wedge):
    cfg, res, ds = wedge
    ctx = context(cfg)
    table = pd.read_csv(ctx.feed_dir() / "robust.csv", comment="#")
    assert list(table.columns[:4]) == ["spindle_speed_rpm", "chip_width_mm", "removal_rate_cm3_min", "pocket_rpm"]
    assert len(table) == len(res.numbers["recommended"]) >= 1
    best = table.iloc[0]
    i = int(np.argmin(np.abs(ds.chip_width.values - best.chip_width_mm)))
    j = int(np.argmin(np.abs(ds.spindle_speed.values - best.spindle_speed_rpm)))
    assert ds.zone.values[i, j] == 0
    # the margins verified: the box's grid cuts, all robustly stable, with a neighbour inside each edge
    w, sm = float(cfg.robust.width_margin), float(cfg.robust.speed_margin)
    b0, b1 = (float(x) for x in best.checked_mm.split("-"))
    n0, n1 = (float(x) for x in best.checked_rpm.split("-"))
    chip, speeds = ds.chip_width.values, ds.spindle_speed.values
    assert b0 == best.chip_width_mm < b1 <= b0 * (1 + w) + 1e-9
    assert (1 - sm) * best.spindle_speed_rpm - 1e-9 <= n0 < best.spindle_speed_rpm < n1
    assert n1 <= (1 + sm) * best.spindle_speed_rpm + 1e-9
    box = ds.zone.sel(chip_width=slice(b0, b1), spindle_speed=slice(n0, n1)).values
    assert box.shape[0] >= 2 and box.shape[1] >= 3 and (box == 0).all()
    assert chip[chip > b1].min() > b0 * (1 + w) and speeds[speeds < n0].max() < (1 - sm) * best.spindle_speed_rpm
    # the relative margins are printed as percentages, never as a bare "+0.25" beside a chip width in mm
    assert f"chip width +{100 * w:g} % and speed +-{100 * sm:g} %" in res.summary and best.checked_rpm in res.summary
    header = (ctx.feed_dir() / "robust.csv").read_text().splitlines()[0]
    assert f"chip width +{100 * w:g} %, spindle speed +-{100 * sm:g} %" in header
    # removal rate b h v_c with the workpiece diameter of the configuration
    v_c = np.pi * float(cfg.cutting.workpiece_diameter) * 1e-3 * best.spindle_speed_rpm / 60
    assert best.removal_rate_cm3_min == pytest.approx(best.chip_width_mm * 1e-3 * 0.04e-3 * v_c * 6e7, rel=1e-5)
    assert table.removal_rate_cm3_min.is_monotonic_decreasing
    for name in ("figR1_zones.png", "figR2_critical_perturbation.png"):
        assert (ctx.feed_dir() / "figures" / name).stat().st_size > 1000
    assert "robustly stable" in res.summary and "best cut" in res.summary


def test_margins_shape_only_the_recommendations(wedge, tmp_path):
    """The margins and the diameter are read on every run: they recompute no cut."""
    cfg, res, ds = wedge
    again = quiet(cfg_at(cfg.store.root, "robust.width_margin=0.3"))["robust"]
    assert again.numbers.get("computed", 0) == 0
    xr.testing.assert_identical(load(cfg).zone, ds.zone)
    wide = again.numbers["recommended"]
    assert all(r["chip_width_mm"] <= res.numbers["recommended"][0]["chip_width_mm"] for r in wide)


def test_the_sweeps_step_start_is_reused_with_the_same_result(wedge, tmp_path):
    cfg, res, ds = wedge
    root = tmp_path / "data"
    quiet(cfg_at(root, stage="timedomain"))
    reused = quiet(cfg_at(root))["robust"]
    assert reused.numbers["reused_step_verdicts"] and not res.numbers["reused_step_verdicts"]
    assert reused.numbers["steps"] < res.numbers["steps"]
    got = load(cfg_at(root))
    for name in ds.data_vars:
        xr.testing.assert_identical(got[name], ds[name])


@pytest.mark.parametrize("override,key", [
    ("robust.precision=0", "robust.precision"),
    ("robust.max_perturbation=-1", "robust.max_perturbation"),
    ("robust.revolutions=5", "robust.revolutions"),
    ("robust.rho=1.5", "robust.rho"),
    ("robust.refine_revolutions=3", "robust.refine_revolutions"),
    ("robust.width_margin=1.2", "robust.width_margin"),
])
def test_bad_input_is_refused_before_any_work(tmp_path, override, key):
    root = tmp_path / "data"
    with pytest.raises(ConfigError, match=re.escape(key)):
        quiet(cfg_at(root, override))
    assert not root.exists()


def test_a_grid_coarser_than_the_margins_is_refused_before_any_work(tmp_path):
    """The reported grid (60 rpm, 0.25 mm from 1 mm) with the default margins
    (10 %, 1 %): no cut's box would hold a neighbour in speed, so no cut can
    keep its promise; refused naming the step, the margin and the largest step."""
    root = tmp_path / "data"
    coarse = ["timedomain.spindle_speed.start=4400", "timedomain.spindle_speed.stop=4700",
              "timedomain.spindle_speed.step=60", "robust.width_margin=0.1", "robust.speed_margin=0.01"]
    with pytest.raises(ConfigError) as err:
        quiet(cfg_at(root, *coarse))
    msg = str(err.value)
    assert "timedomain.spindle_speed.step=60" in msg and "robust.speed_margin=0.01" in msg
    assert "timedomain.spindle_speed.step <= 46.07 rpm" in msg and "timedomain.chip_width" not in msg
    # a speed range narrower than the box, and the width margin on a grid too coarse for it
    with pytest.raises(ConfigError, match=r"timedomain\.spindle_speed \(4400-4460 rpm\) is narrower"):
        quiet(cfg_at(root, *coarse[:2], "timedomain.spindle_speed.stop=4460", "timedomain.spindle_speed.step=10"))
    with pytest.raises(ConfigError, match=r"timedomain\.chip_width\.step=0\.25 mm .*robust\.width_margin=0\.05"):
        quiet(cfg_at(root, "robust.width_margin=0.05"))
    assert not root.exists()


def test_a_misspelt_key_is_refused_with_the_right_one_named(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pipeline", "stage=robust", f"store.root={tmp_path / 'data'}",
                           "robust.max_perturbaton=2"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "robust.max_perturbation" in proc.stderr, proc.stderr
    assert not (tmp_path / "data").exists()


def test_sigkill_then_rerun_gives_the_identical_store(wedge, tmp_path):
    cfg, _, ds = wedge
    root = tmp_path / "data"
    over = [*WEDGE, "timedomain.chunk=2"]  # 6 x 3 = 18 blocks
    path = store_path(make_cfg(f"store.root={root}", "stage=robust", *over), "robust")
    cmd = [sys.executable, "-m", "pipeline", "stage=robust", f"store.root={root}", *over]
    proc = subprocess.Popen(cmd, cwd=REPO, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                done = int(np.count_nonzero(zarr.open_array(str(path / "done"), mode="r")[...]))
            except (FileNotFoundError, KeyError, ValueError, OSError):
                done = 0
            if done >= 8:
                break
            assert proc.poll() is None, "the stage ended before it could be interrupted"
            assert time.monotonic() < deadline, "no progress"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    rerun = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    got = xr.open_zarr(path, consolidated=True).load()
    assert bool(got.done.all())
    for name in ds.data_vars:  # the chunking does not change a cut's result either
        xr.testing.assert_identical(got[name], ds[name])


# ---------------------------------------------------------------------------
# physics: the subcritical Hopf scaling and the linear law
# ---------------------------------------------------------------------------
def test_the_critical_perturbation_grows_like_the_root_of_the_distance_to_the_boundary(tmp_path):
    """(d) at 4800 rpm, 0.04 mm/rev the unsafe zone meets the boundary: the
    smallest seeded waviness that chatters shrinks to zero as b -> b_crit like
    sqrt(b_crit - b), the unstable orbit of a subcritical Hopf bifurcation
    (exponent 0.5 +- 0.15). b_crit is the simulation's own, the zero of its
    growth rate, within 1 % of SLOP's; the criterion resolves slow rates
    (400 revolutions, delta 0.001), since the decay rate tends to zero there."""
    from pipeline.model import build, feed
    from pipeline.physics.cut import simulate_cuts
    from pipeline.robust import problem, simulate_block
    from pipeline.run import context as make_context
    from pipeline.surface import critical_lobe_frequency, of_run

    n = 4800.0
    cfg = make_cfg(f"store.root={tmp_path / 'data'}", "robust.revolutions=400", "robust.delta=0.001",
                   "robust.precision=0.02")
    ctx = make_context(cfg, build(cfg, integrator=True), echo=lambda *_: None)
    prob = problem(ctx)
    surf = of_run(ctx, lobes=None)
    h = feed(cfg)
    b_slop = float(surf.slop(h, np.round(np.arange(1.6, 2.4, 0.0005), 6), 0.0, speeds=[n]).b_crit.values[0])
    near = b_slop + np.linspace(-0.03, 0.03, 7)
    kw = dict(prob["kw"], start="static", groove_depth=200 * prob["kw"]["feed"])
    r = simulate_cuts(prob["structure"], prob["law"], speeds_rpm=np.full(near.size, n), chip_widths=near * 1e-3, **kw)
    b_sim = rb.crossing(near, rb.growth_per_revolution(r["a_prev"], r["amplitude"]))
    assert abs(b_sim - b_slop) < 0.01 * b_slop, (b_sim, b_slop)
    deltas = np.array([0.2, 0.1, 0.05, 0.025, 0.012])
    below = b_sim - deltas
    out = simulate_block(prob, below, [n], critical_lobe_frequency(surf, h, below, [n]), None)
    assert (out["zone"][:, 0] == 1).all()
    a = out["critical_waviness"][:, 0]
    assert np.all(np.diff(a) < 0), a  # shrinks towards the boundary
    p, _ = rb.power_law(deltas, a)
    assert 0.35 <= p <= 0.65, (p, a)


def test_power_law_and_crossing_recover_known_values():
    d = np.array([0.3, 0.1, 0.03, 0.01])
    assert rb.power_law(d, 7.0 * d ** 0.5)[0] == pytest.approx(0.5, abs=1e-12)
    assert rb.crossing([1.0, 2.0, 3.0], [-0.2, 0.0, 0.2]) == pytest.approx(2.0)
    assert rb.growth_per_revolution(1.0, np.exp(0.05))[()] == pytest.approx(0.01)


def test_a_linear_joint_has_no_unsafe_zone_of_its_own(wedge, tmp_path):
    """(e) with a linear joint law, only the tool leaving the cut is nonlinear:
    on the wedge the unsafe zone of the Hertz law disappears; what is left is
    next to the boundary, at the bisection's floor (a slow decay, not an orbit)."""
    res = quiet(cfg_at(tmp_path / "data", "joint=linear"))["robust"]
    ds = load(cfg_at(tmp_path / "data", "joint=linear"))
    z = ds.zone.values
    unsafe = z == 1
    hertz_unsafe = wedge[2].zone.values == 1
    assert unsafe.sum() < 0.25 * hertz_unsafe.sum(), (unsafe.sum(), hertz_unsafe.sum())
    assert (rb.next_to_boundary(z == 2)[unsafe]).all()
    floor = ds.attrs["max_perturbation_m"] * 1e-3
    np.testing.assert_allclose(ds.critical_perturbation.values[unsafe], floor, rtol=1e-9)
    assert res.numbers["local_vs_slop_agreement"] >= 0.95


def test_a_grid_study_uses_the_robust_map_where_the_store_has_it(wedge):
    """A grid study point whose configuration has a complete robust map (the
    wedge's, at the default preload) records that map's most productive cut
    with margins beside SLOP's; a point without one records none."""
    cfg, _, ds = wedge
    study_cfg = cfg_at(cfg.store.root, "study=preload", "study.parameters.joint.preload.values=[105.0,140.0]",
                       stage="study")
    quiet(study_cfg)
    from pipeline import study

    ctx = context(study_cfg)
    st = xr.open_zarr(study.store_path(ctx), consolidated=True).load()
    assert st.robust_map.sel(preload=140.0).item() and not st.robust_map.sel(preload=105.0).item()
    assert np.isnan(st.robust_best_chip_width.sel(preload=105.0).item())
    # brute force on the robust map: the widest-rate cell whose margin window (b..(1 + w) b, n +- s n) is
    # inside the grid, resolved by it (a neighbour inside each edge) and robustly stable (removal rate ~ b n
    # at one feed and diameter)
    zone, chip, speeds = ds.zone.values, ds.chip_width.values, ds.spindle_speed.values
    w, sm = float(cfg.robust.width_margin), float(cfg.robust.speed_margin)
    best, where = -1.0, None
    for i, b in enumerate(chip):
        for j, n in enumerate(speeds):
            rows = (chip >= b - 1e-9) & (chip <= (1 + w) * b + 1e-9)
            cols = np.abs(speeds - n) <= sm * n + 1e-9
            inside = ((1 + w) * b <= chip[-1] + 1e-9 and (1 - sm) * n >= speeds[0] - 1e-9
                      and (1 + sm) * n <= speeds[-1] + 1e-9)
            inside = inside and rows.sum() >= 2 and cols[j - 1] and cols[j + 1]
            if inside and (zone[np.ix_(rows, cols)] == 0).all() and b * n > best:
                best, where = b * n, (b, n)
    got = (st.robust_best_chip_width.sel(preload=140.0).item(), st.robust_best_spindle_speed.sel(preload=140.0).item())
    if where is None:
        assert np.isnan(got[0])
    else:
        assert got == pytest.approx(where)
        q = st.robust_best_removal_rate.sel(preload=140.0).item()
        assert q == pytest.approx(where[0] * float(cfg.feed) * math.pi * float(cfg.cutting.workpiece_diameter)
                                  * 1e-3 * where[1] / 60 * 60)
    # the headline ranks all points by their SLOP cut, and the robust ones apart
    import json

    head = json.loads(st.attrs["headline"])
    assert head["robust_points"] == 1 and "most_productive_design" in head
    assert ("most_productive_robust_design" in head) == (where is not None)


def test_a_grid_study_follows_the_robust_maps_as_the_store_has_them(tmp_path):
    """The robust lookup is made on every run: a robust map that is damaged is not
    used (the run says how to recompute it) and a study made before its point's
    robust map picks it up on the next run."""
    from pipeline import study

    root = tmp_path / "data"
    study_cfg = cfg_at(root, "study=preload", "study.parameters.joint.preload.values=[105.0,140.0]",
                       stage="study")
    quiet(study_cfg)
    path = study.store_path(context(study_cfg))
    assert not xr.open_zarr(path, consolidated=True).robust_map.values.any()
    quiet(cfg_at(root))  # the robust map of the default preload, after the study
    res = run_pipeline(study_cfg, echo=lambda *_: None)["study"]
    st = xr.open_zarr(path, consolidated=True).load()
    assert st.robust_map.sel(preload=140.0).item() and res.numbers["computed"] == 0
    assert contract.check(root)[1] == []
    robust_store = store_path(cfg_at(root), "robust")
    (robust_store / "zone" / "c" / "0" / "0").unlink()
    lines = []
    run_pipeline(study_cfg, echo=lines.append)
    assert any("is damaged" in line and "stage=robust" in line for line in lines), lines
    assert not xr.open_zarr(path, consolidated=True).robust_map.values.any()


def test_fig_r2s_title_lies_within_the_figure():
    """Its title, one line, ran past the right edge ('... of a subcritical Hopf bifu')."""
    import xarray as xr

    from pipeline.plotting.robust import RobustInputs, fig_r2

    b, n = np.linspace(1.5, 3.0, 31), np.array([4590.0, 4620.0])
    zone = np.where(b[:, None] < 2.9, 1, 2) * np.ones((1, 2), dtype=int)
    g = ("chip_width", "spindle_speed")
    bound = np.zeros(zone.shape, dtype=bool)
    bound[5, 0] = True  # a zone-1 cut (1.75 mm) whose a* is the bisection's floor
    robust = xr.Dataset({"zone": (g, zone), "critical_perturbation": (g, np.full(zone.shape, 2e-5)),
                         "critical_waviness": (g, np.full(zone.shape, 2e-5)), "critical_is_bound": (g, bound)},
                        coords={"chip_width": b, "spindle_speed": n})
    slop = xr.Dataset({"b_crit": ("spindle_speed", np.array([3.0, 2.85]))}, coords={"spindle_speed": n})
    fig = fig_r2(RobustInputs(robust=robust, slop=slop, recommended=[], feed=0.04))
    fig.canvas.draw()
    box = fig.axes[0].title.get_window_extent()
    assert box.x0 >= 0 and box.x1 <= fig.bbox.width, (box, fig.bbox.width)
    # a* at the bisection's floor is marked as an upper bound, with its legend entry
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any("upper bound" in t for t in labels), labels


def test_the_steps_counted_are_every_step_integrated(tmp_path, monkeypatch):
    """The block's ``steps`` (the stage's "N steps", and the throughput it records
    for the cost estimates) count every start it integrates: the bisection's
    first start at a_max / 1000 was integrated but not counted."""
    import pipeline.robust as pr
    from pipeline.model import build, feed
    from pipeline.run import context as make_context
    from pipeline.surface import critical_lobe_frequency, of_run

    cfg = make_cfg(f"store.root={tmp_path / 'data'}", "robust.revolutions=30")
    ctx = make_context(cfg, build(cfg, integrator=True), echo=lambda *_: None)
    prob = pr.problem(ctx)
    surf = of_run(ctx, lobes=None)
    b, n = [1.0, 2.75], [4600.0]  # robustly stable, and unsafe (bisected)
    seed = critical_lobe_frequency(surf, feed(cfg), b, n)
    integrated = []
    real = pr.simulate_cuts

    def counted(*args, **kw):
        res = real(*args, **kw)
        integrated.append(int(res["n_steps"].sum()))
        return res

    monkeypatch.setattr(pr, "simulate_cuts", counted)
    out = pr.simulate_block(prob, b, n, seed, None)
    assert out["zone"][:, 0].tolist() == [0, 1]
    assert out["steps"] == sum(integrated)


def test_a_grid_where_every_cut_is_unstable_says_so(tmp_path):
    """Every cut of the grid unstable: the summary said "nan% of SLOP's stable
    cuts are unsafe"; it says SLOP calls no cut stable, and recommends none."""
    cfg = make_cfg(f"store.root={tmp_path / 'data'}", "stage=robust", "figures.dpi=40", "timedomain.chunk=8",
                   "timedomain.spindle_speed.start=4600", "timedomain.spindle_speed.stop=5000",
                   "timedomain.spindle_speed.step=100", "timedomain.chip_width.start=3.5",
                   "timedomain.chip_width.stop=5", "timedomain.chip_width.step=0.25",
                   "robust.width_margin=0.1", "robust.speed_margin=0.025")
    res = quiet(cfg)["robust"]
    assert (load(cfg).zone.values == rb.UNSTABLE).all()
    assert "nan" not in res.summary.lower(), res.summary
    assert "SLOP calls no cut of the grid stable" in res.summary
    assert "no cut is robustly stable with chip width +10 % and speed +-2.5 %" in res.summary
    assert res.numbers["recommended"] == []


def test_a_critical_waviness_at_the_bisections_floor_is_flagged_as_a_bound(tmp_path, monkeypatch):
    """Where even the bisection's smallest seed (a_max / 1000) ends in chatter, the stored
    critical_waviness is that floor, an upper bound, not the critical amplitude: it was stored
    as a plain number. Seeded runs stood in for by thresholds (chatter iff the amplitude reaches
    the cut's threshold), so the bookkeeping is checked exactly; the other runs are real."""
    import pipeline.robust as pr
    from pipeline.model import build, feed
    from pipeline.run import context as make_context
    from pipeline.surface import critical_lobe_frequency, of_run

    cfg = make_cfg(f"store.root={tmp_path / 'data'}", "robust.revolutions=30")
    ctx = make_context(cfg, build(cfg, integrator=True), echo=lambda *_: None)
    prob = pr.problem(ctx)
    a_max = prob["a_max"]
    b, n = [1.0, 1.25], [4600.0]  # both locally stable
    threshold = {1.0: 1e-4 * a_max, 1.25: 0.1 * a_max}  # below the floor; inside the bisection's range

    def seeded(prob, speeds, widths, q_static, freq, amplitude):
        thr = np.array([threshold[round(w * 1e3, 6)] for w in widths])
        chat = np.asarray(amplitude) >= thr
        nan = np.full(len(widths), np.nan)
        return chat, {"n_steps": np.zeros(len(widths), dtype=np.int64), "amplitude": np.where(chat, 1e-5, nan),
                      "chatter_frequency": np.where(chat, 80.0, nan)}

    monkeypatch.setattr(pr, "_seeded", seeded)
    surf = of_run(ctx, lobes=None)
    out = pr.simulate_block(prob, b, n, critical_lobe_frequency(surf, feed(cfg), b, n), None)
    assert out["local_stable"][:, 0].all()
    a, bound = out["critical_waviness"][:, 0], out["critical_is_bound"][:, 0]
    assert bound.tolist() == [True, False]
    assert a[0] == pytest.approx(1e-3 * a_max)  # the floor, flagged
    assert threshold[1.25] <= a[1] <= threshold[1.25] * (1 + prob["precision"])  # bisected to the precision
    assert out["critical_is_bound"].dtype == bool


def test_every_lobe_at_a_speed_has_the_envelopes_critical_lobe_as_its_lowest():
    """physics.lobes.lobe_crossings (each chatter band's lobes at each speed) against the
    envelope: its lowest lobe is the envelope's b_lim, frequency and lobe number; and
    physics.robust.band_seeds puts that lobe first, one frequency per band."""
    from pipeline.model import build, frequencies
    from pipeline.physics.lobes import lobe_crossings, lobe_envelope
    from pipeline.physics.structure import receptance
    from pipeline.surface import linearize, with_branch

    cfg = make_cfg()
    model = build(cfg)
    f = frequencies(cfg)
    speeds = np.arange(3000.0, 6000.1, 30.0)
    lin = with_branch(linearize(model, np.array([35.0, 280.0])))
    for k in lin.stiffness.isel(branch=0).transpose("load", "joint").values:
        G = model.cutting.direction * receptance(model.structure, k[None], 2 * np.pi * f)[0]
        b, fr = lobe_crossings(G, f, model.cutting.ks, speeds)
        be, fe, ne = lobe_envelope(G[None], f, model.cutting.ks, speeds)
        assert b.shape[1] == 2  # the slide's two modes: two chatter bands
        flat = b.reshape(speeds.size, -1)
        low = np.argmin(flat, axis=1)
        np.testing.assert_allclose(flat[np.arange(speeds.size), low], be[0], rtol=1e-12)
        np.testing.assert_allclose(fr.reshape(speeds.size, -1)[np.arange(speeds.size), low], fe[0], rtol=1e-12)
        assert (low % b.shape[2] == ne[0]).all()
        seeds, b_seeds = rb.band_seeds(b, fr)
        np.testing.assert_allclose(seeds[:, 0], fe[0], rtol=1e-12)
        assert (np.diff(b_seeds, axis=1) >= 0).all()
        assert ((seeds[:, 1] > 185) & (seeds[:, 1] < 600)).all()  # the second mode's band (about 200 Hz up)


def test_a_seed_at_another_modes_frequency_is_in_the_family(tmp_path):
    """The family seeded only the critical lobe's frequency: on a slide whose tool sits near
    its centre of gravity (l3 = 5 mm) with a third of the damping, the 203 Hz mode's lobe is
    the critical one at 4620 rpm, and at 3.25 mm there a seed at the 75 Hz mode's frequency
    ends on sustained chatter while the critical lobe's seed returns at every amplitude
    (also in runs 4x longer, benchmarks/robust_seed_frequencies.py); at 3120 rpm, 4 mm the
    other way round. Both were called robustly stable (zone 0, exit 0). The stage seeds each
    chatter band's own lobe, and stores the frequency of the smallest chattering waviness."""
    cfg = make_cfg(f"store.root={tmp_path / 'data'}", "stage=robust", "figures.dpi=40",
                   "structure.l3=5", "structure.b1=2000", "structure.b2=2000",
                   "timedomain.spindle_speed.start=3120", "timedomain.spindle_speed.stop=4620",
                   "timedomain.spindle_speed.step=1500", "timedomain.chip_width.start=3.25",
                   "timedomain.chip_width.stop=4", "timedomain.chip_width.step=0.75",
                   "robust.width_margin=0", "robust.speed_margin=0")
    quiet(cfg)
    ds = load(cfg)
    cut = ds.sel(chip_width=[3.25, 4.0], spindle_speed=[4620.0, 3120.0])
    zone = np.diag(cut.zone.values)
    assert np.diag(cut.local_stable.values).all()
    assert zone.tolist() == [1, 1], zone
    seed = np.diag(cut.seed_frequency.values)
    crit = np.diag(cut.critical_seed_frequency.values)
    assert 200 < seed[0] < 215 and 70 < seed[1] < 85, seed  # the critical lobes: the 203 Hz and the 75 Hz mode's
    assert 70 < crit[0] < 85 and 195 < crit[1] < 215, crit  # chatter from the other mode's seed
    assert not np.diag(cut.step_chatters.values).any()
    assert ds.critical_seed_frequency.attrs["units"] == "Hz" and ds.critical_seed_frequency.attrs["long_name"]
    assert ds.attrs["seed_frequencies"] == 2
    assert contract.check(cfg.store.root)[1] == []


def test_a_robust_map_damaged_after_its_check_is_not_read_by_a_study(tmp_path, monkeypatch):
    """A study reads each point's robust map (``study.robust_zone_map``) after checking it, through a plain
    ``xr.open_zarr``: a chunk of ``zone`` gone between the check and the read was read as its fill value, -1
    (no zone) at every cut of the chunk, so none of them counted robustly stable. Read through ``store.open_zarr`` (as docs/contract.md says
    every dataset is), the chunks of the blocks marked done are expected: the map is not used, and the
    note says why."""
    from pathlib import Path

    from pipeline import store, study

    cfg = make_cfg(f"store.root={tmp_path / 'data'}", "stage=robust", "figures.dpi=40",
                   "timedomain.spindle_speed.start=4500", "timedomain.spindle_speed.stop=4600",
                   "timedomain.spindle_speed.step=100", "timedomain.chip_width.start=3",
                   "timedomain.chip_width.stop=3.5", "timedomain.chip_width.step=0.5",
                   "robust.width_margin=0", "robust.speed_margin=0")
    quiet(cfg)
    path = store_path(cfg, "robust")
    zone, _, _ = study.robust_zone_map(Path(cfg.store.root), cfg)
    assert (zone >= 0).all()
    real = store.verify

    def checked_then_damaged(p, **kw):
        man = real(p, **kw)
        if Path(p) == path:
            (path / "zone" / "c" / "0" / "0").unlink()
        return man

    monkeypatch.setattr(store, "verify", checked_then_damaged)
    notes = []
    assert study.robust_zone_map(Path(cfg.store.root), cfg, notes) is None
    assert len(notes) == 1 and "zone/c/0/0" in notes[0], notes


def test_the_robust_stage_refuses_a_chunk_of_its_map_gone_after_the_sweep(tmp_path, monkeypatch):
    """The robust stage read its own finished store with a plain ``xr.open_zarr`` for its recommendations and
    figures: a chunk of zone gone after the sweep was read as the fill value -1 (no cut of it robust) with
    exit 0. Through ``store.open_zarr`` the chunks of the blocks marked done are expected: ``DamagedStore``
    names the chunk."""
    from pipeline import store, sweep

    cfg = make_cfg(f"store.root={tmp_path / 'data'}", "stage=robust", "figures.dpi=40",
                   "timedomain.spindle_speed.start=4500", "timedomain.spindle_speed.stop=4600",
                   "timedomain.spindle_speed.step=100", "timedomain.chip_width.start=3",
                   "timedomain.chip_width.stop=3.5", "timedomain.chip_width.step=0.5",
                   "robust.width_margin=0", "robust.speed_margin=0")
    path = store_path(cfg, "robust")
    real = sweep.finish_stage

    def finished_then_damaged(p, headline):
        real(p, headline)
        (path / "zone" / "c" / "0" / "0").unlink()

    monkeypatch.setattr(sweep, "finish_stage", finished_then_damaged)
    with pytest.raises(store.DamagedStore, match=r"zone/c/0/0"):
        quiet(cfg)
