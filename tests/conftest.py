"""Shared fixtures: the paper's structure and joint law, and composed configs."""
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from pipeline.config import register
from pipeline.physics.joints import HertzJoint
from pipeline.physics.structure import Slide

CONF = Path(__file__).resolve().parents[1] / "conf"
register()

#: overrides that make a whole run small and fast (tests only)
SMALL = ["grid.spindle_speed.step=30", "grid.chip_width.step=0.1", "lobes.df=0.5", "lobes.load_step=1.0",
         "figures.wide_speed.step=100"]


@pytest.fixture
def slide():
    return Slide(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3)


@pytest.fixture
def hertz():
    return HertzJoint(k=7.55e9, preload=140.0)


def make_cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return compose(config_name="config", overrides=list(overrides))


@pytest.fixture
def cfg_factory(tmp_path):
    def factory(*overrides, small=True):
        return make_cfg(f"store.root={tmp_path / 'data'}", *(SMALL if small else []), *overrides)
    return factory
