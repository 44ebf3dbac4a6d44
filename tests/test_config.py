"""Every bad value stops the run before any computation, names the key, writes nothing."""
import re
import subprocess
import sys

import pytest

from pipeline.config import ConfigError
from pipeline.run import run

from .conftest import CONF, make_cfg

REPO = CONF.parent


@pytest.mark.parametrize("override,key", [
    ("feed=0", "feed"),
    ("feed=-0.04", "feed"),
    ("joint.preload=0", "joint.preload"),
    ("joint.preload=-140", "joint.preload"),
    ("structure.mass=-85", "structure.mass"),
    ("grid.spindle_speed.stop=2000", "grid.spindle_speed"),      # reversed range
    ("grid.spindle_speed.stop=3000", "grid.spindle_speed"),      # empty range
    ("grid.chip_width.step=0", "grid.chip_width.step"),
    ("grid.spindle_speed.step=7", "grid.spindle_speed: step=7 rpm does not divide stop - start = 3000 rpm"),
    ("grid.spindle_speed.step=5000", "grid.spindle_speed: step=5000 rpm does not divide"),  # one speed, 3000
    ("timedomain.chip_width.step=0.2", "timedomain.chip_width: step=0.2 mm does not divide"),
    ("grid.chip_width.step=-0.05", "grid.chip_width.step"),
    ("cutting.ks=0", "cutting.ks"),
    ("cutting.ks=3.5", "cutting.ks"),                   # GPa typed as MPa: every cut would be stable
    ("cutting.ks=3.5e9", "cutting.ks"),                 # Pa typed as MPa
    ("cutting.angle=95", "cutting.angle"),
    ("cutting.angle=0.5236", "cutting.angle=0.5236: must be from 1 to 89 deg"),  # radians: 30 deg
    ("lobes.load_step=0", "lobes.load_step"),
    ("figures.feeds=[0.04,-1]", "figures.feeds"),
    ("impact.peak_forces=[50,500]", "impact.peak_forces"),   # two forces, four durations
    ("impact.durations=[2,0,2,2]", "impact.durations"),
    ("impact.length=0.001", "impact.length"),
    ("impact.dt=0.01", "impact.dt"),                   # the 2 ms pulse would not be sampled
    ("figures.fig5_load=-5", "figures.fig5_load"),
    ("figures.dpi=0", "figures.dpi"),
    ("lobes.df=1000", "lobes.df"),                      # one-point frequency grid
    ("lobes.f_max=60", "lobes.f_max"),                  # below both modes (76 and 203 Hz): no lobe at all
    ("lobes.f_min=100", "lobes.f_min"),                 # above the first mode
    ("grid.chip_width.stop=100000", "grid.chip_width"),  # 2 million chip widths
    ("lobes.load_step=0.001", "lobes.load_step"),        # 350000 cached loads
    ("grid.spindle_speed.step=0.001", "grid.spindle_speed"),  # 3 million speeds x 91 widths
])
def test_bad_value_names_the_key_and_writes_nothing(tmp_path, override, key):
    root = tmp_path / "data"
    cfg = make_cfg(f"store.root={root}", override)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        run(cfg, echo=lambda *_: None)
    assert not root.exists()


@pytest.mark.parametrize("overrides,match", [
    # robust.max_perturbation=0.01 feeds (0.4 um at 0.04 mm/rev) under timedomain.kick=4 um: every locally stable
    # cut robust by construction (it ran and reported 'unsafe 0.0%')
    (["stage=robust", "robust.max_perturbation=0.01", "timedomain.kick=4"],
     r"robust\.max_perturbation=0\.01 feeds = 0\.4 um .* timedomain\.kick=4 um"),
    # without dampers the modes are undamped: their lobes are singular, not the limit of a small damping
    (["stage=slop", "structure.b1=0", "structure.b2=0"], r"structure\.b1, structure\.b2: the mode at .* is undamped"),
])
def test_a_run_that_would_mean_nothing_is_refused_before_any_work(tmp_path, overrides, match):
    root = tmp_path / "data"
    with pytest.raises(ConfigError, match=match):
        run(make_cfg(f"store.root={root}", *overrides), echo=lambda *_: None)
    assert not root.exists()


def test_a_band_that_misses_a_loaded_mode_is_refused_naming_the_load(tmp_path):
    """lobes.f_min=70 Hz holds the unloaded slide's first mode (76.2 Hz) but not the same mode
    under load (67.3 Hz at 260.5 N): the lobes stage refuses, naming the key and the load."""
    cfg = make_cfg(f"store.root={tmp_path / 'data'}", "lobes.f_min=70", "stage=slop")
    with pytest.raises(ConfigError, match=r"stage lobes: lobes\.f_min=70 Hz: must be <= 63\.\d+ Hz .* at the "
                                          r"load 260\.5 N"):
        run(cfg, echo=lambda *_: None)


@pytest.mark.parametrize("text,message", [
    ("x,y\n-1,-1\n0,0\n1,1\n", "header"),
    ("deflection_um,force_N\n-1,-10\n0,5\n1,10\n", "F\\(0\\) must be 0"),
])
def test_unreadable_joint_table(tmp_path, text, message):
    csv = tmp_path / "bad.csv"
    csv.write_text(text)
    root = tmp_path / "data"
    cfg = make_cfg(f"store.root={root}", "joint=tabulated", f"joint.table={csv}")
    with pytest.raises(ConfigError, match="joint.table.*" + message):
        run(cfg, echo=lambda *_: None)
    assert not root.exists()


def test_missing_joint_table(tmp_path):
    root = tmp_path / "data"
    cfg = make_cfg(f"store.root={root}", "joint=tabulated", f"joint.table={tmp_path / 'nope.csv'}")
    with pytest.raises(ConfigError, match="joint.table.*not found"):
        run(cfg, echo=lambda *_: None)
    assert not root.exists()


def cli(tmp_path, *args):
    root = tmp_path / "data"
    proc = subprocess.run([sys.executable, "-m", "pipeline", f"store.root={root}", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    return proc, root


@pytest.mark.parametrize("args,needle", [
    (["fed=0.16"], "fed"),                      # unknown key: refused by the typed schema
    (["feed=abc"], "feed"),                     # not a number
    (["feed=-1"], "feed=-1.0: must be > 0"),    # range: our validation
    (["stage=bogus"], "stage"),
    (["joint=tabulated"], "joint.table"),       # the CSV is mandatory for this law
])
def test_command_line_refuses_bad_input(tmp_path, args, needle):
    proc, root = cli(tmp_path, *args)
    assert proc.returncode != 0
    assert needle in proc.stderr + proc.stdout
    assert "Traceback" not in proc.stderr
    assert not root.exists()


def test_every_config_group_composes():
    import yaml

    for group in (CONF).iterdir():
        if group.is_dir():
            for option in group.glob("*.yaml"):
                if option.stem == "tabulated":
                    continue  # needs a CSV path: covered above
                cfg = make_cfg(f"{group.name}={option.stem}")
                # the group's own values reach the composed configuration
                for key, value in yaml.safe_load(option.read_text()).items():
                    if key == "defaults":  # the group's schema, not a value
                        continue
                    got = cfg[group.name][key]
                    if isinstance(value, str) and isinstance(got, float):
                        value = float(value)  # YAML 1.1 reads 7.55e9 as a string, OmegaConf as a float
                    assert getattr(got, "value", got) == value or (value is None and got is None), (group.name, key)


@pytest.mark.parametrize("override,key", [
    ("timedomain.dt=1e-12", "timedomain.dt"),               # TiB of signal, years of integration
    ("lobes.df=1e-5", "lobes.df"),                          # 221 GiB of receptance
    ("figures.wide_speed.step=1e-4", "figures.wide_speed"),
    ("impact.length=1e5", "impact.length"),
    ("lobes.f_max=1e9", "lobes.f_max"),
    ("figures.fig5_load=1e7", "figures.fig5_load"),         # 2e7 linearizations
    ("timedomain.groove_depth=1e6", "timedomain.groove_depth"),
    ("structure.mass=1e300", "structure.mass"),             # 0 Hz modes, NaN damping
    ("joint.preload=1e12", "joint.preload"),                # balls metres deep
    ("joint.k=1e300", r"k = 1e\+300"),
    ("figures.feeds=[nan]", r"figures.feeds\[0\]"),
    ("impact.peak_forces=[nan]", r"impact.peak_forces\[0\]"),
    ("figures.fig10_chip_widths=[nan]", r"figures.fig10_chip_widths\[0\]"),
    ("+foo=1", "foo"),
])
def test_costly_implausible_or_unknown_input_is_refused_before_any_work(tmp_path, override, key):
    root = tmp_path / "data"
    cfg = make_cfg(f"store.root={root}", override)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") if "\\" not in key else key):
        run(cfg, echo=lambda *_: None)
    assert not root.exists()


def test_a_long_run_says_what_it_expects_and_the_limit_can_be_raised(tmp_path):
    from pipeline import cost
    from pipeline.model import build

    cfg = make_cfg(f"store.root={tmp_path}", "timedomain.dt=2e-7", "stage=timedomain")
    said = []
    cost.check(cfg, ["timedomain"], build(cfg), echo=said.append)
    assert said and "this run will take about" in said[0] and "timedomain" in said[0]
    huge = make_cfg(f"store.root={tmp_path}", "timedomain.dt=1e-9", "stage=timedomain")
    with pytest.raises(ConfigError, match=r"limits\.(hours|memory_gib)"):
        cost.check(huge, ["timedomain"], build(huge), echo=said.append)
    raised = make_cfg(f"store.root={tmp_path}", "timedomain.dt=1e-9", "stage=timedomain", "limits.hours=1e4",
                      "limits.memory_gib=1000")
    cost.check(raised, ["timedomain"], build(raised), echo=said.append)  # accepted with the limit raised


def test_the_sweep_cost_uses_the_block_the_grid_allows_and_names_the_chunk_when_it_drives_it(tmp_path):
    """A chunk beyond the grid's sizes makes one block of the grid (chunk=100000 on 10 x 11 cuts ran as
    chunk=1000 does, but was refused at 4.47 GiB naming the grid keys, not timedomain.chunk)."""
    from pipeline import cost
    from pipeline.model import build

    grid = [f"store.root={tmp_path}", "stage=timedomain", "timedomain.spindle_speed.step=300",
            "timedomain.chip_width.step=0.5", "timedomain.dt=2e-4"]
    by_chunk = {}
    for chunk in (1000, 100000, 11, 20):
        cfg = make_cfg(*grid, f"timedomain.chunk={chunk}")
        for c in cost.estimate(cfg, ["timedomain", "robust"], build(cfg)):
            by_chunk.setdefault(chunk, {})[c.stage] = c
        cost.check(cfg, ["timedomain", "robust"], build(cfg), echo=lambda *_: None)  # not refused
    for stage in ("timedomain", "robust"):
        assert by_chunk[100000][stage].bytes == by_chunk[1000][stage].bytes == by_chunk[20][stage].bytes
        assert by_chunk[100000][stage].bytes == by_chunk[11][stage].bytes  # 11: the grid's longer edge
        assert "timedomain.chunk" not in by_chunk[100000][stage].keys
        assert "timedomain.chunk" in by_chunk[11][stage].keys
    small = make_cfg(*grid, "timedomain.chunk=4")
    assert "timedomain.chunk" in cost.estimate(small, ["timedomain"], build(small))[0].keys
    # a chunk that drives the memory past the limit is refused naming it
    big = make_cfg(f"store.root={tmp_path}", "stage=timedomain", "timedomain.chunk=50",
                   "timedomain.dt=2e-4", "limits.memory_gib=0.001")
    with pytest.raises(ConfigError, match=r"timedomain\.chunk.*GiB"):
        cost.check(big, ["timedomain"], build(big), echo=lambda *_: None)


@pytest.mark.parametrize("args,needle", [
    (["joint.table=x.csv"], "a key of joint=tabulated; this run uses joint=hertz"),
    (["joint=linear", "joint.preload=100"], "a key of joint=hertz; this run uses joint=linear"),
    (["+fed=0.16"], "fed: not a configuration key"),
    (["fed=0.16"], "did you mean feed?"),
])
def test_keys_of_another_law_or_outside_the_schema_are_refused_on_the_command_line(tmp_path, args, needle):
    proc, root = cli(tmp_path, *args)
    assert proc.returncode == 2
    assert needle in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not root.exists()


@pytest.mark.parametrize("args,needle", [
    (["feed=abc"], "feed=abc: expected a float (Value 'abc' of type 'str' could not be converted to Float"),
    (["feed=[0.04,0.08]"], "feed=[0.04,0.08]: expected a float (Value '[0.04, 0.08]' of type 'list' could not"),
    (["timedomain.chunk=1.5"], "timedomain.chunk=1.5: expected an integer (Value '1.5' of type 'float'"),
    (["figures.feeds=abc"], "figures.feeds=abc: expected a list of floats (Invalid value assigned"),
    (["alone=maybe"], "alone=maybe: expected true or false"),
    (["joint.preload=x"], "joint.preload=x: expected a float"),  # the law's own schema
    (["robust.revolutions=abc"], "robust.revolutions=abc: expected a float or null"),
    (["-m", "feed=0.04,abc"], "feed=abc (a value of the multirun feed=0.04,abc): expected a float"),
    (["-m", "cutting.ks=2000,3000", "structure.mass=choice(85,x)"], "structure.mass=x (a value of the multirun"),
])
def test_a_value_of_the_wrong_type_is_refused_with_exit_2_naming_key_value_and_type(tmp_path, args, needle):
    """README: a value of the wrong type exits 2, in one line (Hydra's own refusal
    exits 1); in a multirun before any job runs (the 0.04 job is not run)."""
    proc, root = cli(tmp_path, "stage=linearize", *args)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1, proc.stderr
    assert needle in proc.stderr
    assert not root.exists()


def test_values_of_the_right_type_pass_the_type_check():
    from pipeline.config import wrong_override_types

    for args in (["feed=1"], ["feed=0.04,0.08"], ["feed=range(0.02,0.1,0.02)"], ["feed=${oc.env:NOPE,0.04}"],
                 ["figures.feeds=[0.02,1]"], ["figures.feeds=[]"], ["robust.revolutions=null"],
                 ["grid.spindle_speed={start:1,stop:2,step:1}"], ["structure.mass='85'"], ["joint=linear"],
                 ["joint=tabulated", "joint.table=x.csv", "joint.mirror=true"], ["cutting=grooving"],
                 ["study=preload", "study.parameters.foo=[1,2]"], ["~figures.feeds"], ["feed=interval(0.01,0.1)"],
                 ["hydra.job.chdir=true"], ["fed=0.1"], ["feed=[0.04"]):
        assert wrong_override_types(args) == [], args


BROKEN_STUDIES = {  # conf/study/<name>.yaml a user wrote, and the line of the refusal
    "twice": ("name: twice\nkind: grid\nparameters:\n  joint:\n    preload:\n      values: [100.0, 140.0]\n"
              "    preload:\n      values: [200.0]\n",
              "study=twice: conf/study/twice.yaml, line 7: found duplicate key preload (the mapping starting at "
              "line 5); it is not read"),
    "tabbed": ("name: tabbed\nkind: grid\nparameters:\n\tjoint: 1\n",
               "study=tabbed: conf/study/tabbed.yaml, line 4: found character '\\t' that cannot start any token; it is not read"),
}


@pytest.mark.parametrize("args,name", [(["study=twice"], "twice"), (["study=tabbed"], "tabbed"),
                                       (["-m", "study=preload,twice"], "twice")])
def test_a_group_file_that_is_not_valid_yaml_is_refused_naming_file_and_line(tmp_path, args, name):
    """A study file with a key given twice (or a tab) was Hydra's traceback of
    the YAML loader, exit 1; now one line naming file and line, exit 2, before
    any job (a multirun's preload job is not run either)."""
    import shutil

    conf = tmp_path / "conf"
    shutil.copytree(CONF, conf)
    for stem, (text, _) in BROKEN_STUDIES.items():
        (conf / "study" / f"{stem}.yaml").write_text(text)
    root = tmp_path / "data"
    code = (f"import sys; from pathlib import Path; import pipeline.config as c; c.CONF_DIR = Path({str(conf)!r}); "
            f"sys.argv = ['pipeline', 'store.root={root}', 'stage=study', *{args!r}]; "
            "from pipeline.__main__ import main; main()")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == f"error: {BROKEN_STUDIES[name][1]}\n", proc.stderr
    assert not root.exists()


def test_the_group_files_of_the_repository_pass_the_yaml_check():
    from pipeline.config import CONF_DIR, unreadable_group_files

    choices = [f"{d.name}={f.stem}" for d in sorted(CONF_DIR.iterdir()) if d.is_dir() for f in sorted(d.glob("*.yaml"))]
    assert len(choices) > 15 and unreadable_group_files(choices) == []
    assert unreadable_group_files(["study=nope", "joint.preload=3", "study=[x"]) == []  # left to Hydra


@pytest.mark.parametrize("args,needle", [
    (["joint=hertzz"], "joint=hertzz: not an option of joint; allowed are hertz, linear, tabulated (conf/joint/); "
                       "did you mean joint=hertz?"),
    (["stage=study", "study=prelod"], "study=prelod: not an option of study; allowed are design, none, preload, "
                                      "sobol, uncertainty (conf/study/); did you mean study=preload?"),
    (["-m", "joint=hertz,lineer"], "joint=lineer (a value of the multirun joint=hertz,lineer): not an option of "
                                   "joint"),
])
def test_a_group_option_that_is_not_there_is_refused_with_exit_2_naming_the_options(tmp_path, args, needle):
    """A typo in a group choice was Hydra's refusal: exit 1, its search path
    listed, and the law schemas (schema_hertz) offered as options; now one
    line naming the options, exit 2, before any job (the hertz job is not run)."""
    proc, root = cli(tmp_path, "stage=linearize", *args)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == f"error: {needle}\n" or (proc.stderr.startswith(f"error: {needle}")
                                                   and proc.stderr.count("\n") == 1), proc.stderr
    assert "schema_" not in proc.stderr
    assert not root.exists()


def test_the_group_options_are_the_files_and_the_laws_without_their_schemas():
    from pipeline.config import group_options, register, unknown_group_options

    register()
    options = group_options("joint")  # a law a test registered in this process (test_house's cubic) may be there too
    assert {"hertz", "linear", "tabulated"} <= set(options) and not any(o.startswith("schema_") for o in options)
    assert options == sorted(options)
    assert unknown_group_options(["joint=linear", "study=preload", "cutting=grooving", "joint=[x",
                                  "joint.preload=3", "~study"]) == []


def test_a_solver_failure_names_the_model_not_a_traceback(tmp_path):
    """A table whose force saturates has no equilibrium above its top force: a clear error."""
    table = tmp_path / "flat.csv"
    table.write_text("deflection_um,force_N\n-20,-300\n-10,-290\n0,0\n10,290\n20,300\n")
    proc, root = cli(tmp_path, "stage=slop", "joint=tabulated", f"joint.table={table}")
    assert proc.returncode == 2, proc.stderr
    assert "static" in proc.stderr and "joint.table" in proc.stderr
    assert "Traceback" not in proc.stderr


# ---------------------------------------------------------------------------
# plausible ranges: list elements like the scalar of their kind, the robust stage, the kick
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("overrides,message", [
    # hammer pulses: a blow of 0.1 N .. 1e5 N; 1e300 N used to store NaN compliance with exit 0
    (["stage=impact", "impact.peak_forces=[1e300,1e12,1,1]"], r"impact\.peak_forces\[0\]=1e\+300: .*0\.1 to 100000 N"),
    (["impact.peak_forces=[50,500,1000,2e5]"], r"impact\.peak_forces\[3\]=200000\.0: .*100000 N"),
    (["impact.peak_forces=[1e-300,500,1000,2000]"], r"impact\.peak_forces\[0\]"),   # 0.1 Hz "resonance"
    (["impact.durations=[2,2,2,10]"], r"impact\.durations\[3\]=10\.0: .*3\.25 ms.*impact\.f_max=400"),
    (["impact.durations=[1e-300,2,2,2]"], r"impact\.durations\[0\]"),  # was named impact.dt only
    # figures.feeds: each element like `feed`
    (["figures.feeds=[0.04,10]"], r"figures\.feeds\[1\]=10\.0: .*0\.001 to 2 mm/rev"),
    (["feed=3"], r"feed=3\.0: .*0\.001 to 2 mm/rev"),
    (["feed=1e-300"], r"feed=1e-300: .*0\.001 to 2 mm/rev"),
    # Fig. 10's chip widths lie on the SLOP grid (1e9 mm allocated 261 GiB after files were written)
    (["figures.fig10_chip_widths=[1e9]"], r"figures\.fig10_chip_widths\[0\]=1000000000\.0: .*0\.5 to 5 mm.*grid\.chip_width"),
    (["figures.fig10_chip_widths=[2,0.1]"], r"figures\.fig10_chip_widths\[1\]=0\.1: .*0\.5 to 5 mm"),
    (["grid.chip_width.stop=3"], r"figures\.fig10_chip_widths\[1\]=3\.5: .*0\.5 to 3 mm"),  # the range follows the grid
    # robust stage
    (["stage=robust", "robust.revolutions=1e9"], r"robust\.revolutions=1000000000\.0: .*11 to 10000"),
    (["stage=robust", "robust.precision=1e-300"], r"robust\.precision=1e-300: .*0\.0001 to 0\.5"),
    (["stage=robust", "robust.precision=0.9"], r"robust\.precision=0\.9: .*0\.0001 to 0\.5"),
    (["stage=robust", "robust.max_perturbation=1e300"], r"robust\.max_perturbation=1e\+300: .*0\.01 to 10 feeds"),
    (["stage=robust", "feed=0.5"], r"robust\.revolutions=null: .*11 revolutions"),  # 4.8 revolutions per start
    # the static start's kick: a small disturbance, at most a tenth of the feed
    (["timedomain.start=static", "timedomain.kick=1e300"], r"timedomain\.kick=1e\+300: .*to 4 um.*robust\.max_perturbation"),
    (["timedomain.start=static", "timedomain.kick=1e6"], r"timedomain\.kick=1000000\.0: .*to 4 um"),   # 1 m
    (["timedomain.start=static", "feed=0.02", "timedomain.kick=3"], r"timedomain\.kick=3\.0: .*to 2 um"),
    (["timedomain.start=static", "timedomain.kick=0"], r"timedomain\.kick=0\.0: must be > 0"),  # every cut at rest
])
def test_implausible_values_and_list_elements_are_refused_before_any_work(cfg_factory, tmp_path, overrides, message):
    cfg = cfg_factory(*overrides)
    with pytest.raises(ConfigError, match=message):
        run(cfg, echo=lambda *_: None)
    assert not (tmp_path / "data").exists()


def test_the_bounds_admit_the_shipped_defaults_and_their_edges(cfg_factory):
    from pipeline.config import check_values

    for overrides in ([], ["figures.fig10_chip_widths=[0.5,5]", "impact.peak_forces=[0.1,1e5]",
                           "impact.durations=[0.01,3.25]", "impact.dt=5e-7", "figures.feeds=[0.001,2]"],
                      ["feed=0.001", "timedomain.kick=0.1"], ["timedomain.kick=4", "robust.precision=1e-4",
                                                              "robust.max_perturbation=10", "robust.revolutions=10000"]):
        check_values(cfg_factory(*overrides), ["linearize", "robust", "impact", "figures"])


@pytest.mark.parametrize("feed,ratio,finer_ratio", [
    # 60 revolutions a start, no rerun (30 < 60), 2 seed frequencies (the slide's 2 DOFs), 8 levels:
    # 60 + (1 + 2 (2 + 8) + 1) 60 = 23 x 60; 17 levels: 60 + 40 x 60 = 41 x 60
    (0.04, 23, 41),
    (0.16, 67, 121),  # 15 revolutions, rerun with 30: 15 + 22 (15 + 30) = 67 x 15; 17 levels: 15 + 40 x 45 = 121 x 15
])
def test_the_robust_stage_is_in_the_cost_estimate(cfg_factory, feed, ratio, finer_ratio):
    """Its bound: per cut the step start, the local start and, per seed frequency (one per DOF), the
    seeded start, the bisection's bottom and its levels (and for the second the start at the first's a*),
    each of its revolutions (plus the rerun when refine_revolutions is longer), on the time-domain grid:
    a multiple of the sweep's steps."""
    from pipeline import cost
    from pipeline.model import build

    cfg = cfg_factory(f"feed={feed}", "stage=robust")
    costs = {c.stage: c for c in cost.estimate(cfg, ["timedomain", "robust"], build(cfg))}
    assert costs["robust"].bound and not costs["timedomain"].bound
    assert costs["robust"].seconds / costs["timedomain"].seconds == pytest.approx(ratio)
    finer = cfg_factory(f"feed={feed}", "stage=robust", "robust.precision=1e-4")  # 17 levels instead of 8
    assert cost.estimate(finer, ["robust"], build(finer))[0].seconds == pytest.approx(
        costs["timedomain"].seconds * finer_ratio)


def test_a_robust_run_beyond_the_limits_is_refused_naming_its_keys_and_the_limit(cfg_factory, tmp_path):
    from pipeline import cost
    from pipeline.model import build

    huge = cfg_factory("stage=robust", "robust.revolutions=10000", "robust.precision=1e-4", small=False)
    with pytest.raises(ConfigError, match=r"robust\.revolutions.*robust\.precision.*stage robust would take up to "
                                          r"9\.7 h.*limits\.hours=4 h"):
        run(huge, echo=lambda *_: None)
    assert not (tmp_path / "data").exists()
    said = []
    raised = cfg_factory("stage=robust", "robust.revolutions=10000", "robust.precision=1e-4", "limits.hours=12",
                         small=False)
    cost.check(raised, ["linearize", "robust"], build(raised), echo=said.append)  # accepted with the limit raised
    assert said and "this run will take up to" in said[0] and "robust" in said[0]


def test_a_pulse_with_a_non_finite_response_is_refused_not_stored(cfg_factory):
    """The second line behind the range of impact.peak_forces: the stage refuses NaNs, naming the pulse."""
    from pipeline.physics import SolverError

    from .conftest import run_stages, store_path

    cfg = cfg_factory("impact.peak_forces=[1e300]", "impact.durations=[2]")  # run_stages skips check_values
    with pytest.raises(SolverError, match=r"impact\.peak_forces\[0\].*1e\+300 N, 2 ms pulse.*not finite"):
        run_stages(cfg, "impact")
    assert not store_path(cfg, "impact").exists()


@pytest.mark.parametrize("args,needle", [
    (["stage=impact", "impact.peak_forces=[1e300,1e12,1,1]"], "impact.peak_forces[0]=1e+300"),
    (["figures.fig10_chip_widths=[1e9]"], "grid.chip_width"),
    (["stage=robust", "robust.revolutions=1e9"], "robust.revolutions=1000000000.0"),
    (["stage=robust", "robust.precision=1e-300"], "robust.precision=1e-300"),
    (["timedomain.start=static", "timedomain.kick=1e300"], "timedomain.kick=1e+300"),
])
def test_the_audits_commands_are_refused_with_exit_2(tmp_path, args, needle):
    proc, root = cli(tmp_path, *args)
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not root.exists()


@pytest.mark.parametrize("overrides,stage", [
    (["grid.chip_width.stop=3"], "figures"),            # Fig. 10's widths must lie on the map
    (["feed=0.004", "timedomain.kick=0.5"], "timedomain"),  # the kick at most a tenth of the feed
    (["impact.f_max=1000"], "impact"),                 # the pulses must excite up to f_max
])
def test_a_bound_tying_keys_together_applies_where_its_stage_runs(overrides, stage):
    """`stage=slop` does not use Fig. 10's widths, the kick or the pulses: values that only
    clash with another key there are accepted; the stage that uses them refuses them."""
    from pipeline.config import check_values
    from stages import plan

    check_values(make_cfg(*overrides), plan("slop"))
    with pytest.raises(ConfigError):
        check_values(make_cfg(*overrides, f"stage={stage}"), plan(stage))


def test_a_run_composes_its_configuration_once_and_keeps_hydras_run_mode(tmp_path):
    """Hydra's own extra composition, only to read ``hydra.mode``, is skipped
    (``pipeline.__main__._mode_from_the_command_line``): conf/ leaves the mode
    null, so a plain command line runs in RUN mode (an error exits 2, no
    multirun summary) and composes once; an argument naming a ``hydra`` key
    keeps Hydra's own two compositions."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        assert compose(config_name="config", return_hydra_config=True).hydra.mode is None
    code = ("import sys\n"
            "from hydra._internal.config_loader_impl import ConfigLoaderImpl\n"
            "real = ConfigLoaderImpl.load_configuration\n"
            "count = [0]\n"
            "def counted(*a, **k):\n"
            "    count[0] += 1\n"
            "    return real(*a, **k)\n"
            "ConfigLoaderImpl.load_configuration = counted\n"
            "import atexit; atexit.register(lambda: print('compositions', count[0], file=sys.stderr))\n"
            "import runpy\n"
            "sys.argv = ['pipeline'] + sys.argv[1:]\n"
            "runpy.run_module('pipeline', run_name='__main__', alter_sys=True)\n")
    for extra, n in (([], 1), (["hydra.job.chdir=false"], 2)):
        proc = subprocess.run([sys.executable, "-c", code, "feed=5", f"store.root={tmp_path / 'data'}", *extra],
                              cwd=REPO, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 2, proc.stderr
        assert "error: feed" in proc.stderr and "[  multirun]" not in proc.stdout, proc.stdout + proc.stderr
        assert f"compositions {n}" in proc.stderr, proc.stderr


LEAVE = """
import atexit, sys, threading, time
from pipeline.__main__ import _leave
class Teardown:
    def __del__(self):
        print('module teardown ran', flush=True)
kept = Teardown()  # deleted only by Python's teardown of this module
atexit.register(lambda: print('atexit ran'))
case = sys.argv[1]
def run():
    print('out', end='')  # unflushed: a pipe buffers it
    print('err', end='', file=sys.stderr)
    if case == 'thread':  # a thread still working when run() returns
        threading.Thread(target=lambda: (time.sleep(0.3), print('thread done'))).start()
    if case.isdigit():
        sys.exit(int(case))
    if case == 'message':
        sys.exit('a message')
    if case == 'raise':
        raise RuntimeError('boom')
_leave(run)
"""


@pytest.mark.parametrize("case,code,teardown", [
    ("none", 0, False), ("3", 3, False), ("message", 1, False), ("thread", 0, True), ("raise", 1, True)])
def test_a_command_line_run_ends_without_the_module_teardown_and_loses_nothing(case, code, teardown):
    """``python -m pipeline`` ends through ``pipeline.__main__._leave``: the
    exit status of ``run()`` (``sys.exit`` codes and messages as Python gives
    them), buffered output and the atexit handlers all kept, and Python's
    teardown of the modules skipped (an object freed only by it says so); with
    a non-daemon thread still running, or an exception, the usual exit (the
    thread finishes, the traceback is printed)."""
    proc = subprocess.run([sys.executable, "-c", LEAVE, case], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == code, proc.stderr
    assert proc.stdout.startswith("out") and proc.stderr.startswith("err"), (proc.stdout, proc.stderr)
    assert "atexit ran" in proc.stdout
    assert ("module teardown ran" in proc.stdout) == teardown, proc.stdout
    assert ("thread done" in proc.stdout) == (case == "thread")
    assert ("a message" in proc.stderr) == (case == "message")
    assert ("RuntimeError: boom" in proc.stderr) == (case == "raise")


def test_a_multirun_jobs_closing_line_separates_its_summary_from_its_timing():
    """It read 'median |frequency error| 4.0 Hz all in 13.92 s': two lines run together."""
    from pipeline.__main__ import closing_line

    lines = ["[      slop] feed 0.04 mm/rev: ...", "[   summary] SLOP vs time domain at feed 0.04 mm/rev: agree 97.8%, "
             "median |frequency error| 5.1 Hz", "[      done] all in 8.67 s (experiment 2162beb8993c, data)"]
    assert closing_line(lines) == ("SLOP vs time domain at feed 0.04 mm/rev: agree 97.8%, median |frequency error| "
                                   "5.1 Hz; all in 8.67 s (experiment 2162beb8993c, data)")
    assert closing_line(lines[2:]) == "all in 8.67 s (experiment 2162beb8993c, data)"


# --------------------------------------------------------------------------- units of the keys
def _numeric_leaves(dc, prefix="", group_units=None):
    """(dotted key, units its field or its group's field declares, or None) of every numeric
    leaf of a schema dataclass, walked here from the fields themselves (not by pipeline.config)."""
    import dataclasses
    import typing

    def numeric(h):
        args = [a for a in typing.get_args(h) if a is not type(None)]
        if typing.get_origin(h) in (typing.Union, list):
            return len(args) == 1 and numeric(args[0])
        return h in (int, float)

    hints = typing.get_type_hints(dc)
    for f in dataclasses.fields(dc):
        units = f.metadata.get("units", group_units)
        if dataclasses.is_dataclass(hints[f.name]):
            yield from _numeric_leaves(hints[f.name], f"{prefix}{f.name}.", units)
        elif numeric(hints[f.name]):
            yield f"{prefix}{f.name}", units


def test_every_numeric_key_of_the_schema_declares_its_units():
    """The units of a key live on its schema field, once: a numeric key without them was labelled "1"
    wherever it was shown (UNITS.get(key, "1"): a study over timedomain.spindle_speed.step, a stack over
    robust.max_perturbation or grid.spindle_speed.step); every one declares them, "1" when dimensionless,
    and the lookup everything uses gives exactly the field's."""
    from pipeline.config import Config, key_units, schema_units
    from pipeline.physics.joints import LAWS

    leaves = dict(_numeric_leaves(Config))
    assert {"feed", "grid.spindle_speed.step", "timedomain.chip_width.start", "robust.max_perturbation",
            "impact.peak_forces", "cluster.n_workers", "limits.hours", "study.cut_spindle_speed"} <= set(leaves)
    undeclared = sorted(k for k, u in leaves.items() if not u)
    assert not undeclared, f"numeric keys without units on their schema field (with_units): {undeclared}"
    assert {k: key_units(k) for k in leaves} == leaves
    assert {k: u for k, u in schema_units().items() if not k.startswith("joint.")} == leaves
    for law, cls in LAWS.items():  # each law's numeric keys too (the laws of pipeline.physics.joints, a test's)
        for name, _ in _numeric_leaves(cls.Config):
            assert key_units(f"joint.{name}", law), f"joint={law}: joint.{name} has no units"
    assert key_units("joint.preload", "hertz") == "N" and key_units("joint.stiffness", "linear") == "N/m"
    assert key_units("grid.spindle_speed.step") == "rpm" and key_units("timedomain.chip_width.stop") == "mm"
    assert key_units("timedomain.start") == "1" and key_units("joint.mirror", "tabulated") == "1"  # a name, a flag


def test_a_key_without_units_is_refused_not_labelled_dimensionless():
    """A numeric key whose units nobody declared is named, not given "1"."""
    from dataclasses import dataclass

    from pipeline import config
    from pipeline.physics.joints import LAWS, LinearJoint

    with pytest.raises(ConfigError, match=r"grid\.spindle_speed: a group, not a key"):
        config.key_units("grid.spindle_speed")
    with pytest.raises(ConfigError, match=r"cutting\.kss: not a configuration key"):
        config.key_units("cutting.kss")

    @dataclass(frozen=True)
    class Undeclared(LinearJoint):
        name = "undeclared_units_test"

        @dataclass
        class Config:
            law: str = "undeclared_units_test"
            stiffness: float = 1e7  # N/m, as a comment only

    try:
        with pytest.raises(ConfigError, match=r"joint\.stiffness: a numeric key of joint=undeclared_units_test "
                                              r"whose units are not declared"):
            config.key_units("joint.stiffness", "undeclared_units_test")
        with pytest.raises(ConfigError, match="joint=undeclared_units_test"):  # any law's: refused, not a guess
            config.key_units("joint.stiffness")
    finally:
        LAWS.pop("undeclared_units_test", None)


# --------------------------------------------------------------------------- domains of the keys
def _numeric_domains(dc, prefix="", group_domain=None):
    """(dotted key, the domain its field or its group's field declares, or None) of every numeric
    leaf of a schema dataclass, walked from the fields themselves (as _numeric_leaves)."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(dc)
    for f in dataclasses.fields(dc):
        dom = f.metadata.get("domain", group_domain)
        if dataclasses.is_dataclass(hints[f.name]):
            yield from _numeric_domains(hints[f.name], f"{prefix}{f.name}.", dom)
        elif f"{prefix}{f.name}" in dict(_numeric_leaves(dc, prefix)):
            yield f"{prefix}{f.name}", dom


def test_every_numeric_key_of_the_schema_declares_its_domain():
    """A key's bounds live on its schema field, once: pipeline/study.py kept its own table (DOMAIN) beside
    config.py's checks, and a key missing from it (the time-domain ranges, a law's keys defined elsewhere)
    got no check that a study's distribution stays inside. Every numeric key declares one, the laws' too,
    and the lookup everything uses gives exactly the field's."""
    from pipeline.config import Config, Domain, key_domain
    from pipeline.physics.joints import LAWS

    leaves = dict(_numeric_domains(Config))
    assert {"feed", "grid.spindle_speed.step", "timedomain.chip_width.start", "robust.max_perturbation",
            "impact.peak_forces", "cluster.n_workers", "study.confidence"} <= set(leaves)
    undeclared = sorted(k for k, d in leaves.items() if d is None)
    assert not undeclared, f"numeric keys without a domain on their schema field (with_units(domain=...)): {undeclared}"
    assert {k: key_domain(k) for k in leaves} == {k: Domain.of(d) for k, d in leaves.items()}
    for law, cls in LAWS.items():
        for name, dom in _numeric_domains(cls.Config):
            assert dom is not None, f"joint={law}: joint.{name} declares no domain (field metadata)"
            assert key_domain(f"joint.{name}", law) == Domain.of(dom)
    assert key_domain("timedomain.chip_width.step").text("mm") == "> 0 mm"
    assert key_domain("cutting.angle").text("deg") == "from 1 to 89 deg"
    assert key_domain("joint.preload", "hertz") == key_domain("structure.mass")  # "(0, inf)" as POSITIVE


def test_a_flag_or_name_of_a_joint_law_has_no_domain_and_is_not_called_numeric():
    """key_domain of a joint law's flag or name (joint.law, joint.mirror, joint.table: key_units' "1") said "a
    numeric key of joint=... whose domain is not declared", sending whoever asked to declare a domain on a bool
    or a path; it is refused as any group's flag is: not a numeric key."""
    from pipeline.config import key_domain

    for key, law in (("joint.law", None), ("joint.mirror", "tabulated"), ("joint.table", None)):
        with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: not a numeric key \('1'\); it has no domain$"):
            key_domain(key, law)
    with pytest.raises(ConfigError, match=r"^timedomain\.start: not a numeric key \('1'\); it has no domain$"):
        key_domain("timedomain.start")
    with pytest.raises(ConfigError, match=r"joint\.k: not a key of joint=linear"):
        key_domain("joint.k", "linear")


def test_check_values_refuses_a_value_just_outside_each_declared_domain(tmp_path):
    """The bounds check_values applies are the declared ones (not a second copy in its code): for every
    key, a value just outside its domain is refused naming the key."""
    import copy
    import math
    import re

    from omegaconf import ListConfig, OmegaConf

    from pipeline.config import check_values, schema_domains

    base = make_cfg(f"store.root={tmp_path}")
    for key, dom in schema_domains(law="").items():
        if key.startswith("study."):
            continue  # the study's check reads them when a study runs
        value = OmegaConf.select(base, key)
        if value is None:
            continue
        outside = dom.lo - (1 if dom.lo >= 1 else max(abs(dom.lo), 1e-3)) if not dom.lo_open else dom.lo
        if isinstance(value, int):
            outside = int(math.floor(outside)) if not dom.lo_open else int(dom.lo)
        cfg = copy.deepcopy(base)
        OmegaConf.update(cfg, key, [outside] * len(value) if isinstance(value, ListConfig) else outside)
        with pytest.raises(ConfigError, match=re.escape(key)):
            check_values(cfg, [])


def test_check_values_walks_the_schema_once_not_once_per_key(monkeypatch, tmp_path):
    """check_values reads each key's domain and units (key_domain, key_units); each lookup walked the whole
    schema with typing.get_type_hints (some 120 walks, a 40-fold slower check), and a grid study runs
    check_values for every value of its grid (up to 100 a key) before any work. The schema is fixed at
    import: it is walked once per kind of metadata (units, domain), whatever the number of keys and calls."""
    import typing

    from pipeline import config
    from pipeline.config import Config, check_values

    cache = getattr(config, "_config_meta", None)
    if cache is not None:
        cache.cache_clear()
    real, walks = typing.get_type_hints, []

    def counting(obj, *args, **kwargs):
        if obj is Config:
            walks.append(obj)
        return real(obj, *args, **kwargs)

    monkeypatch.setattr(typing, "get_type_hints", counting)
    cfg = make_cfg(f"store.root={tmp_path}")
    for _ in range(3):
        check_values(cfg, ["slop"])
    assert len(walks) <= 2, f"the schema was walked {len(walks)} times by 3 checks"
