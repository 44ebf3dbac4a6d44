"""Comparison stage and the per-feed report, on a synthetic time-domain store whose
answers are known: SLOP's own map with chosen cuts flipped."""
import re
import shutil
from html.parser import HTMLParser

import numpy as np
import xarray as xr

from pipeline.config import grid_values
from pipeline.physics.compare import agreement, fractions
from pipeline.physics.slop import smallest_unstable
from pipeline.run import run
from pipeline import regions, sweep
from pipeline.store import lock, variable
from stages import compare
from pipeline.timedomain import VARIABLES

from ..conftest import context, open_store, run_stages, store_path


def test_agreement_codes_and_boundaries():
    s = np.array([[True, False], [False, False]])
    t = np.array([[True, True], [False, True]])
    np.testing.assert_array_equal(agreement(s, t), [[0, 2], [1, 2]])
    assert fractions(agreement(s, t)) == {"both_stable": 0.25, "both_unstable": 0.25,
                                          "slop_only_unstable": 0.5, "timedomain_only_unstable": 0.0}
    np.testing.assert_array_equal(smallest_unstable(np.array([1.0, 2.0]), t), [2.0, np.nan])


def fake_timedomain(cfg, flip):
    """A complete time-domain store equal to SLOP on its grid except the cuts in ``flip``."""
    chip = grid_values(cfg.timedomain.chip_width)
    speeds = grid_values(cfg.timedomain.spindle_speed)
    ctx = context(cfg)
    s = compare.slop_on_grid(ctx, chip, speeds)
    stable = s.stable.values.copy()
    for i, j in flip:
        stable[i, j] = ~stable[i, j]
    freq = np.where(stable, np.nan, np.nan_to_num(s.chatter_frequency.values, nan=80.0) + 2.0)
    g = ("chip_width", "spindle_speed")
    shape = stable.shape
    ds = xr.Dataset({
        "max_deflection": variable(g, np.full(shape, 1e-5), "m", "max"),
        "amplitude": variable(g, np.full(shape, 1e-6), "m", "amp"),
        "a_first": variable(g, np.full(shape, 1e-6), "m", "A_first"),
        "a_prev": variable(g, np.full(shape, 1e-6), "m", "A_prev"),
        "chatter_frequency": variable(g, freq, "Hz", "f"),
        "lost_contact": variable(g, ~stable, "1", "lost"),
        "stable": variable(g, stable, "1", "stable"),
        "done": variable(g, np.ones(shape, bool), "1", "done"),
    }, coords={"chip_width": variable("chip_width", chip, "mm", "chip width"),
               "spindle_speed": variable("spindle_speed", speeds, "rpm", "spindle speed")})
    path = ctx.output("timedomain")
    with lock(path):  # written the way the sweep writes it: a template, then every block
        shutil.rmtree(path, ignore_errors=True)
        template = sweep.template(VARIABLES, chip, speeds)
        sweep.write_template(ctx.stamp(template, "timedomain"), path, 4)
        writer = regions.RegionWriter(path, VARIABLES)
        for rows, cols in sweep.blocks(chip.size, speeds.size, 4):
            writer.write({k: ds[k].values[rows, cols] for k in VARIABLES}, (rows, cols))
        sweep.finish(path, complete=True)
    return s, stable


def test_compare_stage_counts_the_flipped_cuts(cfg_factory):
    cfg = cfg_factory("stage=slop", "timedomain.spindle_speed.step=150", "timedomain.chip_width.step=0.5")
    run(cfg, echo=lambda *_: None)
    chip = grid_values(cfg.timedomain.chip_width)
    s, _ = fake_timedomain(cfg, flip=[])
    unstable_cell = tuple(np.argwhere(~s.stable.values)[0])
    stable_cell = tuple(np.argwhere(s.stable.values)[0])
    s, td_stable = fake_timedomain(cfg, flip=[unstable_cell, stable_cell])
    res = run_stages(cfg, "compare")["compare"]
    ds = open_store(cfg, "comparison")
    n = ds.agreement.size
    assert ds.agreement.dims == ("chip_width", "spindle_speed")
    assert ds.attrs["fraction_slop_only_unstable"] == 1 / n
    assert ds.attrs["fraction_timedomain_only_unstable"] == 1 / n
    assert ds.attrs["agreement_fraction"] == 1 - 2 / n
    assert int(ds.agreement[unstable_cell]) == 2 and int(ds.agreement[stable_cell]) == 3
    # boundaries: SLOP's own b_crit, and the flipped map's first unstable width
    np.testing.assert_array_equal(ds.slop_b_crit.values, s.b_crit.values)
    np.testing.assert_array_equal(ds.timedomain_b_crit.values, smallest_unstable(chip, td_stable))
    # the frequency error where both are unstable is the +2 Hz the fake store added
    both = ds.agreement.values == 1
    np.testing.assert_allclose(ds.frequency_error.values[both], -2.0)
    assert ds.attrs["median_abs_frequency_error_hz"] == 2.0
    assert "agree" in res.summary and "%" in res.summary
    assert ds.attrs["speeds_with_one_boundary"] == int(np.sum(np.isnan(ds.slop_b_crit) != np.isnan(ds.timedomain_b_crit)))
    # SLOP on the time-domain grid is the stored SLOP map wherever the two grids share cuts
    stored = open_store(cfg, "slop").stable.sel(
        chip_width=ds.chip_width, spindle_speed=ds.spindle_speed, method="nearest").values
    np.testing.assert_array_equal(ds.slop_stable.values, stored)
    for fig in ("fig13_max_deflection", "fig14_slop_vs_timedomain", "fig15_chatter_frequency"):
        assert (store_path(cfg, "comparison").parent / "figures" / f"{fig}.png").is_file()



def test_a_boundary_below_the_grid_has_no_distance(cfg_factory):
    """Where either map is unstable already at the first chip width, its boundary lies at or
    below the grid: the distance there is NaN and counted apart, never a perfect 0 mm (both
    maps here are SLOP's own, so every other speed's distance is 0)."""
    cfg = cfg_factory("stage=slop", "timedomain.spindle_speed.step=150", "timedomain.chip_width.start=2",
                      "timedomain.chip_width.step=0.5")
    run(cfg, echo=lambda *_: None)
    s, _ = fake_timedomain(cfg, flip=[])
    res = run_stages(cfg, "compare")["compare"]
    ds = open_store(cfg, "comparison")
    below = ds.slop_b_crit.values == 2.0
    assert 0 < below.sum() < below.size
    assert np.all(np.isnan(ds.boundary_distance.values[below]))
    assert np.all(ds.boundary_distance.values[~below & np.isfinite(ds.slop_b_crit.values)] == 0.0)
    assert ds.attrs["speeds_with_a_boundary_below_the_grid"] == int(below.sum())
    assert ds.attrs["speeds_with_both_boundaries"] == int(np.sum(~below & np.isfinite(ds.slop_b_crit.values)))
    assert f"{int(below.sum())} with one at the first chip width 2 mm, below the grid: not measured" in res.summary


class _Images(HTMLParser):
    def __init__(self):
        super().__init__()
        self.src = []

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.src.append(dict(attrs)["src"])


def test_report_is_one_file_with_its_figures_embedded(cfg_factory, tmp_path):
    import base64
    import shutil

    cfg = cfg_factory("stage=figures")
    run(cfg, echo=lambda *_: None)
    report = store_path(cfg, "slop").parent / "report.html"
    mailed = tmp_path / "mailed.html"  # a copy far from the store still shows everything
    shutil.copy(report, mailed)
    text = mailed.read_text()
    parser = _Images()
    parser.feed(text)
    assert len(parser.src) == 6
    for src in parser.src:
        assert src.startswith("data:image/png;base64,"), src[:40]  # embedded: no link to follow
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert "feed: 0.04" in text and "loads computed" in text


def test_the_frequency_error_says_over_how_many_cuts(cfg_factory):
    """Cuts both call unstable without a time-domain frequency (stopped early by
    timedomain.early_stop) are left out of the frequency error, and the summary says over
    how many of them it is taken (the median moved from 6.8 to 3.8 Hz with early_stop,
    over 908 instead of 2055 cuts, without a word)."""
    cfg = cfg_factory("stage=slop", "timedomain.spindle_speed.step=150", "timedomain.chip_width.step=0.5")
    run(cfg, echo=lambda *_: None)
    fake_timedomain(cfg, flip=[])
    path = store_path(cfg, "timedomain")
    both = ~compare.slop_on_grid(context(cfg), grid_values(cfg.timedomain.chip_width),
                                 grid_values(cfg.timedomain.spindle_speed)).stable.values
    ds = xr.open_zarr(path).load()
    freq = ds.chatter_frequency.values.copy()
    unstable = np.argwhere(both)
    for i, j in unstable[: len(unstable) // 2]:  # half of them without a frequency, as early_stop leaves them
        freq[i, j] = np.nan
    ds["chatter_frequency"] = ds.chatter_frequency.copy(data=freq)
    with lock(path):
        from pipeline.store import write_atomic

        write_atomic(ds, path)
    res = run_stages(cfg, "compare")["compare"]
    out = open_store(cfg, "comparison")
    n_both, n_freq = int(both.sum()), int(both.sum()) - len(unstable) // 2
    assert out.attrs["cuts_with_a_frequency_error"] == n_freq
    assert f"over {n_freq} of {n_both} cuts both call unstable" in res.summary


def test_a_share_of_a_few_cuts_is_never_printed_as_0_or_100_percent():
    """From the static start 4 of 9191 cuts differ: the summary line and Fig. 14
    said 'agree 100.0%' and 'time-domain-only unstable 0.0%' beside the blue
    cells the figure shows; now 99.96% and 0.04% (and Fig. 14 counts the cuts)."""
    import xarray as xr

    from pipeline.config import percent
    from stages.compare import summary

    assert percent(4 / 9191) == "0.04%" and percent(1 - 4 / 9191) == "99.96%"
    assert percent(0.978) == "97.8%" and percent(0.0) == "0.0%" and percent(1.0) == "100.0%"
    agreement = np.zeros((91, 101), dtype=np.int8)
    agreement[:50] = 1
    agreement.flat[-4:] = 3
    ds = xr.Dataset({"agreement": (("chip_width", "spindle_speed"), agreement)},
                    coords={"chip_width": np.linspace(0.5, 5, 91), "spindle_speed": np.linspace(3000, 6000, 101)})
    ds.attrs.update(agreement_fraction=1 - 4 / 9191, fraction_both_stable=(41 * 101 - 4) / 9191,
                    fraction_both_unstable=50 * 101 / 9191, fraction_slop_only_unstable=0.0,
                    fraction_timedomain_only_unstable=4 / 9191, mean_abs_boundary_distance_mm=0.001,
                    speeds_with_both_boundaries=85, speeds_with_one_boundary=0, median_abs_frequency_error_hz=2.8)
    text = summary(ds)
    assert "agree 99.96%" in text and "SLOP-only unstable 0.0%," in text, text
    assert "time-domain-only unstable 0.04%;" in text, text
