"""Impact (modal hammer) response of the nonlinear structure (docs/model.md section 8, paper Fig. 2, 3, 12).

A half-sine force pulse at the tool, the nonlinear response simulated with the
time-domain integrator, and the compliance |X/F| as the ratio of the Fourier
transforms of response and force. With a nonlinear joint the compliance
depends on the pulse: a blow that unloads a guideway softens it and its
resonance moves down.
"""
from __future__ import annotations

import numpy as np

from . import SolverError
from .peaks import bin_offset
from .integrator import free_response


def half_sine(peak: float, duration: float, dt: float, n_steps: int) -> np.ndarray:
    """Force samples (N) at t = 0, dt, ..., n_steps dt of a half-sine pulse
    ``peak sin(pi t / duration)`` for 0 <= t <= duration, zero after."""
    t = np.arange(n_steps + 1) * dt
    return np.where(t <= duration, peak * np.sin(np.pi * np.clip(t / duration, 0.0, 1.0)), 0.0)


def impact_compliance(structure, law, *, peak: float, duration: float, dt: float, length: float,
                      f_max: float, pad: int = 8) -> dict:
    """Simulate one pulse from rest; return the compliance |X/F| (m/N) on the
    frequency bins up to ``f_max`` (Hz), the peak tool deflection (m), the
    largest deflection of each joint (m), the frequency of the largest
    compliance peak (Hz) and the residual vibration at the end of the record
    relative to its maximum.

    The record (``length`` s) must be long enough for the response to decay:
    then no window is needed and the discrete Fourier transform is the
    transform of the whole transient; zero-padding ``pad`` times interpolates
    the spectrum between the 1/length bins.

    Raises ``SolverError`` naming the pulse when the response or the
    compliance is not finite (a blow the integrator cannot follow): never NaNs.
    """
    n_steps = int(round(length / dt))
    force = half_sine(peak, duration, dt, n_steps)
    res = free_response(structure, law, q0=np.zeros(2), v0=np.zeros(2), dt=dt, n_steps=n_steps, force=force)
    x = res["x_p"]
    what = f"the {peak:g} N, {duration * 1e3:g} ms pulse"
    finite = np.isfinite(x)
    if not (finite.all() and np.isfinite(res["q"]).all()):
        since = f" from t = {int(np.argmin(finite)) * dt:.4g} s" if not finite.all() else ""
        raise SolverError(f"{what}: the simulated response is not finite{since}; the blow is beyond what the "
                          f"model and the integrator (dt = {dt:g} s) can follow")
    n_fft = pad * x.size
    freqs = np.fft.rfftfreq(n_fft, dt)
    keep = (freqs > 0) & (freqs <= f_max)
    compliance = np.abs(np.fft.rfft(x, n_fft)[keep] / np.fft.rfft(force, n_fft)[keep])
    freqs = freqs[keep]
    tail = np.abs(x[-max(int(0.05 * x.size), 1):]).max() / max(np.abs(x).max(), 1e-300)
    joints = np.abs(res["q"] @ np.asarray(structure.joint_matrix).T).max(axis=0)
    if not (np.all(np.isfinite(compliance)) and compliance.size and np.all(np.isfinite(joints))
            and np.isfinite(tail)):
        raise SolverError(f"{what}: the compliance |X/F| is not finite on the bins up to {f_max:g} Hz "
                          "(the force spectrum vanishes there, or the response overflowed)")
    return {"frequency": freqs, "compliance": compliance, "max_deflection": float(np.abs(x).max()),
            "max_joint_deflection": joints, "peak_frequency": peak_frequency(freqs, compliance),
            "residual": float(tail)}


def peak_frequency(freqs, compliance) -> float:
    """Frequency (Hz) of the largest peak of ``compliance`` on the uniform bins
    ``freqs``, between the bins (``peaks.bin_offset``, as the chatter frequency
    is read). The largest bin alone is off by up to half a bin, 1 / (2 pad
    length): 0.09 Hz on a 0.5 s record, as large as the shift a harder blow
    makes."""
    freqs, c = np.asarray(freqs, dtype=float), np.asarray(compliance, dtype=float)
    k = int(np.argmax(c))
    if k == 0 or k == c.size - 1:
        return float(freqs[k])  # at the band's edge: no neighbour on one side
    return float(freqs[k] + float(bin_offset(c[k - 1], c[k], c[k + 1])) * (freqs[k + 1] - freqs[k]))
