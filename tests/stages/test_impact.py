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
