"""Simulated hammer test (docs/model.md section 8): the resonance falls as harder blows drive the guideways past their preload."""
import numpy as np

from ..conftest import context, open_store, run_stages


def test_resonance_falls_as_the_pulse_grows_past_preload_loss(cfg_factory):
    cfg = cfg_factory("impact.peak_forces=[20,1000,2000,3000]", "impact.durations=[2,2,2,2]",
                      "impact.length=0.8")
    res = run_stages(cfg, "impact")["impact"]
    ds = open_store(cfg, "impact")
    f0 = ds.attrs["linear_natural_frequency_hz"][0]
    fpk = ds.peak_frequency.values
    # a light tap keeps both guideways preloaded and rings at the linearization's first mode
    assert not bool(ds.preload_lost[0])
    assert abs(fpk[0] - f0) < 0.25
    # ... and its compliance is the linear receptance (independent formula) around the peak
    band = (ds.frequency > 50) & (ds.frequency < 110)
    ratio = (ds.compliance[0] / ds.linear_compliance).where(band, drop=True)
    np.testing.assert_allclose(ratio, 1.0, rtol=0.02)
    # blows past the preload-loss force unload guideway 2 and the resonance moves down
    assert ds.preload_lost[1:].all()
    assert np.all(np.diff(fpk) < 0)
    assert fpk[-1] < f0 - 1.0
    assert (context(cfg).feed_dir() / "figures" / "fig12_impact_compliance.png").is_file()
    # a second run with the same configuration reuses the store
    assert run_stages(cfg, "impact")["impact"].summary.startswith("up to date")
    assert f"{fpk[-1]:.2f} Hz" in res.summary


def test_the_resonance_is_read_between_the_bins(slide, hertz):
    """A light tap's compliance peak is the receptance's peak (independent: the
    linearized |G_xx| on a 1e-4 Hz grid) to 0.01 Hz, on a 0.5 s record whose
    bins are 0.25 Hz apart: the largest bin alone was 0.09 Hz off, as large as
    the shift a 500 N blow makes."""
    from scipy.signal import find_peaks

    from pipeline.physics.impact import impact_compliance
    from pipeline.physics.structure import receptance

    k0 = hertz.stiffness(np.zeros(2))
    f = np.arange(60.0, 100.0, 1e-4)
    g = np.abs(receptance(slide, k0, 2 * np.pi * f))
    peaks, _ = find_peaks(g)
    f_peak = f[peaks[np.argmax(g[peaks])]]
    for length in (0.5, 1.0):
        r = impact_compliance(slide, hertz, peak=1.0, duration=2e-3, dt=5e-5, length=length, f_max=400.0)
        assert r["residual"] < 1e-2
        assert abs(r["peak_frequency"] - f_peak) < 0.01, (length, r["peak_frequency"], f_peak)
