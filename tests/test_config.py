"""Every bad value stops the run before any computation, names the key, writes nothing."""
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
    ("grid.chip_width.step=-0.05", "grid.chip_width.step"),
    ("cutting.ks=0", "cutting.ks"),
    ("cutting.angle=95", "cutting.angle"),
    ("lobes.load_step=0", "lobes.load_step"),
    ("figures.feeds=[0.04,-1]", "figures.feeds"),
    ("impact.peak_forces=[50,500]", "impact.peak_forces"),   # two forces, four durations
    ("impact.durations=[2,0,2,2]", "impact.durations"),
    ("impact.length=0.001", "impact.length"),
    ("impact.dt=0.01", "impact.dt"),                   # the 2 ms pulse would not be sampled
    ("figures.fig5_load=-5", "figures.fig5_load"),
    ("figures.dpi=0", "figures.dpi"),
    ("lobes.df=1000", "lobes.df"),                      # one-point frequency grid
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

    cfg = make_cfg(f"store.root={tmp_path}", "timedomain.dt=1e-7", "stage=timedomain")
    said = []
    cost.check(cfg, ["timedomain"], build(cfg), echo=said.append)
    assert said and "this run will take about" in said[0] and "timedomain" in said[0]
    huge = make_cfg(f"store.root={tmp_path}", "timedomain.dt=1e-9", "stage=timedomain")
    with pytest.raises(ConfigError, match=r"limits\.(hours|memory_gib)"):
        cost.check(huge, ["timedomain"], build(huge), echo=said.append)
    raised = make_cfg(f"store.root={tmp_path}", "timedomain.dt=1e-9", "stage=timedomain", "limits.hours=1e4",
                      "limits.memory_gib=1000")
    cost.check(raised, ["timedomain"], build(raised), echo=said.append)  # accepted with the limit raised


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


def test_a_solver_failure_names_the_model_not_a_traceback(tmp_path):
    """A table whose force saturates has no equilibrium above its top force: a clear error."""
    table = tmp_path / "flat.csv"
    table.write_text("deflection_um,force_N\n-20,-300\n-10,-290\n0,0\n10,290\n20,300\n")
    proc, root = cli(tmp_path, "stage=slop", "joint=tabulated", f"joint.table={table}")
    assert proc.returncode == 2, proc.stderr
    assert "static" in proc.stderr and "joint.table" in proc.stderr
    assert "Traceback" not in proc.stderr
