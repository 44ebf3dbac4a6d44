"""Stage `impact`: simulated modal-hammer test of the nonlinear structure
(paper Fig. 2, 3, 12) -> impact.zarr (once per experiment) and Fig. 12.

Each pulse (peak force, duration) is a half-sine at the tool; the compliance
|X/F| is the ratio of the Fourier transforms of the simulated tool deflection
and the force. The linearized receptance at zero load is stored beside it for
reference."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from pipeline import store
from pipeline.context import Context, existing
from pipeline.declared import Var, coord, data_vars
from pipeline.model import pulses, to_um
from pipeline.physics import SolverError
from pipeline.physics.impact import impact_compliance
from pipeline.physics.structure import modes, receptance
from pipeline.store import variable

from . import Stage, StageResult

if TYPE_CHECKING:
    import xarray as xr


P, F = ("pulse",), ("frequency",)
#: the variables of impact.zarr (``pipeline.declared``): what ``compute`` writes and the contract checks
VARIABLES = {
    "compliance": Var(P + F, "m/N", "tool-point compliance |X/F| from the simulated impact"),
    "peak_force": Var(P, "N", "peak force of the half-sine pulse"),
    "duration": Var(P, "s", "duration of the half-sine pulse"),
    "peak_frequency": Var(P, "Hz", "frequency of the largest compliance peak (between the bins)"),
    "max_deflection": Var(P, "m", "largest tool deflection |x_P|"),
    "max_joint_deflection": Var(P + ("joint",), "m", "largest joint deflection |d|"),
    "linear_compliance": Var(F, "m/N", "linearized receptance |G_xx| at zero load"),
    "preload_lost": Var(P, "1", "a joint passed {landmark_um:.3g} um during the response ({landmark})",
                        when="a joint law with a landmark deflection (Hertz: the preload lost)"),
}


def compute(ctx: Context) -> xr.Dataset:
    import xarray as xr

    structure, law = ctx.model.structure, ctx.model.law
    peaks, durations = pulses(ctx.cfg)
    imp = ctx.cfg.impact
    dt, length, f_max = float(imp.dt), float(imp.length), float(imp.f_max)
    rows, joint_max, freq = [], [], None
    for i, (peak, dur) in enumerate(zip(peaks, durations)):
        pulse = f"pulse {i} (impact.peak_forces[{i}]={peak:g} N, impact.durations[{i}]={dur * 1e3:g} ms)"
        try:  # a response that is not finite is refused, never stored as NaNs
            r = impact_compliance(structure, law, peak=peak, duration=dur, dt=dt, length=length, f_max=f_max)
        except SolverError as exc:
            raise SolverError(f"impact.peak_forces[{i}], impact.durations[{i}]: {exc}") from None
        if not r["residual"] <= 1e-2:
            raise SolverError(f"impact.length={length:g} s: the response to {pulse} has not decayed "
                              f"({r['residual']:.1%} of its maximum at the end); use a longer record")
        joint_max.append(r["max_joint_deflection"])
        rows.append(r)
        freq = r["frequency"]
    k0 = law.stiffness(np.zeros(len(structure.joint_labels)))
    linear = np.abs(receptance(structure, k0, 2 * np.pi * freq))
    fn0 = modes(structure, k0)[0]
    data = {"compliance": np.stack([r["compliance"] for r in rows]), "peak_force": peaks, "duration": durations,
            "peak_frequency": [r["peak_frequency"] for r in rows],
            "max_deflection": [r["max_deflection"] for r in rows], "max_joint_deflection": np.array(joint_max),
            "linear_compliance": linear}
    marks = [abs(x) for x, _ in law.landmarks() if x > 0]
    fields = {}
    if marks:  # the law has a deflection where it changes character (Hertz: preload lost at x0)
        data["preload_lost"] = (np.array(joint_max) > min(marks)).any(axis=1)
        fields = {"landmark_um": to_um(min(marks)), "landmark": law.landmarks()[-1][1]}
    return xr.Dataset(data_vars(VARIABLES, data, **fields), coords={
        "pulse": variable(P, np.arange(peaks.size), "1", "pulse number"),
        "frequency": coord("frequency", freq),
        "joint": variable("joint", np.arange(1, len(structure.joint_labels) + 1), "1",
                          "joint: " + "; ".join(f"{i} {lab}" for i, lab in enumerate(structure.joint_labels, 1))),
    }, attrs={"linear_natural_frequency_hz": [float(x) for x in fn0]})


def run(ctx: Context) -> StageResult:
    from pipeline.plotting import draw_recorded  # matplotlib: only where figures are drawn

    path = ctx.output("impact")
    with store.lock(path):
        ds, note = existing(ctx, "impact", path)
        if ds is not None:
            what = "up to date"
        else:
            ds = ctx.stamp(compute(ctx), "impact")
            store.write_atomic(ds, path)
            what = f"{ds.sizes['pulse']} pulses simulated" + (f" ({note})" if note else "")
    dpi = int(ctx.cfg.figures.dpi)
    figs, _ = draw_recorded("impact", f"{ctx.key('impact')}-dpi{dpi}", lambda: ds, ctx.feed_dir() / "figures", dpi)
    peaks = ", ".join(f"{float(a):g} N -> {float(b):.2f} Hz" for a, b in zip(ds.peak_force, ds.peak_frequency))
    return StageResult(f"{what}; resonance {peaks}", [path, *figs],
                       {"peak_frequency": ds.peak_frequency.values.tolist()})


STAGE = Stage(
    name="impact", run=run, store="impact", variables=VARIABLES, scope="experiment",
    # format 3: peak_frequency read between the bins (physics.impact.peak_frequency), not the largest bin's
    integrates=True, params=("structure", "joint", "impact"), format=3,
    covers=("feed",))  # Fig. 12 is drawn into the feed's figures folder
