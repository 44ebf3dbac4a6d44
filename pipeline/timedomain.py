"""The time-domain sweep's task and store variables: what the dask workers
import (this module keeps its imports light: numpy and the simulator; the
client side imports xarray, zarr and distributed where it needs them).

``simulate_block`` simulates one block of cuts (chip widths x speeds) with
``simulate_cuts``: the full nonlinear joint law, the surface memory, RK4 at a
fixed step, the stability criterion. ``problem(ctx)`` is what every block of
a sweep shares, in SI (built by ``pipeline.model``).
"""
from __future__ import annotations

import os
import signal

import numpy as np

from .compile import lane_kernels
from .model import mm
from .physics.cut import simulate_cuts

#: data variables of the store: name -> (dtype, units, long_name); ``done`` is written last
VARIABLES = {
    "max_deflection": ("f8", "m", "maximal tool deflection |x_P| over the cut"),
    "amplitude": ("f8", "m", "vibration amplitude at the end: half peak-to-peak of x_P over the last 5 revolutions"),
    "chatter_frequency": ("f8", "Hz", "dominant spectral peak of x_P at the end of the cut (NaN when flat)"),
    "lost_contact": ("bool", "1", "the tool left the cut (chip thickness <= 0) at some step"),
    "stable": ("bool", "1", "stable verdict of the criterion (r1, r0 in the dataset attributes)"),
    "a_first": ("f8", "m", "half peak-to-peak of x_P over the first revolution (A_first)"),
    "a_prev": ("f8", "m", "half peak-to-peak of x_P over the 5 revolutions before the last 5 (A_prev)"),
}

#: TEST-ONLY hook: when this environment variable is ``exit:PATH`` or ``raise:PATH``,
#: the first task that can create PATH (O_EXCL) kills its worker process with os._exit,
#: or raises, to test that a dead worker's or a failed task's block is recomputed.
#: Never set it outside the tests.
TEST_CRASH_ENV = "PIPELINE_TEST_CRASH_ONCE"


# ---------------------------------------------------------------------------
# the task (runs in the worker processes)
# ---------------------------------------------------------------------------
def _test_crash_hook():
    """``exit:PATH`` kills the worker process (os._exit); ``raise:PATH`` makes the
    task fail with an exception (a thread worker): once, for the first task that
    creates PATH."""
    value = os.environ.get(TEST_CRASH_ENV)
    if not value:
        return
    how, _, marker = value.partition(":")
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.close(fd)
    if how == "exit":
        os._exit(17)
    raise RuntimeError("test crash (a task that fails once)")


def simulate_block(prob: dict, chip_widths_mm, speeds_rpm) -> dict:
    """Simulate the block chip_widths x speeds (the task of a worker); 2-D arrays
    (chip_width, spindle_speed) of the store's variables, plus ``steps``."""
    _test_crash_hook()
    return simulate(prob, chip_widths_mm, speeds_rpm)


def simulate(prob: dict, chip_widths_mm, speeds_rpm, kernels=lane_kernels) -> dict:
    """The block's cuts with the lane kernel compiled ahead of time when there is
    one (``pipeline.compile``), else numba's (``kernels`` None: numba's)."""
    kw = dict(prob)
    structure, law = kw.pop("structure"), kw.pop("law")
    widths = mm(chip_widths_mm)
    speeds = np.asarray(speeds_rpm, dtype=float)
    ss, bb = np.meshgrid(speeds, widths)  # (width, speed), row-major
    res = simulate_cuts(structure, law, speeds_rpm=ss.ravel(), chip_widths=bb.ravel(), kernels=kernels, **kw)
    out = {name: res[name].reshape(ss.shape).astype(dtype) for name, (dtype, *_) in VARIABLES.items()}
    out["steps"] = int(res["n_steps"].sum())
    return out


def warm_kernel(prob: dict, chip_width_mm, spindle_speed_rpm) -> None:
    """Load (or compile and cache) the kernel in this process with one cut of
    the grid: its shortest (the fastest speed, the narrowest chip)."""
    simulate(prob, [float(np.min(chip_width_mm))], [float(np.max(spindle_speed_rpm))])


def dask_setup(worker):  # noqa: ARG001 - called by distributed in each worker that preloads this module
    """Workers ignore Ctrl-C: the client stops the sweep and closes them."""
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread of the worker process
        pass


def problem(ctx) -> dict:
    """Keyword arguments of the simulation (SI) shared by every cut of the sweep."""
    from .model import sweep

    return {"structure": ctx.model.structure, "law": ctx.model.law, **sweep(ctx.cfg)}
