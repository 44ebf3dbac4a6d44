"""Design and uncertainty studies (pipeline/study.py, stage study): one command,
one dataset; a grid point equals the main pipeline's SLOP map; zero spread is
the deterministic map; Sobol indices (a dummy key, the Ishigami function); the
interval narrows like 1/sqrt(N); a time-domain spot check; a killed study
resumes to an identical dataset; bad input refused before any work."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import xarray as xr
from omegaconf import OmegaConf

import pipeline
from pipeline import study
from pipeline.config import ConfigError
from pipeline.run import run

from .conftest import REPO, SMALL, context, make_cfg, open_store

#: the experiment of the small grid, as load() finds it (SMALL's keys that enter the identity)
SMALL_PARAMS = {"grid.spindle_speed.step": 30.0, "grid.chip_width.step": 0.1, "lobes.df": 0.5,
                "lobes.load_step": 1.0}


def quiet(cfg):
    return run(cfg, echo=lambda *_: None)


def with_study(cfg, **fields):
    """``cfg`` with study fields replaced (parameters: a whole new definition)."""
    OmegaConf.set_struct(cfg, False)
    for key, value in fields.items():
        cfg.study[key] = value
    OmegaConf.set_struct(cfg, True)
    return cfg


def load_study(root, name):
    return pipeline.load("study", name=name, root=root, **SMALL_PARAMS).load()


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A store root with the small grid's SLOP map of the defaults."""
    root = tmp_path_factory.mktemp("study") / "data"
    quiet(make_cfg(f"store.root={root}", *SMALL, "stage=slop"))
    return root, open_store(make_cfg(f"store.root={root}", *SMALL), "slop")


# --------------------------------------------------------------------------- a grid study
def test_a_grid_point_equals_the_slop_map_and_the_study_is_one_dataset(base):
    root, slop = base
    args = [f"store.root={root}", *SMALL, "stage=study", "study=preload",
            "study.parameters.joint.preload.values=[80.0,140.0]"]
    res = quiet(make_cfg(*args))["study"]
    assert res.numbers["complete"] and res.numbers["computed"] == 2
    ds = load_study(root, "preload")
    assert ds.preload.attrs["units"] == "N" and list(ds.preload.values) == [80.0, 140.0]
    assert ds.stable.dims == ("preload", "chip_width", "spindle_speed")
    # (a) the point of the default configuration is the main pipeline's SLOP map, cell for cell
    np.testing.assert_array_equal(ds.stable.sel(preload=140).values, slop.stable.values)
    np.testing.assert_array_equal(ds.b_crit.sel(preload=140).values, slop.b_crit.values)
    np.testing.assert_allclose(ds.linear_b_lim.sel(preload=140).values, slop.linear_b_lim.values, rtol=1e-12)
    assert ds.stable_share.sel(preload=140) == pytest.approx(float(slop.stable.mean()))
    # the most productive cut keeps its margins: stable up to b + 10 % and at speed +-1 %
    b, n = float(ds.best_chip_width.sel(preload=140)), float(ds.best_spindle_speed.sel(preload=140))
    box = slop.stable.sel(chip_width=slice(b, b * 1.1 + 1e-9), spindle_speed=slice(n * 0.99 - 1e-9, n * 1.01 + 1e-9))
    assert box.size and bool(box.all())
    assert float(ds.best_removal_rate.sel(preload=140)) == pytest.approx(b * 0.04 * math.pi * 0.1 * n / 60 * 60)
    # its figures, its section in the report and the index, the contract check
    ctx = context(make_cfg(*args))
    figs = sorted(p.name for p in study.figures_dir(ctx).glob("*.png"))
    assert figs == ["figD1_design_chart.png", "figD2_design_numbers.png"]
    report = (ctx.feed_dir() / "report.html").read_text()
    assert 'id="study-preload"' in report and "Fig. D1" in report
    index = (root / "index.html").read_text()
    assert "<h2>Studies</h2>" in index and "#study-preload" in index
    from pipeline.contract import check

    n_checked, problems = check(root)
    assert problems == [] and n_checked >= 2
    # a rerun computes nothing and starts no cluster; another definition is refused, naming what differs
    again = quiet(make_cfg(*args))["study"]
    assert again.numbers["computed"] == 0 and again.numbers["workers"] == "no workers needed"
    with pytest.raises(ConfigError, match=r"refusing to mix.*joint\.preload"):
        quiet(make_cfg(*args[:-1], "study.parameters.joint.preload.values=[80.0,200.0]"))


def test_zero_spread_gives_probabilities_of_0_or_1_equal_to_the_deterministic_map(base):
    root, slop = base
    # 6 samples: the 95 % Wilson interval of 6 stable ones reaches down to 0.61, so a recommendation at
    # confidence 0.6 (the interval's lower end must meet it)
    cfg = with_study(make_cfg(f"store.root={root}", *SMALL, "stage=study", "study=uncertainty"),
                     name="zero", samples=6, confidence=0.6, parameters={
                         "cutting": {"ks": {"dist": "normal", "relative": True, "mean": 1.0, "sd": 0.0}},
                         "structure": {"b1": {"dist": "lognormal", "relative": True, "median": 1.0, "sigma": 0.0}},
                         "joint": {"preload": {"dist": "uniform", "relative": True, "low": 1.0, "high": 1.0}}})
    quiet(cfg)
    ds = load_study(root, "zero")
    p = ds.probability_stable.values
    assert set(np.unique(p)) <= {0.0, 1.0}
    np.testing.assert_array_equal(p, slop.stable.values.astype(float))  # (b)
    for q in range(3):
        np.testing.assert_array_equal(ds.b_crit_quantile.isel(quantile=q).values, slop.b_crit.values)
    np.testing.assert_array_equal(ds.deterministic_stable.values, slop.stable.values)
    assert float(ds.recommended_chip_width) == float(ds.deterministic_best_chip_width)
    assert float(ds.probability_at_cut) == 1.0


def test_the_recommendation_needs_the_intervals_lower_end_to_meet_the_confidence(base):
    """One sample gives P = 1 with a Wilson interval of [0.21, 1]: no cut is
    recommended as stable with probability >= 0.95, and the study says how many
    samples can show it (73: n / (n + z^2) >= 0.95)."""
    from pipeline import study

    root, slop = base
    zero = {"joint": {"preload": {"dist": "uniform", "relative": True, "low": 1.0, "high": 1.0}}}
    cfg = with_study(make_cfg(f"store.root={root}", *SMALL, "stage=study", "study=uncertainty"),
                     name="one", samples=1, parameters=zero)
    res = quiet(cfg)["study"]
    ds = load_study(root, "one")
    assert float(ds.probability_at_cut) == 1.0 and np.isnan(float(ds.recommended_chip_width))
    assert np.isnan(float(ds.recommended_spindle_speed)) and np.isnan(float(ds.recommended_removal_rate))
    assert "no recommended cut" in res.summary and "study.samples >= 73" in res.summary
    assert float(ds.probability_stable_low.values.max()) == pytest.approx(1 / (1 + 1.959964 ** 2), rel=1e-5)
    # the rule itself: the lower end, not the point estimate
    p = np.array([[1.0, 1.0], [0.97, 0.96]])
    low = np.array([[0.96, 0.96], [0.93, 0.92]])
    args = (np.array([1.0, 2.0]), np.array([3000.0, 3030.0]), 0.04, np.ones(2), 0.95, (0.0, 0.0))
    assert study.recommend(low, *args)[:2] == (1.0, 3000.0)  # 2 mm has P >= 0.95 but a low end below it
    assert study.best_cut(p >= 0.95, *args[:4], args[-1])[:2] == (2.0, 3000.0)  # (the point estimate's pick)
    assert study.min_samples(0.95) == 73 and study.min_samples(0.95, "clopper-pearson") == 72
    assert study.min_samples(0.9) == 35
    for m in ("wilson", "clopper-pearson"):
        n = study.min_samples(0.95, m)
        assert study.interval(n, n, m)[0] >= 0.95 > study.interval(n - 1, n - 1, m)[0]


# --------------------------------------------------------------------------- Sobol indices
def test_the_sobol_code_path_gives_the_ishigami_indices():
    """SALib's published values for Ishigami (a = 7, b = 0.1): S1 = 0.3139, 0.4424, 0;
    ST = 0.5576, 0.4424, 0.2437, through the study's sampling and analysis functions."""
    params = [study.Param(key=f"x{i}", name=f"x{i}", units="1", base=0.0, dist="uniform", loc=-math.pi,
                          scale=2 * math.pi) for i in range(3)]
    x = study.sample_values(params, 4096, seed=3, sampling="sobol", sensitivity=True)
    y = np.sin(x[:, 0]) + 7 * np.sin(x[:, 1]) ** 2 + 0.1 * x[:, 2] ** 4 * np.sin(x[:, 0])
    s1, _, st, _ = study.sobol_indices(y, 3, seed=1)
    np.testing.assert_allclose(s1, [0.3139, 0.4424, 0.0], atol=0.03)
    np.testing.assert_allclose(st, [0.5576, 0.4424, 0.2437], atol=0.03)


def test_a_key_slop_does_not_depend_on_gets_sobol_indices_of_zero(base):
    root, _ = base
    cfg = with_study(make_cfg(f"store.root={root}", *SMALL, "stage=study", "study=sobol"), name="dummy", samples=16,
                     parameters={"cutting": {"ks": {"dist": "uniform", "relative": True, "low": 0.8, "high": 1.2}},
                                 "timedomain": {"dt": {"dist": "uniform", "low": 2.0e-5, "high": 5.0e-5}}})
    quiet(cfg)
    ds = load_study(root, "dummy")
    assert study.parameter_keys(ds) == ["cutting.ks", "timedomain.dt"]
    assert ds.parameter.attrs["flag_meanings"] == "cutting.ks timedomain.dt"
    dt = ds.sel(parameter=1)
    for name in ("S1_b_crit", "ST_b_crit"):
        v = dt[name].values
        assert np.all(np.abs(v[np.isfinite(v)]) <= 0.03), name  # (c)
        assert np.isfinite(v).any()
    assert abs(float(dt.S1_stable_share)) <= 0.03 and abs(float(dt.ST_stable_share)) <= 0.03
    assert float(ds.ST_stable_share.sel(parameter=0)) > 0.5  # Ks explains the variance
    for name in ("S1_b_crit_mean_conf", "ST_b_crit_mean_conf"):  # the speeds' mean has its interval too
        assert ds[name].dims == ("parameter",) and ds[name].attrs["units"] == "1" and "95 %" in ds[name].long_name
        assert np.all(np.asarray(ds[name].values)[np.isfinite(ds[name].values)] >= 0)
    assert (study.figures_dir(context(cfg)) / "figU2_sobol_indices.png").is_file()
    # 2 x 16 independent draws cannot show P(stable) >= 0.95 (73 needed): the base N it needs, a power of 2
    assert json.loads(ds.attrs["headline"])["min_study_samples_for_confidence"] == 64
    # every variable the study wrote is declared (study.KIND_VARIABLES) and the contract checks it: its dims and
    # units, and no undeclared one
    from pipeline import contract

    path = next(root.glob("experiments/*/studies/dummy.zarr"))
    assert {"S1_b_crit", "ST_stable_share_conf", "probability_stable", "deterministic_b_crit",
            "b_crit_quantile"} <= set(ds.data_vars)
    assert contract.check_store(path, "study") == []
    from pipeline import declared

    table = dict(study.table())
    table["ST_b_crit"] = declared.Var(("parameter",), "1", "changed")
    table["S1_stable_share"] = declared.Var(("parameter",), "mm", "changed")
    del table["probability_stable_low"]
    spec = {**contract.stores()["study"], "vars": table}
    import unittest.mock

    with unittest.mock.patch.dict(contract.stores(), {"study": spec}):
        problems = contract.check_store(path, "study")
    assert any("ST_b_crit has dims" in p for p in problems), problems
    assert any("S1_stable_share units '1', expected 'mm'" in p for p in problems), problems
    assert any("probability_stable_low is not one of a study store's" in p for p in problems), problems
    # the dims exactly: a per-point variable without its point dim, a montecarlo statistic with one
    from pipeline import store

    real = store.open_zarr

    def wrong(*args, **kwargs):
        ds = real(*args, **kwargs).copy()
        ds["stable"] = ds.stable.isel(sample=0, drop=True)
        ds["S1_b_crit_mean"] = ds.S1_b_crit_mean.expand_dims(sample=ds.sample.size)
        return ds

    with unittest.mock.patch.object(store, "open_zarr", wrong):
        problems = contract.check_store(path, "study")
    assert any("stable has dims ('chip_width', 'spindle_speed'), expected ('sample', 'chip_width'" in p
               for p in problems), problems
    assert any("S1_b_crit_mean has dims ('sample', 'parameter'), expected ('parameter',)" in p for p in problems), \
        problems


# --------------------------------------------------------------------------- probabilities
@pytest.fixture(scope="module")
def montecarlo(base):
    root, _ = base
    cfg = with_study(make_cfg(f"store.root={root}", *SMALL, "stage=study", "study=uncertainty",
                              "timedomain.dt=1e-4"), name="mc", samples=160, sampling="random", parameters={
        "cutting": {"ks": {"dist": "normal", "relative": True, "mean": 1.0, "sd": 0.05, "low": 0.8, "high": 1.2}},
        "joint": {"preload": {"dist": "uniform", "relative": True, "low": 0.8, "high": 1.2}}})
    quiet(cfg)
    return cfg, pipeline.load("study", name="mc", root=root, **SMALL_PARAMS, **{"timedomain.dt": 1e-4}).load()


def test_the_interval_narrows_like_one_over_sqrt_n(montecarlo):
    _, ds = montecarlo
    stable = ds.stable.values
    n = stable.shape[0] // 4
    widths = []
    for count in (n, 4 * n):
        k = stable[:count].sum(axis=0)
        lo, hi = study.interval(k, count)
        widths.append(hi - lo)
    p = stable.mean(axis=0)
    inner = (p > 0.2) & (p < 0.8) & (stable[:n].mean(axis=0) > 0.1) & (stable[:n].mean(axis=0) < 0.9)
    assert inner.sum() > 20
    ratio = widths[1][inner].mean() / widths[0][inner].mean()
    assert 0.5 * 0.85 <= ratio <= 0.5 * 1.15, ratio  # (d)
    np.testing.assert_allclose(widths[1], ds.probability_stable_high - ds.probability_stable_low)
    lo, hi = study.interval(np.array([0, 3, 40]), 40, "clopper-pearson")
    assert lo[0] == 0 and hi[2] == 1 and lo[1] < 3 / 40 < hi[1]


def test_a_time_domain_spot_check_agrees_with_the_probabilities(montecarlo):
    cfg, ds = montecarlo
    rows = study.spot_check(cfg, ds, cuts=4, configs=20, seed=7)
    assert len(rows) == 4 and all(0.2 < r["predicted"] < 0.8 for r in rows)
    assert sum(r["inside"] for r in rows) >= 3, rows  # (e), small


# --------------------------------------------------------------------------- resuming
def test_a_killed_study_resumes_to_an_identical_dataset(tmp_path):
    args = [*SMALL, "stage=study", "study=uncertainty", "study.samples=24", "study.seed=5"]
    killed, fresh = tmp_path / "killed", tmp_path / "fresh"
    cmd = [sys.executable, "-m", "pipeline", f"store.root={killed}", *args]
    # each task (3 points) sleeps 2 s, as in the Ctrl-C test below: a poller delayed by a loaded
    # machine still kills the run with some but not all of its points done
    env = {**os.environ, study.TEST_SLEEP_ENV: "2.0"}
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    path = None
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            found = list(killed.glob("experiments/*/studies/uncertainty.zarr"))
            if found and (found[0] / "manifest.json").exists():
                path = found[0]
                done = study.state(path, repair=False).done
                if 0 < done.sum() < done.size:
                    break
            time.sleep(0.1)
        else:
            pytest.fail("the study never had some but not all of its points done")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not study.state(path, repair=False).done.all()
    assert "study" in pipeline.experiments(killed)["incomplete"].str.split().sum()  # listed as not finished
    res = quiet(make_cfg(f"store.root={killed}", *args))["study"]
    assert 0 < res.numbers["already_done"] < 24 and res.numbers["complete"]
    quiet(make_cfg(f"store.root={fresh}", *args))
    a = xr.open_zarr(path, consolidated=None).load()
    b = xr.open_zarr(next(fresh.glob("experiments/*/studies/uncertainty.zarr")), consolidated=None).load()
    xr.testing.assert_identical(a.drop_attrs(), b.drop_attrs())
    same = {k for k in a.attrs if k != "config"}  # the recorded configuration names its store root
    assert {k: a.attrs[k] for k in same} == {k: b.attrs[k] for k in same}
    pipeline.store.verify(path)  # whole: every file in its manifest


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("fields,needle", [
    ({"parameters": {"joint": {"prelaod": {"values": [1.0]}}}}, r"joint\.prelaod.*did you mean joint\.preload"),
    ({"parameters": {"timedomain": {"chunk": {"values": [1.0, 2.0]}}}}, r"timedomain\.chunk.*not a numeric"),
    ({"parameters": {"cluster": {"connect_timeout": {"values": [1.0]}}}}, r"cluster\.connect_timeout"),
    ({"parameters": {"joint": {"preload": {"start": 400.0, "stop": 50.0, "num": 8}}}},
     r"study\.parameters\.joint\.preload: start=400 > stop=50: the range is empty"),
    ({"parameters": {"joint": {"preload": {"values": []}}}}, r"joint\.preload\.values: empty"),
    # a grid over a key the study's results do not depend on: identical maps, an arbitrary "best" design
    ({"parameters": {"lobes": {"load_step": [0.5, 5.0, 50.0]}}},
     r"study\.parameters\.lobes\.load_step: a grid study's results do not depend on lobes\.load_step.*"
     r"structure, joint, cutting\.ks, cutting\.angle, feed, lobes\.f_min"),
    ({"parameters": {"timedomain": {"kick": [0.1, 1000.0]}}}, r"do not depend on timedomain\.kick"),
    # the same key nested and dotted: refused, not run with the dotted values under two dims of one name
    ({"parameters": {"joint": {"preload": {"values": [100.0, 140.0]}}, "joint.preload": {"values": [200.0, 300.0]}}},
     r"study\.parameters\.joint\.preload: given twice \(as joint: \{preload\} and as joint\.preload"),
    # a step that does not divide stop - start: refused as the grid keys refuse it, not ended short of 400
    ({"parameters": {"joint": {"preload": {"start": 70.0, "stop": 400.0, "step": 70.0}}}},
     r"study\.parameters\.joint\.preload: step=70 N does not divide stop - start = 330 N .*give a stop on the "
     r"grid \(350 or 420\)"),
    ({"parameters": {"joint": {"preload": {"start": 100.0, "stop": 200.0, "num": 1}}}},
     r"study\.parameters\.joint\.preload\.num=1: a range from start=100 to stop=200 needs num >= 2"),
    ({"parameters": {"joint": {"preload": {"values": [-5.0, 140.0]}}}}, r"joint\.preload: -5 N is unphysical"),
    ({"kind": "montecarlo", "samples": 10, "parameters": {"joint": {"preload": {"dist": "normal", "sd": 20.0}}}},
     r"study\.parameters\.joint\.preload: this normal distribution without truncation can produce values <= 0 N"),
    ({"kind": "montecarlo", "samples": 10, "parameters": {"structure": {"b1": {"dist": "normal", "sd": 100.0}}}},
     r"structure\.b1.*values < 0 N s/m"),
    ({"kind": "montecarlo", "samples": 10_000_000,
      "parameters": {"joint": {"preload": {"dist": "lognormal", "sigma": 0.2}}}}, r"study\.samples=10000000.*limits\."),
    ({"kind": "montecarlo", "samples": 10, "parameters": {"joint": {"preload": {"dist": "lognormal", "sigma": 9.0}}}},
     r"joint\.preload=.*is refused"),
    # a truncation with (almost) no probability left, in ln space where the samples are drawn: every sample had
    # sat at 200 N (a plausible preload of another distribution than the one given), or been inf
    ({"kind": "montecarlo", "samples": 10,
      "parameters": {"joint": {"preload": {"dist": "lognormal", "sigma": 0.01, "low": 200.0}}}},
     r"study\.parameters\.joint\.preload: ln\(low\) lies 35\.7 sigma from ln\(median\) \(median 140 N, low 200 N, "
     r"sigma 0\.01 of ln x\): the truncation keeps a probability of 6\.3e-279 .*allowed: low\.\.high within 30 sigma "
     r"of ln x from ln\(median\), low <= median exp\(30 sigma\) = 189 N and high >= median exp\(-30 sigma\) = 103\.7 N"),
    ({"kind": "montecarlo", "samples": 10, "parameters": {"joint": {"preload": {
        "dist": "lognormal", "relative": True, "median": 1.0, "sigma": 0.01, "high": 0.7}}}},
     r"joint\.preload: ln\(high\) lies 35\.7 sigma from ln\(median\) \(median 140 N, high 98 N"),
    ({"kind": "montecarlo", "samples": 10,
      "parameters": {"joint": {"preload": {"dist": "lognormal", "sigma": 1e-300, "low": 150.0}}}},
     r"joint\.preload: ln\(low\) lies 6\.9e\+298 sigma .*keeps a probability of below 1e-300"),
    ({"kind": "montecarlo", "samples": 10, "parameters": {"joint": {"preload": {"dist": "normal", "sd": 1.0, "low": 200.0}}}},
     r"joint\.preload: low 200 N lies 60 sd from the mean 140 N .*low <= mean \+ 30 sd = 170 N"),
    # a cut between the map's cells: its probability had been the nearest cell's, silently
    ({"kind": "montecarlo", "samples": 10, "cut_chip_width": 3.33, "cut_spindle_speed": 5000.0,
      "parameters": {"joint": {"preload": {"dist": "uniform", "relative": True, "low": 0.8, "high": 1.2}}}},
     r"study\.cut_chip_width=3\.33 mm: not a cell of the map \(grid\.chip_width: 0\.5 to 5 step 0\.05 mm\); "
     r"the nearest: 3\.3 or 3\.35 mm"),
    ({"kind": "montecarlo", "samples": 10, "cut_chip_width": 3.3, "cut_spindle_speed": 5001.0,
      "parameters": {"joint": {"preload": {"dist": "uniform", "relative": True, "low": 0.8, "high": 1.2}}}},
     r"study\.cut_spindle_speed=5001 rpm: not a cell of the map \(grid\.spindle_speed: 3000 to 6000 step 12 rpm\); "
     r"the nearest: 4992 or 5004 rpm"),
])
def test_bad_study_input_is_refused_before_any_work_naming_the_key(tmp_path, fields, needle):
    root = tmp_path / "data"
    cfg = with_study(make_cfg(f"store.root={root}", "stage=study", "study=preload"), **fields)
    with pytest.raises(ConfigError, match=needle):
        quiet(cfg)
    assert not root.exists()


def test_a_distribution_leaving_the_domain_of_a_key_the_old_table_missed_is_refused(tmp_path):
    """The domain a study's distribution must stay inside is the key's schema field's: study.py's own table
    (DOMAIN) knew joint.k, joint.preload, joint.stiffness and no other law's key, so a normal without
    truncation over a law's positive stiffness (here a law defined outside conf/, as a user's would be)
    passed the check, and was left to the samples the check happened to see; now it is refused before any
    work, naming the key and what is allowed, as for the shipped laws' keys."""
    from dataclasses import dataclass, field

    from pipeline.physics.joints import LAWS, LinearJoint

    @dataclass(frozen=True)
    class RateJoint(LinearJoint):
        name = "rate_domain_test"

        @dataclass
        class Config:
            law: str = "rate_domain_test"
            rate: float = field(default=5.995083e7, metadata={"units": "N/m", "domain": "(0, inf)"})

        @classmethod
        def from_config(cls, values):
            return cls(k=float(values["rate"]))

    try:
        cfg = make_cfg(f"store.root={tmp_path}", *SMALL, "joint=rate_domain_test", "stage=study",
                       "study=uncertainty", "study.samples=8")
        with_study(cfg, parameters={"joint": {"rate": {"dist": "normal", "sd": 1e6}}})
        with pytest.raises(ConfigError, match=r"study\.parameters\.joint\.rate: this normal distribution without "
                                              r"truncation can produce values <= 0 N/m, which is unphysical "
                                              r"\(joint\.rate must be > 0 N/m\); truncate it"):
            study.check(cfg)
        with_study(cfg, parameters={"joint": {"rate": {"dist": "normal", "sd": 1e6, "low": 5e7}}})
        study.check(cfg)  # truncated inside the domain: accepted
        # the time-domain ranges were missing from the table too
        with_study(cfg, parameters={"timedomain.spindle_speed.step": {"dist": "normal", "mean": 60.0, "sd": 5.0}})
        with pytest.raises(ConfigError, match=r"timedomain\.spindle_speed\.step: this normal distribution without "
                                              r"truncation can produce values <= 0 rpm"):
            study.check(cfg)
    finally:
        LAWS.pop("rate_domain_test", None)


def test_a_study_coordinate_has_the_units_its_key_declares():
    """A varied key's coordinate takes its units from the schema: timedomain.spindle_speed.step was stored
    with units "1" (UNITS.get(key, "1")); it is in rpm."""
    cfg = with_study(make_cfg("stage=study", "study=uncertainty"), parameters={
        "timedomain.spindle_speed.step": {"dist": "uniform", "low": 20.0, "high": 40.0},
        "joint": {"preload": {"dist": "uniform", "relative": True, "low": 0.8, "high": 1.2}}})
    step, preload = study.parameters(cfg)
    assert (step.units, preload.units) == ("rpm", "N")
    # nested by group as in conf/, a key named like a range's field (step) is that key, not a range of its group
    nested = with_study(make_cfg("stage=study", "study=uncertainty"), parameters={
        "timedomain": {"spindle_speed": {"step": {"dist": "uniform", "low": 20.0, "high": 40.0}}}})
    assert study.parameters(nested) == [step]
    ds = study.template(study.design(cfg, [step, preload]), np.array([1.0, 2.0]), np.array([3000.0, 4000.0]), 0.04)
    assert ds["step"].attrs["units"] == "rpm" and ds["preload"].attrs["units"] == "N"


def test_a_lognormal_truncation_is_judged_in_ln_space_where_it_is_drawn():
    """The samples are ln x = ln(median) + sigma Z with Z truncated: 29 sigma of ln x is kept (every sample
    finite, at or above low), and so is a heavy tail's low 31 standard deviations of x above the median
    (5.9 sigma of ln x: P = 1.6e-9, a real truncation); 31 sigma of ln x is refused."""
    def param(**spec):
        cfg = with_study(make_cfg("stage=study", "study=uncertainty"),
                         parameters={"joint": {"preload": {"dist": "lognormal", **spec}}})
        return study.parameters(cfg)[0]

    low = 140.0 * math.exp(0.29)
    v = study.sample_values([param(sigma=0.01, low=low)], 64, 1, "lhs", False)
    assert np.isfinite(v).all() and low <= v.min() and v.max() < 1.01 * low
    low = 140.0 + 31 * 140.0 * math.sqrt(math.exp(0.25) * (math.exp(0.25) - 1))  # 2761 N
    v = study.sample_values([param(sigma=0.5, low=low)], 64, 1, "lhs", False)
    assert np.isfinite(v).all() and low <= v.min() and v.max() > 1.3 * low  # a tail, not a pile at its edge
    with pytest.raises(ConfigError, match=r"ln\(low\) lies 31 sigma from ln\(median\)"):
        param(sigma=0.01, low=140.0 * math.exp(0.31))


def test_a_study_needs_a_definition_and_other_runs_are_unaffected(tmp_path):
    root = tmp_path / "data"
    with pytest.raises(ConfigError, match="stage=study: choose a study with study=NAME"):
        quiet(make_cfg(f"store.root={root}", "stage=study"))
    assert not root.exists()
    from pipeline.experiment_store import identity_params

    assert identity_params(make_cfg("study=sobol")) == identity_params(make_cfg())
    assert json.loads(json.dumps(study.resolved(make_cfg("study=uncertainty"))))["resolved"]["cutting.ks"] == {
        "dist": "normal", "mean": 3500.0, "sd": 175.0, "low": 2800.0, "high": 4200.0}


def test_ctrl_c_in_a_study_prints_one_message_and_keeps_the_work(tmp_path):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) stops a study with exit 130 and
    one line saying how many of all its points are done and kept (the regions' loop, shared with the
    sweeps), also in a run that resumed a study interrupted before."""
    import re

    from .stages.test_timedomain import ctrl_c_answered

    root = tmp_path / "data"
    args = [*SMALL, "stage=study", "study=uncertainty", "study.samples=24", "study.seed=5"]
    # Each task (3 points) sleeps 2 s: a poller delayed by a loaded machine still sees the first
    # round done well before the run could finish (at 0.4 s, CI once saw the resumed run end with
    # exit 0 before its Ctrl-C arrived).
    env = {**os.environ, study.TEST_SLEEP_ENV: "2.0"}

    def interrupted_after(more_than: int) -> tuple[int, int]:
        """Start the study, Ctrl-C it once more than ``more_than`` points are done: (points done
        said, points done in the store)."""
        proc = subprocess.Popen([sys.executable, "-m", "pipeline", f"store.root={root}", *args], cwd=REPO,
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True, preexec_fn=ctrl_c_answered)
        try:
            deadline = time.time() + 120
            while time.time() < deadline:
                found = list(root.glob("experiments/*/studies/uncertainty.zarr"))
                if (found and (found[0] / "manifest.json").exists()
                        and study.state(found[0], repair=False).done.sum() > more_than):
                    break
                assert proc.poll() is None
                time.sleep(0.1)
            else:
                pytest.fail(f"the study never had more than {more_than} points done")
            os.killpg(proc.pid, signal.SIGINT)
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        assert proc.returncode == 130
        lines = [line for line in err.replace("\r", "\n").splitlines() if line.strip() and "point/s" not in line
                 and not line.startswith("study uncertainty")]
        assert len(lines) == 1, lines
        said = re.match(r"interrupted: (\d+) of 24 points are done and kept; rerun the same command", lines[0])
        assert said, lines[0]
        return int(said.group(1)), int(study.state(found[0], repair=False).done.sum())

    said, done = interrupted_after(0)
    assert 0 < said <= done < 24
    said_again, done_again = interrupted_after(done)  # the resumed run counts the points done before too
    assert done < said_again <= done_again


def test_sobol_indices_wider_than_their_intervals_are_not_called_a_ranking():
    """study.samples=2 printed 'cutting.angle 0.37, structure.b2 0.19, ...' as a ranking while
    the intervals' half widths reached 7.35: each index is given with its +- and, when the
    widest interval exceeds the largest index, the headline says there is no ranking."""
    from pipeline.study import headline_text

    wide = {"samples": 2, "sobol_ranking_stable_share": ["cutting.angle", "structure.b2"],
            "ST_stable_share": {"cutting.angle": 0.37, "structure.b2": 0.19},
            "ST_stable_share_conf": {"cutting.angle": 0.67, "structure.b2": 7.35}}
    text = headline_text("sobol", wide)
    assert "cutting.angle 0.37 +- 0.67, structure.b2 0.19 +- 7.35" in text and "no ranking" in text
    narrow = {**wide, "ST_stable_share_conf": {"cutting.angle": 0.05, "structure.b2": 0.04}}
    assert "no ranking" not in headline_text("sobol", narrow)


def test_a_grid_whose_points_tie_says_so_instead_of_naming_a_best_design():
    """A grid over slop.baseline_load (it moves only the linear lobes) gave three identical SLOP
    maps and the headline 'largest stable share 45.5% at baseline_load=0, most productive cut
    235.8 cm3/min at baseline_load=0': the first point of a tie, read as the best design."""
    p = study.Param(key="slop.baseline_load", name="baseline_load", units="N", base=0.0, values=(0.0, 50.0, 100.0))
    des = study.Design("grid", [p], ("baseline_load",), (3,), np.array([[0.0], [50.0], [100.0]]))
    ds = xr.Dataset({"stable_share": (("baseline_load",), [0.455, 0.455, 0.455]),
                     "best_removal_rate": (("baseline_load",), [235.8, 235.8, 235.8])})
    h = study.grid_headline(ds, des)
    assert h["best_stable_share_points"] == 3 and h["best_removal_rate_points"] == 3
    text = study.headline_text("grid", h)
    assert text.count("a tie: all points have the same") == 2 and "none is the best" in text, text
    ds2 = ds.assign(stable_share=(("baseline_load",), [0.3, 0.455, 0.455]),
                    best_removal_rate=(("baseline_load",), [200.0, 210.0, 235.8]))
    h2 = study.grid_headline(ds2, des)
    text2 = study.headline_text("grid", h2)
    assert "a tie: 2 of 3 points have the same stable share" in text2 and text2.count("a tie") == 1, text2
    assert h2["best_design"] == {"baseline_load": 50.0} and h2["most_productive_design"] == {"baseline_load": 100.0}


def test_a_range_by_num_has_the_values_a_range_by_step_has():
    """feed: {start: 0.01, stop: 0.1, num: 10} gave the point feed=0.04000000000000001 (linspace),
    whose robust map is looked for in feed-0.04000000000000001/ under another key and never found,
    and ds.sel(feed=0.04) failed; the same range by step gave 0.04."""
    def values(spec):
        cfg = with_study(make_cfg("stage=study", "study=preload"), parameters={"feed": spec})
        return [float(v) for v in study.parameters(cfg)[0].values]

    by_num = values({"start": 0.01, "stop": 0.1, "num": 10})
    assert by_num == values({"start": 0.01, "stop": 0.1, "step": 0.01})
    assert 0.04 in by_num and 0.07 in by_num and by_num[-1] == 0.1


def test_a_sobol_study_too_small_to_recommend_says_which_samples_it_counted():
    """study=sobol study.samples=32 said 'with 64 samples the 95 % interval of P(stable) cannot
    reach 0.95 (it needs study.samples >= 64)': 64 were the rows A and B of the base N = 32."""
    h = {"samples": 64, "study_samples": 32, "min_samples_for_confidence": 73,
         "min_study_samples_for_confidence": 64, "confidence": 0.95, "recommended_chip_width_mm": math.nan}
    text = study.headline_text("montecarlo", h)
    assert "with 64 independent samples (rows A and B of Saltelli's design, study.samples=32)" in text, text
    assert "it needs study.samples >= 64" in text
    plain = study.headline_text("montecarlo", {**h, "samples": 40, "study_samples": 40,
                                               "min_study_samples_for_confidence": 73})
    assert "with 40 samples the 95 % interval" in plain and "Saltelli" not in plain, plain


def test_the_variance_weighted_mean_of_the_sobol_indices_has_its_bootstrap_interval():
    """S1_b_crit_mean and ST_b_crit_mean (the indices over the speeds, Fig. U2's b_crit panel, the
    README's table) were stored and headlined without an interval, though the figure's caption
    promised bootstrap intervals. Every speed is resampled with the same rows, so the mean's own
    bootstrap follows: of columns y and 2 y + 1 (the same indices) it is the column's interval,
    and of two different columns at most the weighted mean of theirs."""
    params = [study.Param(key=f"x{i}", name=f"x{i}", units="1", base=0.0, dist="uniform", loc=-math.pi,
                          scale=2 * math.pi) for i in range(3)]
    x = study.sample_values(params, 256, seed=3, sampling="sobol", sensitivity=True)
    y = np.sin(x[:, 0]) + 7 * np.sin(x[:, 1]) ** 2 + 0.1 * x[:, 2] ** 4 * np.sin(x[:, 0])
    Y = np.column_stack([y, 2 * y + 1, x[:, 0] + 0.3 * x[:, 2]])
    s1, s1c, st, stc, s1_boot, st_boot = study.sobol_indices(Y, 3, seed=1, resamples=True)
    assert s1_boot.shape == st_boot.shape == (study.SOBOL_RESAMPLES, 3, 3)
    np.testing.assert_allclose(study.sobol_indices(Y, 3, seed=1)[3], stc)  # the same numbers as before
    mean, half = study.weighted_index(st, st_boot, np.array([1.0, 3.0, 0.0]))
    np.testing.assert_allclose(mean, st[:, 0], rtol=1e-12)
    np.testing.assert_allclose(half, stc[:, 0], rtol=1e-9)
    w = np.array([1.0, 0.0, 2.0])
    mean, half = study.weighted_index(s1, s1_boot, w)
    np.testing.assert_allclose(mean, (s1[:, 0] + 2 * s1[:, 2]) / 3, rtol=1e-12)
    assert np.all(half > 0) and np.all(half <= (s1c[:, 0] + 2 * s1c[:, 2]) / 3 + 1e-12)
    assert np.isnan(study.weighted_index(s1, s1_boot, np.zeros(3))[1]).all()


def test_an_output_constant_in_the_independent_rows_has_no_sobol_indices_not_zero():
    """A speed whose b_crit is the same in every row A and B of Saltelli's design but differs in a
    mixed row AB_i has no variance to share; SALib's estimators gave S1 = ST = 0 with half widths 0
    (its warning silenced), a certain 'no influence', where the docs promise NaN."""
    d, n = 2, 16
    y = np.zeros(n * (d + 2))
    y[1] = 1.0  # row AB_1 of the first base sample
    for v in study.sobol_indices(y, d):
        assert np.isnan(v).all(), v
    y[0] = 1.0  # row A of it: now the independent rows vary
    assert np.isfinite(study.sobol_indices(y, d)[2]).all()


def test_a_study_store_made_before_the_statistics_changed_is_refused_not_reported():
    """The statistics of a finished study are made once (its store is whole afterwards), so a study
    finished by format 1 (no S1/ST_b_crit_mean_conf; 0 +- 0 indices where only a mixed row AB_i
    varied) was reported complete with them on every rerun; format 2 makes its key another, and a
    rerun refuses it naming 'format: 1 in the store, 2 now'."""
    from stages import registry

    assert registry()["study"].format == 2


def test_the_samples_a_study_is_told_it_needs_are_a_count_it_accepts():
    """sampling=sobol (a power of 2) with too few samples said 'it needs study.samples >= 73';
    study.samples=73 is refused ('needs a power of 2 (e.g. 64)') and 64 cannot reach 0.95 either:
    the advice went round in a circle. It is the next power of 2, 128."""
    need = study.min_samples(0.95)
    assert need == 73
    assert study.min_study_samples(need, "sobol", False) == 128
    assert study.min_study_samples(need, "lhs", False) == study.min_study_samples(need, "random", False) == 73
    assert study.min_study_samples(need, "lhs", True) == 64  # Saltelli: 2 x 64 rows A and B
    assert study.min_study_samples(64, "sobol", False) == 64 and study.min_study_samples(64, "x", True) == 32
    cfg = with_study(make_cfg("stage=study", "study=uncertainty"), sampling="sobol", samples=128)
    study.check(cfg)  # accepted


def test_a_study_chunk_gone_after_its_check_is_refused_not_read_as_the_fill_value(tmp_path, monkeypatch):
    """The study stage read its own store with a plain ``xr.open_zarr`` after checking its regions (``state(...,
    data=False)``): a chunk of b_crit gone in between was read as NaN (no unstable width) into the headline and the
    finished store's manifest, exit 0. Through ``store.open_zarr`` the chunks of the points marked done are
    expected: ``DamagedStore`` names the store and the chunk."""
    from pipeline import store

    root = tmp_path / "data"
    args = [f"store.root={root}", *SMALL, "stage=study", "study=preload", "study.parameters.joint.preload.values=[80.0,140.0]"]
    real = study.state

    def checked_then_damaged(path, **kw):
        st = real(path, **kw)
        if kw.get("data") is False:
            (path / "b_crit" / "c" / "0" / "0").unlink()
        return st

    monkeypatch.setattr(study, "state", checked_then_damaged)
    with pytest.raises(store.DamagedStore, match=r"b_crit/c/0/0"):
        quiet(make_cfg(*args))
