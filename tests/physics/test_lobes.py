"""Tlusty lobes against closed forms (docs/model.md section 5)."""
import numpy as np
import pytest
from scipy.optimize import brentq

from pipeline.physics.lobes import (DF_PER_BANDWIDTH, ZETA_FLOOR, band_limits, band_problems, lobe_envelope,
                                   resolving_grid, unconditional_limit)
from pipeline.physics.structure import receptance

KS = 3500e6  # N/m^2
U = 0.5


def sdof(k=2e7, zeta=0.03, m=50.0):
    wn = np.sqrt(k / m)
    c = 2 * zeta * np.sqrt(k * m)
    return (lambda w: U / (k - m * w**2 + 1j * c * w)), k, zeta, wn


def test_sdof_unconditional_limit_closed_form():
    g, k, zeta, wn = sdof()
    f = np.linspace(1, 3 * wn / (2 * np.pi), 200001)
    b_min = unconditional_limit(g(2 * np.pi * f), KS)
    # minimum b_lim = 2 k zeta (1 + zeta) / (Ks u)
    assert b_min == pytest.approx(2 * k * zeta * (1 + zeta) / (KS * U), rel=1e-5)


def brute_force_b_lim(g, speed_rpm, f_grid):
    """Independent evaluation at one speed: every frequency where the regenerative phase
    condition w T = 2 pi N + eps(w) holds, found by root bracketing, then the exact b_lim."""
    T = 60.0 / speed_rpm
    w = 2 * np.pi * f_grid
    G = g(w)
    eps = np.mod(2 * np.angle(G) - np.pi, 2 * np.pi)
    best = np.inf
    phase = w * T - eps  # must equal 2 pi N
    for N in range(0, int(phase.max() / (2 * np.pi)) + 2):
        r = phase - 2 * np.pi * N
        idx = np.nonzero((r[:-1] * r[1:] < 0) & (G.real[:-1] < 0) & (G.real[1:] < 0))[0]
        for i in idx:
            def fn(x):
                gx = g(x)
                return x * T - np.mod(2 * np.angle(gx) - np.pi, 2 * np.pi) - 2 * np.pi * N
            x = brentq(fn, w[i], w[i + 1], xtol=1e-12)
            best = min(best, -1.0 / (2 * KS * g(x).real))
    return best


def test_sdof_envelope_matches_brute_force():
    g, k, zeta, wn = sdof()
    fn = wn / (2 * np.pi)
    f = np.linspace(0.5 * fn, 3 * fn, 20001)
    speeds = np.linspace(600.0, 6000.0, 181)
    b, fc, n = lobe_envelope(g(2 * np.pi * f), f, KS, speeds)
    ref = np.array([brute_force_b_lim(g, s, f) for s in speeds])
    finite = np.isfinite(ref)
    assert finite.mean() > 0.9
    np.testing.assert_allclose(b[finite], ref[finite], rtol=2e-3)
    # the envelope never goes below the unconditional limit, and touches it
    b_min = 2 * k * zeta * (1 + zeta) / (KS * U)
    assert b.min() >= b_min * (1 - 1e-9)
    assert b.min() == pytest.approx(b_min, rel=5e-3)
    # chatter above the natural frequency (Re G < 0 only there for a single mode)
    assert np.all(fc[np.isfinite(b)] > fn)


def test_phase_matches_spec_formula():
    g, *_ = sdof()
    w = np.linspace(300, 1500, 50)
    G = g(w)
    neg = G.real < 0
    spec = 2 * np.pi - 2 * np.arctan(G.real / G.imag)
    ours = np.mod(2 * np.angle(G) - np.pi, 2 * np.pi)
    np.testing.assert_allclose(ours[neg], spec[neg], rtol=1e-12)


@pytest.mark.parametrize("k0", [None, np.array([6.3e7, 4.25e7])], ids=["unloaded", "guideway-2-softened"])
def test_envelope_converges_in_frequency_step(slide, hertz, k0):
    """The configured step (conf/lobes/default.yaml) is converged: within the chip-width range of
    the grid (b_lim < 5.5 mm) a grid 16x finer moves b_lim by < 1 %, and the error falls
    steadily as the grid is refined (a convergence, not luck)."""
    from tests.conftest import make_cfg

    default_df = float(make_cfg().lobes.df)
    k0 = np.full(2, hertz.stiffness(0.0)) if k0 is None else k0
    speeds = np.arange(3000.0, 6001.0, 12.0)

    def env(df):
        f = np.arange(20.0, 600.0 + 1e-9, df)
        return lobe_envelope(U * receptance(slide, k0, 2 * np.pi * f), f, KS, speeds)[0]

    fine = env(default_df / 16)
    in_range = fine < 5.5e-3
    steps = [8 * default_df, 4 * default_df, 2 * default_df, default_df]
    errors = [np.max(np.abs(env(df) / fine - 1)[in_range]) for df in steps]
    assert errors[-1] < 1e-2
    assert all(a > b for a, b in zip(errors, errors[1:]))


def test_vectorized_over_loads(slide, hertz):
    k = np.array([[6e7, 6e7], [5.8e7, 4.3e7]])
    f = np.arange(20.0, 600.0, 0.5)
    speeds = np.arange(3000.0, 6001.0, 30.0)
    G = U * receptance(slide, k, 2 * np.pi * f)
    b, fc, n = lobe_envelope(G, f, KS, speeds)
    for i in range(2):
        bi, fi, ni = lobe_envelope(G[i], f, KS, speeds)
        np.testing.assert_array_equal(b[i], bi)
        np.testing.assert_array_equal(n[i], ni)


def test_nonuniform_speed_grid_refused():
    f = np.linspace(10, 100, 10)
    with pytest.raises(ValueError, match="uniform"):
        lobe_envelope(np.ones(10, complex), f, KS, np.array([1000.0, 1100.0, 1300.0]))


def test_band_limits_closed_form():
    """The band a grid must cover: down to fn / (1 + 2 zeta) and up to fn (1 + 4 zeta),
    set by the lowest and the highest mode of any load; NaN entries ignored."""
    fn = np.array([[70.0, 200.0], [76.0, np.nan]])
    zeta = np.array([[0.02, 0.06], [0.03, 0.05]])
    lim = band_limits(fn, zeta)
    assert lim["f_min"] == (pytest.approx(70.0 / 1.04), 70.0, 0.02, 0)
    assert lim["f_max"] == (pytest.approx(200.0 * 1.24), 200.0, 0.06, 1)
    assert band_problems(fn, zeta, 60.0, 600.0) == []
    names = [p[0] for p in band_problems(fn, zeta, 68.0, 240.0)]
    assert names == ["f_min", "f_max"]
    # an undamped mode is refused (its lobes are singular), a lightly damped one is not
    assert [p[0] for p in band_problems(np.array([70.0]), np.array([0.0]), 20.0, 600.0)] == ["zeta"]
    assert band_problems(np.array([70.0]), np.array([2 * ZETA_FLOOR]), 20.0, 600.0) == []


def test_resolving_grid_refines_only_where_a_mode_needs_it():
    # a grid fine enough for the mode (0.125 Hz <= 0.07 zeta fn = 0.16 Hz) is returned as it is,
    # the same array: the default grid's case
    default = np.arange(20.0, 600.0 + 1e-9, 0.125)
    assert resolving_grid(default, np.array([76.0]), np.array([0.03])) is default
    base = np.arange(20.0, 600.0 + 1e-9, 2.0)
    fn, zeta = 76.0, 0.002
    g = resolving_grid(base, np.array([fn]), np.array([zeta]))
    assert np.all(np.diff(g) > 0) and g[0] == base[0] and g[-1] == base[-1]
    assert np.isin(base, g).all()  # every point of the grid stays, bit for bit
    # every step within the bound at its point nearest the mode
    lo, hi = g[:-1], g[1:]
    x = (np.clip(fn, lo, hi) - fn) / (zeta * fn)
    assert np.all(hi - lo <= DF_PER_BANDWIDTH * zeta * fn * np.sqrt(1 + x * x) * (1 + 1e-9))
    # cheap: a few hundred points for a resonance 0.15 Hz wide (zeta fn) on a 2 Hz grid
    assert g.size - base.size < 600


def test_a_coarse_grid_resolves_a_lightly_damped_resonance():
    """A lightly damped single mode on a grid 10x coarser than its resonance is wide
    (zeta fn): on the grid itself the stability map is wrong in a sixth of its cells
    (segments where the phase turns by half a revolution are dropped, and the samples miss
    the resonance's depth); on ``resolving_grid`` of it the unconditional limit is the closed
    form 2 k zeta (1 + zeta) / (Ks u) and the map differs from a uniform grid 100x finer than
    the resonance in under 0.5 % of its cells (at the lobes' nearly vertical walls)."""
    g, k, zeta, wn = sdof(zeta=0.002)
    fn = wn / (2 * np.pi)
    coarse = np.arange(0.5 * fn, 3 * fn, 10 * zeta * fn)
    speeds = np.linspace(600.0, 6000.0, 541)
    widths = np.linspace(0.02e-3, 1e-3, 50)
    f_ref = np.arange(0.5 * fn, 3 * fn, 0.01 * zeta * fn)
    ref = lobe_envelope(g(2 * np.pi * f_ref), f_ref, KS, speeds)[0]

    def wrong_cells(f):
        b = lobe_envelope(g(2 * np.pi * f), f, KS, speeds)[0]
        return np.mean((widths[:, None] < b) != (widths[:, None] < ref))

    assert wrong_cells(coarse) > 0.15  # the defect
    fine = resolving_grid(coarse, np.array([fn]), np.array([zeta]))
    assert fine.size - coarse.size < 500  # a few hundred points more
    assert wrong_cells(fine) < 5e-3
    assert unconditional_limit(g(2 * np.pi * fine), KS) == pytest.approx(2 * k * zeta * (1 + zeta) / (KS * U),
                                                                         rel=3e-3)


def test_the_lobe_edge_at_a_resonance_on_the_grid_is_kept():
    """Re G changes sign at a mode; the segment from the sample where Re G >= 0 to the first
    where it is negative holds the lobe's nearly vertical edge, b_lim from that sample's value
    up to inf, over speeds just above 60 fn / (N + 1). It is clipped at the crossing, not
    dropped: dropped, a resonance that falls on a grid point (here just below fn; a step of 0.07
    zeta fn, as ``resolving_grid`` makes it) lost the edge up to 1 / (2 * 0.07) = 7 times the
    lowest b_lim, and those speeds took a far lobe's value, 20x too stable. Against the
    brute force on a grid that starts just above fn."""
    zeta = 0.002
    g, k, _, wn = sdof(zeta=zeta)
    fn = wn / (2 * np.pi)
    on = fn * (1 - 1e-6 * zeta)  # a grid point at the resonance, where Re G >= 0
    grid = resolving_grid(on + 0.125 * np.arange(-400, 1600), np.array([fn]), np.array([zeta]))
    assert np.isin(on, grid) and g(2 * np.pi * on).real > 0
    speeds = np.linspace(60 * fn * 1.001, 60 * fn * 1.1, 34)  # the N = 0 lobe's edge
    b = lobe_envelope(g(2 * np.pi * grid), grid, KS, speeds)[0]
    f_ref = fn * (1 + zeta * np.geomspace(1e-5, 100, 40001))
    ref = np.array([brute_force_b_lim(g, s, f_ref) for s in speeds])
    b_min = 2 * k * zeta * (1 + zeta) / (KS * U)
    assert ref.min() < 5 * b_min < 30 * b_min < ref.max()  # the edge, from near the bottom to far above it
    np.testing.assert_allclose(b, ref, rtol=0.03)
