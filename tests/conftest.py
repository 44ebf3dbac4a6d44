"""Shared fixtures: the paper's structure and joint law, composed configs, and
helpers to run stages and find their stores."""
from pathlib import Path

import pytest

from pipeline.config import compose, register
from pipeline.physics.joints import HertzJoint
from pipeline.physics.structure import Slide

CONF = Path(__file__).resolve().parents[1] / "conf"
REPO = CONF.parent
register()

#: overrides that make a whole run small and fast (tests only)
SMALL = ["grid.spindle_speed.step=30", "grid.chip_width.step=0.1", "lobes.df=0.5", "lobes.load_step=1.0",
         "figures.wide_speed.step=100"]
#: a small sweep grid: 10 chip widths x 11 speeds = 110 cuts in 3 x 3 = 9 blocks of 4 x 4 (each test
#: that uses it sets its own time step; tests/test_house.py's recorded hashes were made with it)
SWEEP_GRID = ["timedomain.spindle_speed.step=300", "timedomain.chip_width.step=0.5", "timedomain.chunk=4"]


@pytest.fixture
def slide():
    return Slide(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3)


@pytest.fixture
def hertz():
    return HertzJoint(k=7.55e9, preload=140.0)


def make_cfg(*overrides):
    return compose(list(overrides))


@pytest.fixture
def cfg_factory(tmp_path):
    def factory(*overrides, small=True):
        return make_cfg(f"store.root={tmp_path / 'data'}", *(SMALL if small else []), *overrides)
    return factory


def context(cfg):
    """The run context of ``cfg`` (its experiment found or created)."""
    from pipeline.run import context as make_context

    return make_context(cfg, echo=lambda *_: None)


def run_stages(cfg, *names):
    """Run the named stages in order on ``cfg``'s experiment; their results by name."""
    from stages import registry

    ctx = context(cfg)
    return {name: registry()[name].run(ctx) for name in names}


def store_path(cfg, name: str) -> Path:
    """Path of a dataset (by its store name: slop, lobes, comparison, ...) of ``cfg``'s experiment."""
    from stages import registry

    stage = {st.store: st.name for st in registry().values() if st.store}.get(name, name)
    return context(cfg).output(stage)


def open_store(cfg, name: str):
    import xarray as xr

    return xr.open_zarr(store_path(cfg, name), consolidated=None, chunks=None).load()
