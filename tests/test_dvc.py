"""`dvc repro` in a copy of the repository (small grid): reproduces everything, a second
repro does nothing, a DVC experiment with another feed reruns only what depends on it and
shows its metrics and plots."""
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def sh(cmd, cwd, env):
    proc = subprocess.run(cmd, cwd=cwd, env=env, shell=True, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout + proc.stderr


def ran(output):
    return set(re.findall(r"Running stage '([^']+)'", output))


@pytest.mark.slow
def test_dvc_repro(tmp_path):
    work = tmp_path / "repo"
    shutil.copytree(REPO, work, ignore=shutil.ignore_patterns(
        ".venv", "data", ".git", "outputs", "multirun", "__pycache__", "*.egg-info", ".pytest_cache", "dvc.lock"))
    grid = work / "conf" / "grid" / "paper.yaml"
    grid.write_text("spindle_speed: {start: 3000.0, stop: 6000.0, step: 60.0}\n"
                    "chip_width: {start: 0.5, stop: 5.0, step: 0.25}\n")
    figs = work / "conf" / "figures" / "paper.yaml"
    figs.write_text(figs.read_text().replace("step: 11.0}", "step: 110.0}"))
    assert "step: 110.0}" in figs.read_text()
    rob = work / "conf" / "robust" / "default.yaml"  # margins this coarse sweep grid can check (300 rpm, 0.5 mm)
    rob.write_text(rob.read_text().replace("width_margin: 0.10 ", "width_margin: 0.15 ")
                   .replace("speed_margin: 0.01 ", "speed_margin: 0.06 "))
    assert all(s in rob.read_text() for s in ("width_margin: 0.15 ", "speed_margin: 0.06 "))
    td = work / "conf" / "timedomain" / "paper.yaml"
    td.write_text(td.read_text().replace("step: 30.0}", "step: 300.0}").replace("step: 0.05}", "step: 0.5}")
                  .replace("dt: 5.0e-5", "dt: 2.0e-4").replace("chunk: 48", "chunk: 4"))
    assert all(s in td.read_text() for s in ("step: 300.0}", "step: 0.5}", "dt: 2.0e-4", "chunk: 4"))
    imp = work / "conf" / "impact" / "hammer.yaml"
    imp.write_text(imp.read_text().replace("length: 1.0", "length: 0.5"))
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    dvc = f"{Path(sys.executable).parent / 'dvc'}"
    sh("git init -q && git add -A && git -c user.email=t@t -c user.name=t commit -qm init", work, env)
    first = sh(f"{dvc} repro", work, env)
    # study: with study=none (the default) it does nothing, but it is a DVC stage like the others
    everything = {"linearize", "lobes", "slop", "figures", "timedomain", "compare", "impact", "robust", "study"}
    assert ran(first) == everything
    assert (work / "data" / "feed-0.04" / "slop.zarr").is_dir()
    assert any((work / "data" / "feed-0.04" / "figures").glob("*.png"))
    second = sh(f"{dvc} repro", work, env)
    assert ran(second) == set(), second
    # a DVC experiment with a smaller feed: linearize reruns (its param changed) but computes no load,
    # so the lobe surface is untouched and `lobes` does not rerun; the feed's own stores are new
    exp = sh(f"{dvc} exp run -S conf/config.yaml:feed=0.02", work, env)
    assert ran(exp) == everything - {"lobes"}, exp
    assert "0 loads computed" in exp
    for name in ("slop.zarr", "timedomain.zarr", "comparison.zarr", "report.html"):
        assert (work / "data" / "feed-0.02" / name).exists(), name
    # its metrics and plots
    import json

    metrics = json.loads(sh(f"{dvc} metrics show --json", work, env))
    found = json.dumps(metrics)
    assert '"agreement_fraction"' in found and '"feed": 0.02' in found
    shown = sh(f"{dvc} exp show --no-pager --csv", work, env)
    assert "agreement_fraction" in shown and "0.02" in shown
    plots = sh(f"{dvc} plots show --json", work, env)
    assert "boundaries.csv" in plots


def copy_repo(tmp_path):
    work = tmp_path / "repo"
    shutil.copytree(REPO, work, ignore=shutil.ignore_patterns(
        ".venv", "data", ".git", "outputs", "multirun", "__pycache__", "*.egg-info", ".pytest_cache", "dvc.lock"))
    return work


def hertz_csv(path, scale=1.0):
    import numpy as np

    from pipeline.physics.joints import HertzJoint

    d = np.arange(-40.0, 40.5, 1.0)
    f = scale * HertzJoint(k=7.55e9, preload=140.0).force(d * 1e-6)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("deflection_um,force_N\n" + "".join(f"{x:g},{float(y)!r}\n" for x, y in zip(d, f)))


def test_a_table_set_outside_conf_joint_is_a_dependency(tmp_path, monkeypatch):
    """conf/joint/tabulated.yaml naming tables/guideway.csv: the CSV is a dependency of every
    stage that uses the joint law (it was not: an edited table left `dvc repro` up to date)."""
    import yaml

    from pipeline import dvc

    work = copy_repo(tmp_path)
    tab = work / "conf" / "joint" / "tabulated.yaml"
    tab.write_text(tab.read_text().replace("table: ???", "table: tables/guideway.csv"))
    monkeypatch.setattr(dvc, "REPO", work)
    monkeypatch.setattr(dvc, "CONF", work / "conf")
    stages = yaml.safe_load(dvc.render())["stages"]
    for name, entry in stages.items():
        assert ("tables/guideway.csv" in entry["deps"]) == ("conf/joint" in entry["deps"]), name
    assert "tables/guideway.csv" in stages["linearize"]["deps"]
    tab.write_text(tab.read_text().replace("table: tables/guideway.csv", "table: conf/joint/guideway.csv"))
    assert "conf/joint/guideway.csv" not in dvc.render()  # under conf/joint: a dependency already


def test_a_stage_run_by_dvc_refuses_an_untracked_table(tmp_path, monkeypatch):
    from pipeline.config import ConfigError
    from pipeline.dvc import untracked_table
    from tests.conftest import make_cfg

    root = tmp_path / "repo"
    (root / "conf" / "joint").mkdir(parents=True)
    (root / "dvc.yaml").write_text("stages:\n  linearize:\n    deps: [stages/linearize.py, conf/joint, tables/a.csv]\n"
                                   "  lobes:\n    deps: [stages/lobes.py]\n")
    for rel in ("tables/a.csv", "tables/b.csv", "conf/joint/c.csv"):
        hertz_csv(root / rel)
    monkeypatch.chdir(root)
    monkeypatch.setenv("DVC_ROOT", str(root))

    def why(stage, table):
        monkeypatch.setenv("DVC_STAGE", stage)
        return untracked_table(make_cfg("joint=tabulated", f"joint.table={table}"))

    assert why("linearize", "tables/a.csv") is None  # listed
    assert why("linearize", "conf/joint/c.csv") is None  # under conf/joint
    assert why("lobes", "tables/b.csv") is None  # lobes reads the law through linearize's record
    message = why("linearize", "tables/b.csv")
    assert "joint.table=tables/b.csv" in message and "stage 'linearize'" in message
    assert "python -m pipeline dvc > dvc.yaml" in message
    monkeypatch.delenv("DVC_STAGE")
    assert untracked_table(make_cfg("joint=tabulated", "joint.table=tables/b.csv")) is None  # not under DVC
    # through the value checks: exit 2 before any work
    from pipeline.config import check_values

    monkeypatch.setenv("DVC_STAGE", "linearize")
    with pytest.raises(ConfigError, match="joint.table=tables/b.csv: under dvc repro"):
        check_values(make_cfg("joint=tabulated", "joint.table=tables/b.csv"), ["linearize"])


@pytest.mark.slow
def test_dvc_repro_reruns_after_the_table_changed(tmp_path):
    """A tabulated law whose CSV lives in tables/ (set in conf/joint/tabulated.yaml, dvc.yaml
    regenerated): editing the CSV reruns the linearization, which reads it, and its result
    changes; a second repro does nothing (the stages after it follow its record)."""
    work = copy_repo(tmp_path)
    (work / "conf" / "grid" / "paper.yaml").write_text(
        "spindle_speed: {start: 3000.0, stop: 6000.0, step: 60.0}\nchip_width: {start: 0.5, stop: 5.0, step: 0.25}\n")
    config = work / "conf" / "config.yaml"
    config.write_text(config.read_text().replace("  - joint: hertz ", "  - joint: tabulated "))
    tab = work / "conf" / "joint" / "tabulated.yaml"
    tab.write_text(tab.read_text().replace("table: ???", "table: tables/guideway.csv"))
    assert "joint: tabulated" in config.read_text() and "tables/guideway.csv" in tab.read_text()
    hertz_csv(work / "tables" / "guideway.csv")
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    env.pop("PYTHONPATH", None)  # the copy's code runs (python -m from its root)
    dvc = f"{Path(sys.executable).parent / 'dvc'}"
    sh(f"{sys.executable} -m pipeline dvc > dvc.yaml", work, env)
    sh("git init -q && git add -A && git -c user.email=t@t -c user.name=t commit -qm init", work, env)
    # the linearization is the stage that reads the table (the others depend on it through its record)
    first = sh(f"{dvc} repro linearize", work, env)
    assert ran(first) == {"linearize"}, first
    before = (work / "data" / "dvc" / "linearize.json").read_text()
    assert ran(sh(f"{dvc} repro linearize", work, env)) == set()
    hertz_csv(work / "tables" / "guideway.csv", scale=1.5)  # a stiffer guideway
    again = sh(f"{dvc} repro linearize", work, env)
    assert ran(again) == {"linearize"} and "701 loads computed" in again, again
    assert (work / "data" / "dvc" / "linearize.json").read_text() != before
    assert ran(sh(f"{dvc} repro linearize", work, env)) == set()
