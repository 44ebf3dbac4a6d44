"""The contract check: it is what the tests call, it agrees with docs/contract.md,
and it can fail."""
import re
import subprocess
import sys

from pipeline.contract import CONTRACT, check

from .conftest import REPO, run_stages, store_path


def test_the_documented_contract_is_the_checked_one():
    doc = (REPO / "docs" / "contract.md").read_text()
    for kind, spec in CONTRACT.items():
        assert f"{kind}" in doc, kind
        for name, (_, unit) in spec["vars"].items():
            assert re.search(rf"`{name}(\(|`)", doc), f"{kind}.{name} is not in docs/contract.md"


def test_the_check_passes_a_fresh_store_and_fails_a_broken_one(cfg_factory):
    cfg = cfg_factory("stage=slop")
    run_stages(cfg, "linearize", "lobes", "slop")
    root = cfg.store.root
    n, problems = check(root)
    assert n == 3 and problems == []
    proc = subprocess.run([sys.executable, "-m", "pipeline", "check", root], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0 and "3 stores checked, 0 problems" in proc.stdout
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
