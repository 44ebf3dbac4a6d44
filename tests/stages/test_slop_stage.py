"""SLOP end to end through the stages: limiting cases and the load-grid error (docs/model.md section 6)."""
import numpy as np
import pytest
import xarray as xr

from pipeline import model
from pipeline.config import grid_values
from pipeline.physics.lobes import lobe_envelope, resolving_grid
from pipeline.physics.slop import surface_at_loads
from pipeline.physics.structure import modes, receptance
from pipeline.surface import linearize, lobe_diagrams

from ..conftest import open_store, run_stages


def run_slop(cfg):
    run_stages(cfg, "linearize", "lobes", "slop")
    return open_store(cfg, "slop")


@pytest.mark.parametrize("feed", [0.02, 0.04, 0.08, 0.16])
def test_linear_joint_gives_the_linear_lobes_at_every_feed(cfg_factory, feed):
    cfg = cfg_factory("joint=linear", f"feed={feed}")
    ds = run_slop(cfg)
    # independent reference: the Tlusty envelope of the one linear structure, computed directly
    structure = model.structure(cfg)
    k = np.full(2, float(cfg.joint.stiffness))
    f = np.arange(float(cfg.lobes.f_min), float(cfg.lobes.f_max) + 1e-9, float(cfg.lobes.df))
    f = resolving_grid(f, *modes(structure, k))  # the grid refined at the modes, as every lobe computation is
    speeds = grid_values(cfg.grid.spindle_speed)
    G = np.sin(np.radians(float(cfg.cutting.angle))) * receptance(structure, k, 2 * np.pi * f)
    b_ref = lobe_envelope(G, f, float(cfg.cutting.ks) * 1e6, speeds)[0] * 1e3
    chip = ds.chip_width.values
    np.testing.assert_array_equal(ds.stable.values, chip[:, None] < b_ref[None, :])
    np.testing.assert_allclose(ds.linear_b_lim.values, b_ref, rtol=1e-12)
    expected_crit = np.array([chip[np.argmax(chip >= b)] if (chip >= b).any() else np.nan for b in b_ref])
    np.testing.assert_array_equal(ds.b_crit.values, expected_crit)



@pytest.mark.parametrize("damping", [6e3, 600.0])
def test_a_coarse_frequency_grid_gives_the_fine_grids_map(cfg_factory, damping):
    """The lobes are refined at each linearization's modes (physics.lobes.resolving_grid): a
    frequency step 16x the default (and, for dampers 10x lighter, 100x the resonance's
    width zeta fn) gives the default step's map in all but 0.5 % of its cells. Before, the
    coarse step dropped lobe segments: 50.0 % instead of 54.4 % of the paper grid unstable."""
    damp = [f"structure.b1={damping}", f"structure.b2={damping}"]
    maps = {df: run_slop(cfg_factory(*damp, f"lobes.df={df}")).stable.values for df in (2.0, 0.0125)}
    assert np.mean(maps[2.0] != maps[0.0125]) < 5e-3
    assert 0.3 < 1 - np.mean(maps[0.0125]) < 0.95  # a map with both verdicts


def exact_map(cfg, feed):
    """Reference: every chip width linearized and its lobes computed at its exact load."""
    chip = grid_values(cfg.grid.chip_width)
    m = model.build(cfg)
    exact_loads = model.cut_loads(m, chip, model.feed(cfg, feed))
    lin = linearize(m, exact_loads)
    lob = lobe_diagrams(m, lin, model.frequencies(cfg), grid_values(cfg.grid.spindle_speed))
    b = lob.b_lim.values  # (branch, W, S) at each chip width's own load
    return np.all(np.where(np.isnan(b), True, chip[None, :, None] < b), axis=0)


# feeds whose cut loads fall between the cache's loads (at 0.04 or 0.16 mm/rev every cut load
# is a multiple of 3.5 N, which the 0.5 N grid holds exactly, and the test could not fail)
@pytest.mark.parametrize("feed", [0.037, 0.153])
def test_cache_load_grid_error_is_negligible(cfg_factory, feed):
    """the SLOP map from the cached load grid (default 0.5 N step, interpolated)
    differs from evaluating every chip width at its exact load in < 0.2 % of the cells, on the
    paper's grid (the front edges of the lobes are nearly discontinuous in load)."""
    cfg = cfg_factory(f"feed={feed}", "lobes.df=0.25", small=False)
    ds = run_slop(cfg)
    exact = exact_map(cfg, feed)
    share = np.mean(ds.stable.values != exact)
    print(f"feed {feed}: {share:.3%} of {exact.size} cells differ from the exact-load map")
    assert share < 2e-3
    # and a coarse load grid does measurably worse: the measure can fail
    coarse = cfg_factory(f"feed={feed}", "lobes.df=0.25", "lobes.load_step=20", small=False)
    assert np.mean(run_slop(coarse).stable.values != exact) > share


def test_nonmonotonic_table_through_the_stages(cfg_factory, tmp_path):
    """A catalogue curve with a snap-through: several stable branches reach the stores, and a
    cut is SLOP-stable only when it is stable on every branch."""
    from tests.physics.test_joints import nonmonotonic_table

    law = nonmonotonic_table()
    csv = tmp_path / "guideway.csv"
    np.savetxt(csv, np.c_[law.deflection * 1e6, law.force_table], delimiter=",",
               header="deflection_um,force_N", comments="")
    cfg = cfg_factory("joint=tabulated", f"joint.table={csv}", "feed=0.08")
    ds = run_slop(cfg)
    lin = open_store(cfg, "linearization")
    lob = open_store(cfg, "lobes")
    assert lin.sizes["branch"] >= 2 and "branch" in lob.b_lim.dims
    both = lin.stiffness.notnull().all("joint").sum("branch") >= 2
    assert int(both.sum()) > 0  # loads with two stable equilibria
    # SLOP verdict = AND over the branches present at each cut's (interpolated) load
    chip = ds.chip_width.values
    b_at, _ = surface_at_loads(
        lob.b_lim.values, lob.chatter_frequency.values, lob["load"].values, ds.cut_load.values)
    per_branch = np.where(np.isnan(b_at), True, chip[None, :, None] < b_at)
    np.testing.assert_array_equal(ds.stable.values, per_branch.all(axis=0))
    assert (per_branch.any(axis=0) & ~per_branch.all(axis=0)).any()  # a branch decides somewhere


def test_extending_the_cache_keeps_the_branches_apart(cfg_factory, tmp_path):
    """A cache grown feed by feed equals one computed at once, branch by branch, also when
    the new loads reach a second stable branch the old ones did not."""
    from tests.physics.test_joints import nonmonotonic_table

    law = nonmonotonic_table()
    csv = tmp_path / "guideway.csv"
    np.savetxt(csv, np.c_[law.deflection * 1e6, law.force_table], delimiter=",",
               header="deflection_um,force_N", comments="")
    grown = [f"joint.table={csv}", "joint=tabulated"]
    for feed in (0.04, 0.08):  # 0..350 N (both branches), then 350.5..700 N (only the second)
        run_stages(cfg_factory(*grown, f"feed={feed}"), "linearize")
    at_once = cfg_factory(*grown, "feed=0.08")
    at_once.store.root = at_once.store.root + "-at-once"
    run_stages(at_once, "linearize")
    a = open_store(cfg_factory(*grown), "linearization")
    b = open_store(at_once, "linearization")
    assert a.sizes["branch"] == 2
    np.testing.assert_array_equal(a.branch, b.branch)
    both = a.stiffness.notnull() & b.stiffness.notnull()
    np.testing.assert_allclose(a.stiffness.where(both), b.stiffness.where(both), rtol=1e-9)
    np.testing.assert_allclose(a.deflection.where(both), b.deflection.where(both), rtol=1e-9, atol=1e-18)
    # a solution within a load step of a fold (here 176 N) can be found by one path
    # discretization and missed by another; nowhere else may the two differ
    differ = (a.stiffness.notnull() != b.stiffness.notnull()).any("joint")
    assert int(differ.sum()) <= 2
    assert np.all(np.abs(a["load"].values[differ.any("branch").values] - 176) <= 1)


def test_slop_csv_holds_the_stores_limits_with_units_in_its_header(cfg_factory):
    """``feed-<h>/slop.csv`` (for spreadsheets): one row per speed, the units in
    the column names and the feed in the comment line, the values those of
    slop.zarr (written to 6 significant digits; empty where b_crit is NaN, no
    unstable width in range, or no lobe reaches the speed)."""
    import pandas as pd

    from ..conftest import store_path

    cfg = cfg_factory("feed=0.04")
    ds = run_slop(cfg)
    csv = store_path(cfg, "slop").with_suffix(".csv")
    assert csv.name == "slop.csv" and csv.parent.name == "feed-0.04"
    first = csv.read_text(encoding="utf-8").splitlines()[0]
    assert first.startswith("# SLOP limits at feed 0.04 mm/rev") and "b_crit" in first
    df = pd.read_csv(csv, comment="#")
    assert list(df.columns) == ["spindle_speed_rpm", "b_crit_mm", "linear_b_lim_mm"]
    for column in df.columns:  # the unit in the name is the store's
        name, unit = column.rsplit("_", 1)
        assert ds[name].attrs["units"] == unit, column
    assert len(df) == ds.sizes["spindle_speed"]
    np.testing.assert_allclose(df.spindle_speed_rpm.to_numpy(), ds.spindle_speed.values, rtol=5e-6, atol=0)
    b_crit = ds.b_crit.values
    assert np.isfinite(b_crit).any()
    np.testing.assert_array_equal(df.b_crit_mm.isna().to_numpy(), np.isnan(b_crit))
    np.testing.assert_allclose(df.b_crit_mm.to_numpy(), b_crit, rtol=5e-6, atol=0)  # NaN where NaN
    lin = ds.linear_b_lim.values
    assert np.isfinite(lin).all()
    np.testing.assert_array_equal(df.linear_b_lim_mm.isna().to_numpy(), ~np.isfinite(lin))
    np.testing.assert_allclose(df.linear_b_lim_mm.to_numpy(), np.where(np.isfinite(lin), lin, np.nan), rtol=5e-6,
                               atol=0)
    # b_crit is a chip width of the grid: exact in the CSV
    chip = ds.chip_width.values
    assert all(np.isclose(chip, b, rtol=0, atol=1e-12).any() for b in df.b_crit_mm.dropna())


def test_a_limit_below_the_grid_is_said_to_be_below_it(cfg_factory):
    """A map whose first chip width (3 mm) is unstable already at some speeds has b_crit =
    3 mm there: an upper bound, not the limit (the linear lobes at those speeds lie near
    1 mm). The summary counts those speeds, the same count as the map's first row of
    unstable cuts, and the CSV's header says what that value means."""
    from stages import slop as slop_stage

    from ..conftest import store_path

    cfg = cfg_factory("grid.chip_width.start=3")
    res = run_stages(cfg, "linearize", "lobes", "slop")["slop"]
    ds = open_store(cfg, "slop")
    n_below = int(np.sum(~ds.stable.values[0]))
    assert 0 < n_below < ds.sizes["spindle_speed"]
    assert slop_stage.below_grid(ds) == n_below
    assert (f"unstable already at the first chip width 3 mm at {n_below} of {ds.sizes['spindle_speed']} speeds"
            in res.summary)
    header = store_path(cfg, "slop").with_suffix(".csv").read_text(encoding="utf-8").splitlines()[0]
    assert "3, the first chip width of the map: unstable already there, the limit lies below the grid" in header
