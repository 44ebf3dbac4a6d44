"""Stage `figures`: every paper figure is written as a readable PNG, the
caches are never written, and the in-memory SLOP of another feed (Fig. 17)
equals what `stage=slop` computes for that feed."""
from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from matplotlib.image import imread

from pipeline import store
from pipeline.config import register
from stages import figures, linearize, lobes, slop

CONF = Path(__file__).resolve().parents[2] / "conf"
register()

#: small grids: 51 speeds x 19 chip widths, 581 frequencies, Fig. 18 on 111 speeds
SMALL = ["grid.spindle_speed.step=60", "grid.chip_width.step=0.25", "figures.wide_speed.step=100", "lobes.df=1.0"]


def make_cfg(root: Path, *overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return compose(config_name="config", overrides=[f"store.root={root}", *SMALL, *overrides])


def run_upstream(cfg):
    for stage in (linearize, lobes, slop):
        stage.run(cfg)


def snapshot(root: Path) -> str:
    """Hash of every file under the zarr stores: path, size, mtime and content."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and ".zarr" in p.as_posix():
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
    result = figures.run(cfg)
    return {"cfg": cfg, "root": root, "result": result, "before": before, "after": snapshot(root),
            "stores_before": stores_before,
            "stores_after": sorted(p.relative_to(root) for p in root.rglob("*.zarr"))}


def test_every_figure_is_a_png(made):
    out = store.feed_dir(made["cfg"]) / "figures"
    assert made["result"].outputs == [out]
    assert made["result"].numbers["figures"] == len(figures.NAMES) == 6
    for name in figures.NAMES:
        path = out / f"{name}.png"
        assert path.is_file(), path
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert path.stat().st_size > 20_000, f"{path} looks empty"
        img = imread(path)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
        assert img[..., :3].std() > 0.05, f"{path} is nearly uniform"
    # no stray temporary files
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{n}.png" for n in figures.NAMES)


def test_stores_are_not_written(made):
    assert made["after"] == made["before"]
    assert made["stores_after"] == made["stores_before"]  # no new slop.zarr of other feeds either


def test_other_feeds_computed_in_memory(made):
    cfg = made["cfg"]
    assert made["result"].numbers["in_memory_feeds"] == 3  # 0.02, 0.08, 0.16 (0.04 is in the store)
    assert made["result"].numbers["linearizations"] > 0  # 0.16 mm/rev needs loads above the cache
    assert store.feeds_in_store(store.root(cfg)) == [0.04]


def test_bracketing_loads_give_the_stage_map(made):
    """The in-memory SLOP map of the current feed (surface only at the loads
    that bracket the cuts) equals the slop stage's map (full surface)."""
    cfg = made["cfg"]
    ref = store.open_dataset(store.path_of(cfg, "slop")).load()
    mine = figures.Surfaces(cfg).slop(float(cfg.feed))
    np.testing.assert_array_equal(mine.stable.values, ref.stable.values)
    np.testing.assert_array_equal(mine.b_crit.values, ref.b_crit.values)
    np.testing.assert_array_equal(mine.linear_b_lim.values, ref.linear_b_lim.values)
    np.testing.assert_array_equal(mine.chatter_frequency.values, ref.chatter_frequency.values)


def test_fig17_extension_matches_slop_stage(made, tmp_path):
    """Feed 0.16 mm/rev (loads up to 1400 N, the cache holds 0..350 N): the
    figures stage's in-memory extension gives the same b_crit and map as
    extending the cache with the pipeline stages and running stage=slop."""
    cfg = made["cfg"]
    surf = figures.Surfaces(cfg)
    maps = figures.feed_maps(cfg, surf, [0.16])
    mine, source = maps[0.16]
    assert source == "memory"
    assert surf.computed["linearizations"] == 2100  # 350.5 .. 1400 N in steps of 0.5 N
    assert float(surf.lin["load"].max()) == 1400.0

    root = tmp_path / "data"
    shutil.copytree(made["root"], root)
    cfg16 = make_cfg(root, "feed=0.16")
    run_upstream(cfg16)
    ref = store.open_dataset(store.path_of(cfg16, "slop")).load()
    assert float(ref.cut_load.max()) == pytest.approx(1400.0)
    np.testing.assert_array_equal(mine.b_crit.values, ref.b_crit.values)
    np.testing.assert_array_equal(mine.stable.values, ref.stable.values)
    assert np.isfinite(ref.b_crit.values).any()

    # and once the 0.16 store exists, Fig. 17 takes it from the store
    maps = figures.feed_maps(make_cfg(root), figures.Surfaces(make_cfg(root)), [0.16])
    assert maps[0.16][1] == "store"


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
        res = figures.run(cfg)
        assert res.numbers["figures"] == 6
        for n in figures.NAMES:
            assert (store.feed_dir(cfg) / "figures" / f"{n}.png").stat().st_size > 20_000
        if name == "fold":
            assert lobes.cached(cfg).sizes["branch"] == 2
