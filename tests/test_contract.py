"""The contract check: it is what the tests call, it agrees with docs/contract.md,
and it can fail."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline import contract
from pipeline.contract import COORD_UNITS, check, stores

from .conftest import REPO, run_stages, store_path


def _documented_stores() -> dict:
    """docs/contract.md's table of the stores: kind -> (its dims cell, its variables cell)."""
    doc = (REPO / "docs" / "contract.md").read_text()
    section = doc.split("\n## The stores\n", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        if not line.startswith("| `"):
            continue
        assert line.count("|") == 4, f"a row of the stores' table with a '|' in a cell: {line[:80]}"
        path, dims, variables = (c.strip() for c in line.strip().strip("|").split("|"))
        path = path.strip("`")
        kind = "study" if path.startswith("studies/") else path.split("/")[1] if path.startswith("cache/") \
            else path.rsplit("/", 1)[-1][:-len(".zarr")]
        assert kind not in rows, f"two rows for {kind}"
        rows[kind] = (dims, variables)
    return rows


def test_the_documented_stores_are_the_declared_ones():
    """docs/contract.md's table of the stores says what the contract checks,
    which is what the stages declare and write: a row per kind of store; each
    declared variable as `name(dims)` unit with its declared dims (G for
    chip_width, spindle_speed; a study's point dims P before them) and units,
    and no other (a study's row too: what its kinds add is declared with them); the dims
    of each store, and the shared coordinates' units where the row gives them."""
    rows = _documented_stores()
    kinds = stores()
    assert sorted(rows) == sorted(kinds)
    expand = {"G": ("chip_width", "spindle_speed"), "P": ()}
    for kind, (dims_cell, vars_cell) in rows.items():
        spec = kinds[kind]
        documented = {}
        for name, dims, unit in re.findall(r"`(\w+)\(([^)`]*)\)`(?:\s+([^\s,;()`]+))?", vars_cell):
            documented.setdefault(name, []).append(
                (tuple(d for part in dims.split(",") if part.strip()
                       for d in expand.get(part.strip(), (part.strip(),))), unit))
        for name, var in spec["vars"].items():
            assert documented.get(name) == [(tuple(var.dims), var.units)], \
                f"{kind}: {name}({', '.join(var.dims)}) {var.units} is documented as {documented.get(name)}"
        assert set(documented) <= set(spec["vars"]), \
            f"{kind}: documented but not declared: {sorted(set(documented) - set(spec['vars']))}"
        named = dict(re.findall(r"`(\w+)`(?:\s*\(([^,;)\s]+))?", dims_cell))
        assert spec["dims"] <= set(named), f"{kind}: dims {sorted(spec['dims'] - set(named))} not documented"
        if kind != "study":
            assert set(named) <= spec["dims"] | ({"branch"} if spec["scope"] == "cache" else set()), (kind, named)
        for name, unit in named.items():
            if unit and name in COORD_UNITS:
                assert unit == COORD_UNITS[name], f"{kind}: coordinate {name} documented in {unit}"


def test_the_contract_is_the_writers_table(monkeypatch, cfg_factory):
    """The contract is derived from the table the writer reads (here the SLOP
    map's, ``surface.SLOP``), so they cannot disagree: a variable added to the
    table is required by the writer (it refuses to write without it) and by the
    check (a store without it is refused); a variable the table does not
    declare is refused by the writer."""
    import numpy as np

    from pipeline import surface
    from pipeline.declared import Var, data_vars

    cfg = cfg_factory("stage=slop")
    run_stages(cfg, "linearize", "lobes", "slop")
    assert stores()["slop"]["vars"] == surface.SLOP
    assert check(cfg.store.root)[1] == []
    monkeypatch.setitem(surface.SLOP, "margin", Var(("spindle_speed",), "mm", "a new variable of the map"))
    contract.stores.cache_clear()
    try:
        problems = check(cfg.store.root)[1]
        assert [p for p in problems if p.endswith("slop.zarr: missing variable margin")], problems
        with pytest.raises(ValueError, match=r"missing \['margin'\]"):
            run_stages(cfg_factory("stage=slop", "slop.baseline_load=60"), "slop")
    finally:
        contract.stores.cache_clear()
    with pytest.raises(ValueError, match=r"undeclared \['extra'\]"):
        data_vars(surface.LOBES, {"extra": np.zeros(1)})


def _rewritten(root, tmp_path, rel, name, change):
    """A copy of the store root with the store ``rel`` rewritten by ``change(ds)``
    (its manifest honest: only the contract can tell)."""
    import shutil

    import xarray as xr

    from pipeline.store import lock, write_atomic

    copy = Path(shutil.copytree(root, tmp_path / name))
    path = copy / rel
    ds = change(xr.open_zarr(path, chunks=None).load())
    with lock(path):
        write_atomic(ds, path)
    return copy, path


def test_the_check_refuses_wrong_units_dims_and_variables(cfg_factory, tmp_path):
    """A store whose variable has other units or dims than its stage declares,
    lacks a declared variable or holds one its kind does not declare is
    refused, naming the store and the variable; so is an impact store without
    max_joint_deflection, which the hand-kept contract had left out, and a
    coordinate in other units."""
    cfg = cfg_factory("stage=impact")
    run_stages(cfg, "linearize", "lobes", "slop", "impact")
    root = Path(cfg.store.root)
    assert check(root) == (4, [])
    slop, impact = (store_path(cfg, k).relative_to(root) for k in ("slop", "impact"))

    def units(ds, name, u):
        ds[name].attrs["units"] = u
        return ds

    cases = {
        "b_crit units 'm', expected 'mm'": (slop, lambda ds: units(ds, "b_crit", "m")),
        "missing variable cut_load": (slop, lambda ds: ds.drop_vars("cut_load")),
        "stable has dims ('spindle_speed', 'chip_width'), expected ('chip_width', 'spindle_speed')":
            (slop, lambda ds: ds.transpose("spindle_speed", "chip_width")),
        "variable margin is not one of a slop store's": (slop, lambda ds: ds.assign(margin=ds.b_crit)),
        "coordinate chip_width units 'm', expected 'mm'": (slop, lambda ds: units(ds, "chip_width", "m")),
        "missing variable max_joint_deflection": (impact, lambda ds: ds.drop_vars("max_joint_deflection")),
        "compliance units 'm', expected 'm/N'": (impact, lambda ds: units(ds, "compliance", "m")),
    }
    for k, (said, (rel, change)) in enumerate(cases.items()):
        copy, path = _rewritten(root, tmp_path, rel, f"case{k}", change)
        problems = check(copy)[1]
        assert [p for p in problems if p.startswith(f"{path}: ") and said in p], (said, problems)
    # a variable declared for some laws only (preload_lost: a law with a preload) may be missing
    copy, _ = _rewritten(root, tmp_path, impact, "optional", lambda ds: ds.drop_vars("preload_lost"))
    assert check(copy)[1] == []


def test_the_check_passes_a_fresh_store_and_fails_a_broken_one(cfg_factory):
    cfg = cfg_factory("stage=slop")
    run_stages(cfg, "linearize", "lobes", "slop")
    root = cfg.store.root
    n, problems = check(root)
    assert n == 3 and problems == []
    proc = subprocess.run([sys.executable, "-m", "pipeline", "check", root], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0 and "3 stores checked, 0 problems" in proc.stdout
    # the subcommands also take the root as a run does, store.root=X
    for cmd, said in (("check", "3 stores checked, 0 problems"), ("list", f"store {root}: 1 experiments")):
        proc = subprocess.run([sys.executable, "-m", "pipeline", cmd, f"store.root={root}"], capture_output=True,
                              text=True, cwd=REPO)
        assert proc.returncode == 0 and said in proc.stdout, proc.stdout + proc.stderr
    # a variable without units is a problem (rewrite the store's metadata, keeping its manifest honest)
    import xarray as xr

    from pipeline.store import lock, write_atomic

    path = store_path(cfg, "slop")
    ds = xr.open_zarr(path).load()
    del ds.b_crit.attrs["units"]
    with lock(path):
        write_atomic(ds, path)
    n, problems = check(root)
    assert any("b_crit has no units" in p for p in problems)
    proc = subprocess.run([sys.executable, "-m", "pipeline", "check", root], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 1


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_the_check_names_a_truncated_or_misshapen_json_file_of_the_root(cfg_factory, tmp_path):
    """The root's JSON files (catalog.json, experiment.json, feed-<h>/stages.json,
    rates.json, ...) are checked too: a truncated stages.json used to pass as
    0 problems."""
    import json
    import shutil

    from pipeline.run import run

    cfg = cfg_factory("stage=slop")
    run(cfg, echo=lambda *_: None)  # through the runner: stages.json, catalog.json, experiment.json
    base = Path(cfg.store.root)
    (base / "rates.json").write_text(json.dumps({"steps_per_second_per_worker": 1.5e6}))
    exp = next(base.glob("experiments/*/experiment.json")).parent.relative_to(base).as_posix()  # small grids
    stages_log = base / exp / "feed-0.04" / "stages.json"
    assert {"linearize", "lobes", "slop"} <= set(json.loads(stages_log.read_text()))
    assert check(base) == (3, [])
    cases = {f"{exp}/feed-0.04/stages.json": _truncate, f"{exp}/experiment.json": _truncate,
             "catalog.json": _truncate, "rates.json": _truncate}
    for k, (rel, damage) in enumerate(cases.items()):
        root = shutil.copytree(base, tmp_path / f"copy{k}")
        damage(root / rel)
        n, problems = check(root)
        assert n == 3
        named = [p for p in problems if p.startswith(f"{root / rel}: not readable JSON")]
        assert len(named) == 1, (rel, problems)
        if rel.endswith("stages.json"):  # on the command line: exit 1, the file named
            proc = subprocess.run([sys.executable, "-m", "pipeline", "check", str(root)], capture_output=True,
                                  text=True, cwd=REPO)
            assert proc.returncode == 1 and str(root / rel) in proc.stdout, proc.stdout
            assert "3 stores checked, 1 problems" in proc.stdout, proc.stdout
    # readable JSON of the wrong shape is named too
    shapes = {f"{exp}/feed-0.04/stages.json": ["slop"], f"{exp}/feed-0.04/stages.json#entry": {"slop": "done"},
              f"{exp}/experiment.json": {"params": {}}, "catalog.json": {"format": 1, "experiments": []},
              "rates.json": {"steps_per_second_per_worker": "fast"}}
    for k, (rel, value) in enumerate(shapes.items()):
        rel = rel.split("#")[0]
        root = shutil.copytree(base, tmp_path / f"shape{k}")
        (root / rel).write_text(json.dumps(value))
        problems = check(root)[1]
        assert len([p for p in problems if p.startswith(f"{root / rel}: ")]) == 1, (rel, problems)
    # an experiment folder the catalogue does not list is still reported
    root = shutil.copytree(base, tmp_path / "unlisted")
    cat = json.loads((root / "catalog.json").read_text())
    cat["experiments"] = {}
    (root / "catalog.json").write_text(json.dumps(cat))
    assert any("experiment not in the catalogue" in p for p in check(root)[1])


def test_the_check_is_not_fooled_by_an_edit_that_keeps_the_manifest_honest(cfg_factory, tmp_path):
    """An edit whose manifest entry was written again (a tool that rewrites manifests, a copy "repaired" by
    hand) passed the check: a chunk changed (its CRC-32C no longer matches), an array's own zarr.json changed
    but not the root's consolidated copy xarray reads, a root attribute of the contract removed (`experiment`,
    `feed`, `feed_units`) or wrong (`stage`, `format`), an empty `long_name`, and a store copied into another
    feed's folder, which `pipeline.load` gave as that feed's results. Each is reported, naming the store and
    the variable; load refuses the copied store."""
    import json
    import shutil

    import pytest

    import pipeline
    from pipeline import store
    from pipeline.run import run

    cfg = cfg_factory("stage=slop")
    run(cfg, echo=lambda *_: None)
    base = Path(cfg.store.root)
    slop = store_path(cfg, "slop")
    rel = slop.relative_to(base)
    assert check(base) == (3, [])

    def meta(z, var, fn, consolidated=True):
        files = [(z / var / "zarr.json", lambda m: m)]
        if consolidated:
            files.append((z / "zarr.json", lambda m: m["consolidated_metadata"]["metadata"][var]))
        for path, part in files:
            m = json.loads(path.read_text())
            fn(part(m)["attributes"])
            path.write_text(json.dumps(m))

    def rootattr(z, fn):
        m = json.loads((z / "zarr.json").read_text())
        fn(m["attributes"])
        (z / "zarr.json").write_text(json.dumps(m))

    def flip(z):
        chunk = next(p for p in (z / "b_crit").rglob("*") if p.is_file() and p.name != "zarr.json")
        data = bytearray(chunk.read_bytes())
        data[len(data) // 2] ^= 0x10
        chunk.write_bytes(bytes(data))

    cases = {
        "b_crit cannot be read: b_crit/c/0: chunk (0) of the variable 'b_crit' does not match its CRC-32C": flip,
        "b_crit/zarr.json disagrees with the root's consolidated metadata in attributes":
            lambda z: meta(z, "b_crit", lambda a: a.pop("units"), consolidated=False),
        "b_crit has no long_name": lambda z: meta(z, "b_crit", lambda a: a.update(long_name=" ")),
        "no 'experiment' attribute": lambda z: rootattr(z, lambda a: a.pop("experiment")),
        "no 'feed_units' attribute": lambda z: rootattr(z, lambda a: a.pop("feed_units")),
        "attribute 'stage' is 'lobes', expected 'slop'": lambda z: rootattr(z, lambda a: a.update(stage="lobes")),
        "attribute 'format' is 'x', not a format number": lambda z: rootattr(z, lambda a: a.update(format="x")),
    }
    for k, (said, damage) in enumerate(cases.items()):
        root = shutil.copytree(base, tmp_path / f"case{k}")
        damage(root / rel)
        store.write_manifest(root / rel)
        problems = check(root)[1]
        assert [p for p in problems if p.startswith(f"{root / rel}: ") and said in p], (said, problems)
    # another feed's store copied into a feed folder: reported by check, refused by load
    root = shutil.copytree(base, tmp_path / "copied")
    other = root / rel.parent.parent / "feed-0.16"
    shutil.copytree(root / rel.parent, other)
    problems = check(root)[1]
    assert [p for p in problems if p.startswith(f"{other / 'slop.zarr'}: attribute feed is 0.04, but the store "
                                                f"is in feed-0.16")], problems
    proc = subprocess.run([sys.executable, "-m", "pipeline", "check", str(root)], capture_output=True, text=True,
                          cwd=REPO)
    assert proc.returncode == 1 and str(other / "slop.zarr") in proc.stdout, proc.stdout
    params = {"grid.spindle_speed.step": 30, "grid.chip_width.step": 0.1, "lobes.df": 0.5, "lobes.load_step": 1.0}
    assert float(pipeline.load("slop", feed=0.04, root=root, **params).feed) == 0.04
    with pytest.raises(store.DamagedStore, match="holds the results of feed 0.04 mm/rev, but is in feed-0.16"):
        pipeline.load("slop", feed=0.16, root=root, **params)


def test_the_sweeps_the_check_knows_are_the_stages_that_write_block_by_block():
    """The check reads a sweep store by its done blocks (``contract.is_sweep``, derived from the
    stage's table, not a list kept beside it): exactly the stages whose run writes through
    ``sweep.run_stage``."""
    import inspect

    from stages import registry

    for st in registry().values():
        if st.variables:
            writes_blocks = "sweep.run_stage(" in inspect.getsource(inspect.getmodule(st.run))
            assert contract.is_sweep(st.store or st.name) == writes_blocks, st.name
    assert {kind for kind in stores() if contract.is_sweep(kind)} == {"timedomain", "robust"}


def test_a_feed_folders_label_is_read_in_one_place():
    """The feed a folder's name labels, as check and load both read it (``config.feed_of_label``,
    ``feed_label``'s inverse): every feed round-trips, and another name (``feed-abc``: a folder
    made by hand) labels none (experiment_store._open's own parse would have raised a bare ValueError)."""
    from pipeline.config import feed_label, feed_of_label

    for feed in (0.04, 0.16, 0.1 + 0.2, 1e-5, 2.0):
        assert feed_of_label(feed_label(feed)) == feed
    assert feed_of_label("feed-abc") is None and feed_of_label("studies") is None
