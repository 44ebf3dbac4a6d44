"""Stage `figures`: every paper figure is written as a readable PNG, the
caches are never written, and the in-memory SLOP of another feed (Fig. 17)
equals what `stage=slop` computes for that feed."""
from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from pipeline.config import grid_values
from pipeline.model import feed as feed_m
from pipeline.plotting import figures_of
from pipeline.surface import cached, of_run
from stages import figures

from ..conftest import context, open_store, run_stages
from ..conftest import make_cfg as compose_cfg

NAMES = [f.name for f in figures_of("figures")]

#: small grids: 51 speeds x 19 chip widths, 581 frequencies, Fig. 18 on 111 speeds
SMALL = ["grid.spindle_speed.step=60", "grid.chip_width.step=0.25", "figures.wide_speed.step=100", "lobes.df=1.0"]


def make_cfg(root: Path, *overrides):
    return compose_cfg(f"store.root={root}", *SMALL, *overrides)


def run_upstream(cfg):
    run_stages(cfg, "linearize", "lobes", "slop")


def snapshot(root: Path) -> str:
    """Hash of every file under the zarr stores: path, size, mtime and content."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and ".zarr/" in p.as_posix():  # inside a store (not its lock file)
            st = p.stat()
            h.update(f"{p.relative_to(root)}|{st.st_size}|{st.st_mtime_ns}".encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Upstream stages at feed 0.04, then the figures stage, with store snapshots."""
    root = tmp_path_factory.mktemp("figs") / "data"
    cfg = make_cfg(root)
    run_upstream(cfg)
    before = snapshot(root)
    stores_before = sorted(p.relative_to(root) for p in root.rglob("*.zarr"))
    result = run_stages(cfg, "figures")["figures"]
    return {"cfg": cfg, "root": root, "result": result, "before": before, "after": snapshot(root),
            "stores_before": stores_before,
            "stores_after": sorted(p.relative_to(root) for p in root.rglob("*.zarr"))}


def test_every_figure_is_a_png(made):
    out = context(made["cfg"]).feed_dir() / "figures"
    assert made["result"].outputs == [out]
    assert made["result"].numbers["figures"] == len(NAMES) == 6
    for name in NAMES:
        path = out / f"{name}.png"
        assert path.is_file(), path
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert path.stat().st_size > 20_000, f"{path} looks empty"
        img = imread(path)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
        assert img[..., :3].std() > 0.05, f"{path} is nearly uniform"
    # no stray temporary files
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == sorted(f"{n}.png" for n in NAMES)
    # and a second run with the same inputs draws nothing
    again = run_stages(made["cfg"], "figures")["figures"]
    assert again.numbers["figures"] == 0 and "up to date" in again.summary


def test_stores_are_not_written(made):
    assert made["after"] == made["before"]
    assert made["stores_after"] == made["stores_before"]  # no new slop.zarr of other feeds either


def test_other_feeds_computed_in_memory(made):
    cfg = made["cfg"]
    assert made["result"].numbers["in_memory_feeds"] == 3  # 0.02, 0.08, 0.16 (0.04 is in the store)
    assert made["result"].numbers["linearizations"] > 0  # 0.16 mm/rev needs loads above the cache
    assert [p.parent.name for p in context(cfg).experiment_dir.glob("feed-*/slop.zarr")] == ["feed-0.04"]
    # ... and no folder of theirs: one holding only a lock file read as a feed that was run
    assert [p.name for p in context(cfg).experiment_dir.glob("feed-*")] == ["feed-0.04"]


def test_bracketing_loads_give_the_stage_map(made):
    """The in-memory SLOP map of the current feed (surface only at the loads
    that bracket the cuts) equals the slop stage's map (full surface)."""
    cfg = made["cfg"]
    ctx = context(cfg)
    ref = open_store(cfg, "slop")
    mine = of_run(ctx).slop(feed_m(cfg), grid_values(cfg.grid.chip_width), float(cfg.slop.baseline_load))
    np.testing.assert_array_equal(mine.stable.values, ref.stable.values)
    np.testing.assert_array_equal(mine.b_crit.values, ref.b_crit.values)
    np.testing.assert_array_equal(mine.linear_b_lim.values, ref.linear_b_lim.values)
    np.testing.assert_array_equal(mine.chatter_frequency.values, ref.chatter_frequency.values)


def test_fig17_extension_matches_slop_stage(made, tmp_path):
    """Feed 0.16 mm/rev (loads up to 1400 N, the cache holds 0..350 N): the
    figures stage's in-memory extension gives the same b_crit and map as
    extending the cache with the pipeline stages and running stage=slop."""
    cfg = make_cfg(made["root"], "figures.feeds=[0.16]")
    inp = figures.paper_inputs(context(cfg))
    mine, source = inp.maps[0.16]
    assert source == "memory"
    assert inp.surf.computed["linearizations"] == 2100  # 350.5 .. 1400 N in steps of 0.5 N
    assert float(inp.surf.lin["load"].max()) == 1400.0

    root = tmp_path / "data"
    shutil.copytree(made["root"], root)
    cfg16 = make_cfg(root, "feed=0.16")
    run_upstream(cfg16)
    ref = open_store(cfg16, "slop")
    assert float(ref.cut_load.max()) == pytest.approx(1400.0)
    np.testing.assert_array_equal(mine.b_crit.values, ref.b_crit.values)
    np.testing.assert_array_equal(mine.stable.values, ref.stable.values)
    assert np.isfinite(ref.b_crit.values).any()

    # and once the 0.16 store exists, Fig. 17 takes it from the store
    assert figures.paper_inputs(context(make_cfg(root, "figures.feeds=[0.16]"))).maps[0.16][1] == "store"


def test_other_joint_laws(tmp_path):
    """A linear joint (no preload x0) and a tabulated law with a fold (two
    static branches) still give every figure."""
    table = tmp_path / "fold.csv"
    d = np.arange(-25.0, 26.0, 1.0)
    f = np.where(d < 5, 60 * d, np.where(d < 7, 300 - 25 * (d - 5), 250 + 60 * (d - 7)))
    np.savetxt(table, np.c_[d, f], delimiter=",", header="deflection_um,force_N", comments="")
    for name, overrides in [("linear", ["joint=linear"]),
                            ("fold", ["joint=tabulated", f"joint.table={table}"])]:
        cfg = make_cfg(tmp_path / name, *overrides, "figures.feeds=[0.04]")
        run_upstream(cfg)
        res = run_stages(cfg, "figures")["figures"]
        assert res.numbers["figures"] == 6
        for n in NAMES:
            assert (context(cfg).feed_dir() / "figures" / f"{n}.png").stat().st_size > 20_000
        if name == "fold":
            assert cached(context(cfg), "lobes").sizes["branch"] == 2
