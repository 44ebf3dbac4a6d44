"""Stage `impact`: simulated modal-hammer test of the nonlinear structure
(SPEC 7, paper Fig. 12) -> impact.zarr and fig12_impact_compliance.png.

Each pulse (peak force, duration) is a half-sine at the tool; the compliance
|X/F| is the ratio of the Fourier transforms of the simulated tool deflection
and the force. The linearized receptance at zero load is stored beside it for
reference."""
from __future__ import annotations

import numpy as np
import xarray as xr
from omegaconf import OmegaConf

from pipeline import store
from pipeline.config import digest, linearization_key
from pipeline.physics.impact import impact_compliance
from pipeline.physics.joints import HertzJoint, make_joint
from pipeline.physics.structure import make_structure, modes, receptance

from . import StageResult


def input_key(cfg) -> str:
    return digest({"linearization": linearization_key(cfg), "impact": OmegaConf.to_container(cfg.impact)})


def compute(cfg) -> xr.Dataset:
    structure, law = make_structure(cfg.structure), make_joint(cfg.joint)
    peaks = np.asarray(cfg.impact.peak_forces, dtype=float)
    durations = np.asarray(cfg.impact.durations, dtype=float) * 1e-3  # ms -> s
    dt, length, f_max = float(cfg.impact.dt), float(cfg.impact.length), float(cfg.impact.f_max)
    rows, joint_max, freq = [], [], None
    for peak, dur in zip(peaks, durations):
        r = impact_compliance(structure, law, peak=peak, duration=dur, dt=dt, length=length, f_max=f_max)
        if r["residual"] > 1e-2:
            raise RuntimeError(f"impact.length={length} s: the response to the {peak:g} N pulse has not "
                               f"decayed ({r['residual']:.1%} of its maximum at the end); use a longer record")
        joint_max.append(r["max_joint_deflection"])
        rows.append(r)
        freq = r["frequency"]
    k0 = law.stiffness(np.zeros(2))
    linear = np.abs(receptance(structure, k0, 2 * np.pi * freq))
    fn0 = modes(structure, k0)[0]
    v = store.variable
    p, f = ("pulse",), ("frequency",)
    data = {
        "compliance": v(p + f, np.stack([r["compliance"] for r in rows]), "m/N",
                        "tool-point compliance |X/F| from the simulated impact"),
        "peak_force": v(p, peaks, "N", "peak force of the half-sine pulse"),
        "duration": v(p, durations, "s", "duration of the half-sine pulse"),
        "peak_frequency": v(p, [r["peak_frequency"] for r in rows], "Hz", "frequency of the largest compliance peak"),
        "max_deflection": v(p, [r["max_deflection"] for r in rows], "m", "largest tool deflection |x_P|"),
        "max_joint_deflection": v(p + ("joint",), np.array(joint_max), "m", "largest joint deflection |d|"),
        "linear_compliance": v(f, linear, "m/N", "linearized receptance |G_xx| at zero load"),
    }
    if isinstance(law, HertzJoint):
        data["preload_lost"] = v(p, (np.array(joint_max) > law.x0).any(axis=1), "1",
                                 "a ball row of a guideway unloaded (|d| > x0) during the response")
    return xr.Dataset(data, coords={
        "pulse": v(p, np.arange(peaks.size), "1", "pulse number"),
        "frequency": v(f, freq, "Hz", "frequency"),
        "joint": v("joint", np.array([1, 2]), "1", "guideway (1 at -l1, 2 at +l2)"),
    }, attrs={"linear_natural_frequency_hz": [float(x) for x in fn0]})


def plot(ds: xr.Dataset, path, dpi: int) -> None:
    from matplotlib.figure import Figure

    from .figures import save_figure

    fig = Figure(figsize=(8, 5))
    ax = fig.subplots()
    f = ds.frequency.values
    for i in ds.pulse.values:
        row = ds.sel(pulse=i)
        lost = bool(row.preload_lost) if "preload_lost" in ds else False
        ax.semilogy(f, row.compliance.values * 1e6,
                    label=f"{float(row.peak_force):g} N, {float(row.duration) * 1e3:g} ms: peak "
                          f"{float(row.peak_frequency):.2f} Hz" + (" (preload lost)" if lost else ""))
    ax.semilogy(f, ds.linear_compliance.values * 1e6, "k:", lw=1.5, zorder=5,
                label="linearized receptance at 0 N (reference)")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("compliance |X/F| [um/N]")
    ax.set_title("Fig. 12: simulated impact responses of the nonlinear slide")
    ax.set_xlim(f[0], f[-1])
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path, dpi)


def run(cfg) -> StageResult:
    path = store.path_of(cfg, "impact")
    figure = store.feed_dir(cfg) / "figures" / "fig12_impact_compliance.png"
    key = input_key(cfg)
    old = store.open_dataset(path)
    if old is not None and old.attrs.get("input_key") == key:
        ds = old.load()
        note = "up to date"
    else:
        ds = store.stamp(compute(cfg), cfg, per_feed=False, input_key=key)
        store.write_atomic(ds, path)
        note = f"{ds.sizes['pulse']} pulses simulated"
    plot(ds, figure, int(cfg.figures.dpi))
    peaks = ", ".join(f"{float(a):g} N -> {float(b):.2f} Hz" for a, b in zip(ds.peak_force, ds.peak_frequency))
    return StageResult(f"{note}; resonance {peaks}", [path, figure],
                       {"peak_frequency": ds.peak_frequency.values.tolist()})
