"""The house: stages declared once and everything derived from the
declarations, no stage importing another, a new joint law or structure
plugging in without touching other files, and results bit-identical to the
code before the restructuring."""
from __future__ import annotations

import ast
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from pipeline.config import with_units
from pipeline.physics.joints import JointLaw, LinearJoint
from pipeline.physics.kernel_laws import PPOLY
from pipeline.physics.structure import Slide, integrable, receptance
from stages import MODULES, plan, registry

from .conftest import REPO, SMALL, SWEEP_GRID, context, make_cfg, open_store, run_stages

sys.path.insert(0, str(REPO / "benchmarks"))


# --------------------------------------------------------------------------- declarations
def test_every_stage_module_is_declared_and_the_order_respects_the_needs():
    on_disk = sorted(p.stem for p in (REPO / "stages").glob("*.py") if p.stem != "__init__")
    assert sorted(MODULES) == on_disk
    stages = registry()
    order = list(MODULES)  # stage=all runs them in this order, the ones run by name too
    assert plan("all") == [m for m in MODULES if stages[m].in_all]
    for name, st in stages.items():
        for dep in st.needs:
            assert order.index(dep) < order.index(name), (dep, name)
    assert plan("compare") == ["linearize", "lobes", "slop", "timedomain", "compare"]
    assert plan("compare", alone=True) == ["compare"]


def test_stage_choices_come_from_the_declarations(tmp_path):
    from pipeline.config import ConfigError
    from pipeline.run import run

    with pytest.raises(ConfigError) as err:
        run(make_cfg(f"store.root={tmp_path}", "stage=bogus"), echo=lambda *_: None)
    for name in registry():
        assert name in str(err.value)


def test_dvc_yaml_is_derived_from_the_declarations():
    from pipeline.dvc import render

    assert (REPO / "dvc.yaml").read_text() == render(), "run `python -m pipeline dvc > dvc.yaml`"
    import yaml

    dvc = yaml.safe_load(render())
    assert list(dvc["stages"]) == list(registry())
    for name, st in registry().items():
        entry = dvc["stages"][name]
        assert entry["cmd"] == f"python -m pipeline stage={name} alone=true"
        assert f"stages/{name}.py" in entry["deps"]
        for dep in st.needs:
            assert f"${{root}}/dvc/{dep}.json" in entry["deps"]


def test_every_figure_belongs_to_a_declared_stage():
    from pipeline.plotting import registry as figures

    figs = figures()
    assert len(figs) >= 10
    for spec in figs.values():
        assert spec.stage in registry(), spec
        assert spec.caption.startswith("Fig.")


def test_no_stage_imports_another_stage():
    for path in (REPO / "stages").glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                mod = node.module or ""
                if node.level == 1:
                    assert mod == "" and {a.name for a in node.names} <= {"Stage", "StageResult"}, (path, mod)
                assert not mod.startswith("stages."), (path, mod)
            if isinstance(node, ast.Import):
                assert not any(a.name.startswith("stages") for a in node.names), path



# --------------------------------------------------------------------------- packaging
def _pyproject() -> dict:
    import tomllib

    return tomllib.loads((REPO / "pyproject.toml").read_text())


def _code_files():
    for top in ("pipeline", "stages"):
        for path in sorted((REPO / top).rglob("*.py")):
            if "__pycache__" not in path.parts:
                yield path


def test_every_package_and_template_is_in_the_wheel():
    """A non-editable install (``pip install .``, a wheel) gets every package
    under pipeline/ and stages/ (every folder with .py files) and the Jinja2
    templates of the reports: pyproject's package list once omitted
    pipeline.plotting and the templates."""
    from fnmatch import fnmatch

    from setuptools import find_packages

    tool = _pyproject()["tool"]["setuptools"]
    on_disk = {path.parent.relative_to(REPO).as_posix().replace("/", ".") for path in _code_files()}
    assert {"pipeline", "pipeline.physics", "pipeline.plotting", "stages"} <= on_disk
    for pkg in on_disk:  # a folder without __init__.py would be left out by find (and is no regular package)
        assert (REPO / pkg.replace(".", "/") / "__init__.py").is_file(), pkg
    if "packages" in tool and isinstance(tool["packages"], list):
        declared = set(tool["packages"])
    else:
        find = tool["packages"]["find"]
        declared = set()
        for where in find.get("where", ["."]):
            declared |= set(find_packages(str(REPO / where), include=find.get("include", ("*",)),
                                          exclude=find.get("exclude", ())))
    assert on_disk <= declared, f"packages not in pyproject.toml: {sorted(on_disk - declared)}"
    assert not {p for p in declared if p.split(".")[0] not in ("pipeline", "stages")}, declared  # no tests/, ...
    # the templates, where pipeline/report.py loads them from, are package data of pipeline
    import pipeline.report

    folder = Path(pipeline.report.__file__).parent / "templates"
    templates = sorted(p.relative_to(folder.parent).as_posix() for p in folder.iterdir() if p.is_file())
    assert {"templates/report.html.j2", "templates/index.html.j2"} <= set(templates)
    assert tool.get("include-package-data", True) or tool.get("package-data")
    data = tool.get("package-data", {})
    for rel in templates:
        assert any(fnmatch(rel, pattern) for pattern in data.get("pipeline", []) + data.get("*", [])), \
            f"pipeline/{rel} is not declared as package data"
    assert pipeline.report._env().get_template("report.html.j2").filename.startswith(str(folder))


def test_every_imported_distribution_is_a_declared_dependency():
    """What pipeline/ and stages/ import (at the top or inside a function) is
    declared in pyproject's dependencies, so a non-editable install into a
    fresh environment has it (filelock, jinja2, pandas, google-crc32c, ...)."""
    import re
    from importlib.metadata import packages_distributions

    def norm(name):
        return re.sub(r"[-_.]+", "-", name).lower()

    declared = {norm(re.match(r"[A-Za-z0-9_.-]+", req).group()) for req in _pyproject()["project"]["dependencies"]}
    imported = set()
    for path in _code_files():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split(".")[0])
    third_party = imported - set(sys.stdlib_module_names) - {"pipeline", "stages", "__future__"}
    assert {"filelock", "jinja2", "pandas", "tqdm", "SALib", "zarr"} <= third_party
    dists = packages_distributions()
    missing = {}
    for mod in sorted(third_party):
        names = {norm(d) for d in dists.get(mod, [])}
        assert names, f"{mod} is imported but no installed distribution provides it"
        if not names & declared:
            missing[mod] = sorted(names)
    assert not missing, f"imported but not in pyproject.toml's dependencies: {missing}"


# --------------------------------------------------------------------------- a new joint law
@dataclass(frozen=True)
class CubicJoint(JointLaw):
    """A cubic-stiffening spring F = k1 d + k3 d^3, defined here only."""

    name: ClassVar[str] = "cubic"

    @dataclass
    class Config:
        law: str = "cubic"
        k1: float = with_units("N/m", 5.995083e7, domain="(0, inf)")  # a law's keys declare their units and domain
        k3: float = with_units("N/m^3", 0.0, domain="(-inf, inf)")  # (studies, stacks): softening too

    k1: float
    k3: float

    def force(self, d):
        d = np.asarray(d, dtype=float)
        return self.k1 * d + self.k3 * d**3

    def stiffness(self, d):
        d = np.asarray(d, dtype=float)
        return self.k1 + 3 * self.k3 * d**2

    @property
    def kernel(self):
        """Two cubic pieces about 0 (exact: a cubic is its own piecewise cubic), +-100 um."""
        half = 1e-4
        # local polynomial of the left piece about x = -half: F(-half + t)
        a, b = self.k3, -3 * self.k3 * half
        c = self.k1 + 3 * self.k3 * half**2
        e = -(self.k1 * half + self.k3 * half**3)
        left = [a, b, c, e]
        right = [self.k3, 0.0, self.k1, 0.0]
        return PPOLY, np.array([2, -half, 0.0, half, *left, *right], dtype=float)


def test_a_new_joint_law_runs_through_every_stage_without_touching_another_file(cfg_factory):
    """Defined in this module alone: the cubic law with k3 = 0 is the linear spring, so its
    SLOP map and its time-domain sweep equal joint=linear's exactly (a limiting case)."""
    from pipeline.config import register

    register()  # the law's schema as the config group option joint=cubic
    sweep = ["timedomain.spindle_speed.step=750", "timedomain.chip_width.step=1.5", "timedomain.chunk=2",
             "timedomain.dt=2e-4"]
    cubic = cfg_factory("joint=cubic", *sweep)
    linear = cfg_factory("joint=linear", *sweep)
    names = ("linearize", "lobes", "slop", "timedomain")
    res = run_stages(cubic, *names)
    run_stages(linear, *names)
    assert res["timedomain"].numbers["computed"] > 0
    a, b = open_store(cubic, "slop"), open_store(linear, "slop")
    for var in ("stable", "chatter_frequency", "b_crit"):  # the linearizations are exactly k1
        np.testing.assert_array_equal(a[var].values, b[var].values, err_msg=f"slop.{var}")
    # the kernel's left piece is anchored at -100 um: its force differs from k1 d in the last bits,
    # which the chatter orbits amplify; the verdicts and the decaying cuts agree
    a, b = open_store(cubic, "timedomain"), open_store(linear, "timedomain")
    np.testing.assert_array_equal(a.stable.values, b.stable.values)
    calm = a.stable.values
    np.testing.assert_allclose(a.max_deflection.values[calm], b.max_deflection.values[calm], rtol=1e-9)
    # and a stiffening law changes the answer (the test can fail)
    stiff = cfg_factory("joint=cubic", "joint.k3=1e20", "lobes.f_max=1000", *sweep)  # a mode at 626 Hz at 350 N
    run_stages(stiff, "linearize", "lobes", "slop")
    assert not np.array_equal(open_store(stiff, "slop").b_crit.values, open_store(linear, "slop").b_crit.values)


def test_the_cubic_kernel_twin_equals_its_numpy_form():
    from pipeline.physics.kernel_laws import kernel_law_eval

    law = CubicJoint(k1=6e7, k3=3e20)
    code, params = law.kernel
    for d in np.linspace(-50e-6, 50e-6, 101):
        f, k = kernel_law_eval(code, params, d)
        assert f == pytest.approx(float(law.force(d)), rel=1e-9, abs=1e-9)
        assert k == pytest.approx(float(law.stiffness(d)), rel=1e-9)


def test_a_key_of_another_law_is_refused(tmp_path):
    from pipeline.config import ConfigError
    from pipeline.run import run

    for args in (["joint.table=x.csv"], ["joint=linear", "+joint.k=1"]):
        with pytest.raises((ConfigError, Exception)) as err:
            run(make_cfg(f"store.root={tmp_path / 'd'}", *args), echo=lambda *_: None)
        assert "joint." in str(err.value)
        assert not (tmp_path / "d").exists()


# --------------------------------------------------------------------------- structures
@dataclass(frozen=True)
class Chain3:
    """A 3-DOF chain of masses on three springs (the protocol, nothing else)."""

    n_dof = 3
    joint_labels = ("ground-1", "1-2", "2-3")

    @property
    def joint_matrix(self):
        return np.array([[1.0, 0, 0], [-1.0, 1, 0], [0, -1.0, 1]])

    @property
    def tool_vector(self):
        return np.array([0.0, 0.0, 1.0])

    @property
    def mass_matrix(self):
        return np.diag([20.0, 5.0, 1.0])

    @property
    def damping(self):
        return np.array([800.0, 200.0, 50.0])


def test_receptance_for_any_number_of_dofs_and_the_two_dof_fast_path():
    omega = 2 * np.pi * np.linspace(10, 600, 300)
    k = np.array([[5e7, 2e7, 1e7], [6e7, 2e7, 1e7]])
    s = Chain3()
    a, p = s.joint_matrix, s.tool_vector
    for row in range(2):
        K = a.T @ np.diag(k[row]) @ a
        B = a.T @ np.diag(s.damping) @ a
        direct = np.array([p @ np.linalg.solve(K - w**2 * s.mass_matrix + 1j * w * B, p) for w in omega])
        np.testing.assert_allclose(receptance(s, k[row], omega), direct, rtol=1e-12)
    slide = Slide(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3)
    ks = np.array([6e7, 4e7])
    a, p = slide.joint_matrix, slide.tool_vector
    K, B = a.T @ np.diag(ks) @ a, a.T @ np.diag(slide.damping) @ a
    direct = np.array([p @ np.linalg.solve(K - w**2 * slide.mass_matrix + 1j * w * B, p) for w in omega])
    np.testing.assert_allclose(receptance(slide, ks, omega), direct, rtol=1e-12)


def test_a_three_dof_structure_linearizes_and_has_lobes_but_the_integrator_refuses_it(monkeypatch):
    from pipeline import model
    from pipeline.config import ConfigError
    from pipeline.model import Model
    from pipeline.physics.cutting import Cutting
    from pipeline.surface import lobe_diagrams, linearize, slop_map

    m = Model(structure=Chain3(), law=LinearJoint(k=4e7), cutting=Cutting(ks=3.5e9, direction=0.5))
    lin = linearize(m, np.array([0.0, 200.0, 400.0]))
    assert lin.sizes["mode"] == 3 and lin.sizes["joint"] == 3
    lob = lobe_diagrams(m, lin, np.linspace(20, 1200, 4721), np.linspace(3000, 6000, 31))  # its modes up to 1121 Hz
    assert np.isfinite(lob.b_lim.values).any()
    slop = slop_map(m, lob, 0.04e-3, np.linspace(0.5, 5, 10), 0.0)
    assert slop.stable.dtype == bool
    assert "2 DOFs and 2 joints; this structure has 3 DOFs and 3 joints" in integrable(Chain3())
    monkeypatch.setattr(model, "structure", lambda cfg: Chain3())
    monkeypatch.setattr(model, "law", lambda cfg: LinearJoint(k=4e7))
    with pytest.raises(ConfigError, match="2 DOFs and 2 joints"):
        model.build(make_cfg(), integrator=True)


# --------------------------------------------------------------------------- behaviour kept
#: the run of tests/fixtures/baseline_small_values.npz
BASELINE = [*SMALL, *SWEEP_GRID, "timedomain.dt=1e-4"]
#: the recorded values' file, and the variable that makes the test write it instead (a path)
BASELINE_VALUES = REPO / "tests" / "fixtures" / "baseline_small_values.npz"
RECORD_ENV = "SLOP_RECORD_BASELINE"
#: how far a stored float may move from its recorded value: linear algebra runs in the BLAS of
#: numpy's wheel, whose kernels OpenBLAS picks by CPU (SkylakeX kernels on the AMD Zen 4 that
#: recorded the values, Haswell ones on a Zen 5), and they round differently: the static
#: equilibria and what follows differ there by up to 4e-14 relative (the comparison's
#: frequency_error, a difference of two frequencies, by 1.3e-11); the verdicts not at all
FLOAT_RTOL = 1e-10


def test_results_are_the_recorded_ones(tmp_path, monkeypatch):
    """Every value of every store of a small default-like run at feeds 0.04 and 0.16 equals the
    one recorded in tests/fixtures/baseline_small_values.npz: booleans, integers and the places of
    NaN and inf exactly, the other floats to FLOAT_RTOL, since the machine's BLAS kernels change
    their last bits (with ``OPENBLAS_CORETYPE=SkylakeX`` the run on an AMD Zen 5 gives the recorded
    values bit for bit). The values were recorded by the code before the restructuring (the
    hashes of 7b55618, which they reproduce exactly), with the changes made on purpose since:
    ``cut_load`` in SI (u Ks b h in Pa m m instead of MPa mm mm: its last bit in about half the chip
    widths), the impact's ``peak_frequency`` read between the bins (physics.impact.peak_frequency),
    and the lobe edges where Re G changes sign between two samples (physics.lobes, docs/model.md
    section 5: on this run's unrefined 0.5 Hz grid 92 of 4646 cells of the map at 0.04 mm/rev, 59
    at 0.16, turned unstable, 52.1 % -> 54.1 %, 54.4 % converged). The lobes' refinement at the
    modes (physics.lobes.resolving_grid) is switched off here: this run's ``lobes.df`` (0.5 Hz) is
    coarser than it allows at the slide's least damped mode, and at the default step nothing is
    refined. ``SLOP_RECORD_BASELINE=<file>`` writes the values instead (a change of results made
    on purpose: record with ``OPENBLAS_CORETYPE=SkylakeX`` on an AVX-512 machine and say why)."""
    import os

    from pipeline import surface
    from pipeline.run import run
    from store_hashes import store_values

    monkeypatch.setattr(surface, "resolving_grid", lambda freq, fn, zeta: freq)

    root = tmp_path / "data"
    for feed in (0.04, 0.16):
        run(make_cfg(f"store.root={root}", *BASELINE, f"feed={feed}"), echo=lambda *_: None)
    ctx = context(make_cfg(f"store.root={root}", *BASELINE))
    named = {ctx.output("linearize").relative_to(root).as_posix(): "linearization.zarr",
             ctx.output("lobes").relative_to(root).as_posix(): "lobes.zarr"}
    exp = ctx.experiment_dir.relative_to(root).as_posix() + "/"
    got = {}
    for store, variables in store_values(root).items():
        name = named.get(store, store[len(exp):] if store.startswith(exp) else None)
        assert name is not None, f"a store outside the experiment and its caches: {store}"
        got.update({f"{name}:{v}": a for v, a in variables.items()})
    if os.environ.get(RECORD_ENV):
        np.savez_compressed(os.environ[RECORD_ENV], **got)
        pytest.skip(f"recorded {len(got)} values' arrays in {os.environ[RECORD_ENV]}")
    with np.load(BASELINE_VALUES) as recorded:
        want = {k: recorded[k] for k in recorded.files}
    assert sorted(got) == sorted(want)
    assert len(want) > 80
    differ = []
    for key, w in want.items():
        g = got[key]
        if g.shape != w.shape or g.dtype != w.dtype:
            differ.append(f"{key}: {g.dtype}{g.shape}, recorded {w.dtype}{w.shape}")
        elif w.dtype.kind != "f":
            if not np.array_equal(g, w):
                differ.append(f"{key}: {int((g != w).sum())} of {w.size} values")
        else:
            finite = np.isfinite(w)
            if not (np.array_equal(np.isnan(g), np.isnan(w)) and np.array_equal(g[~finite & ~np.isnan(w)],
                                                                                   w[~finite & ~np.isnan(w)])):
                differ.append(f"{key}: NaN or inf elsewhere")
            elif not np.all(np.abs(g[finite] - w[finite]) <= FLOAT_RTOL * np.abs(w[finite])):
                rel = np.abs(g[finite] - w[finite]) / np.maximum(np.abs(w[finite]), 1e-300)
                differ.append(f"{key}: up to {rel.max():.2g} relative")
    assert not differ, differ
    # cut_load: the same loads to the last bit or one unit in the last place
    slop = open_store(make_cfg(f"store.root={root}", *BASELINE), "slop")
    old_way = 0.5 * 3500.0 * slop.chip_width.values * 0.04  # u Ks[MPa] b[mm] h[mm] = N
    np.testing.assert_allclose(slop.cut_load.values, old_way, rtol=2.3e-16, atol=0)
    # peak_frequency: read between the bins since (physics.impact.peak_frequency), within half a bin of the
    # largest bin of the compliance, which is the code's before to the bit (the old peak_frequency)
    imp = open_store(make_cfg(f"store.root={root}", *BASELINE), "impact")
    f = imp.frequency.values
    largest_bin = f[imp.compliance.values.argmax(axis=1)]
    assert (np.abs(imp.peak_frequency.values - largest_bin) <= 0.5 * (f[1] - f[0])).all()


def test_a_rerun_with_the_same_inputs_computes_and_writes_nothing(cfg_factory):
    from pipeline.run import run

    sweep = ["timedomain.spindle_speed.step=750", "timedomain.chip_width.step=1.5", "timedomain.chunk=2",
             "timedomain.dt=2e-4"]
    cfg = cfg_factory(*sweep)
    run(cfg, echo=lambda *_: None)
    root = context(cfg).root

    def files():
        return {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file() and ".zarr/" in p.as_posix()
                or p.suffix == ".png"}

    before = files()
    again = run(cfg, echo=lambda *_: None)
    assert files() == before
    assert again["linearize"].numbers["computed"] == 0 and again["lobes"].numbers["computed"] == 0
    assert again["slop"].numbers["computed"] == 0 and again["timedomain"].numbers["computed"] == 0
    assert "up to date" in again["figures"].summary and again["figures"].numbers["figures"] == 0
    for name in ("compare", "impact"):
        assert "up to date" in again[name].summary, name
