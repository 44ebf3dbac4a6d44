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
                  .replace("dt: 5.0e-5", "dt: 2.0e-4").replace("chunk: 32", "chunk: 4"))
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
