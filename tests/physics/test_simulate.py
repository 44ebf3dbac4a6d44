"""Time-domain simulation (docs/model.md section 7) against independent truth: Tlusty lobes of the
linear model, modal analysis of the linearization, the closed-form static
load split, and a convergence study in dt."""
import numpy as np
import pytest

from pipeline.physics.joints import (HertzJoint, LinearJoint,
                                     TabulatedJoint)
from pipeline.physics.cut import simulate_cuts
from pipeline.physics.integrator import free_response, static_state
from pipeline.physics.kernel_laws import HERTZ as KERNEL_HERTZ, LINEAR as KERNEL_LINEAR, PPOLY as KERNEL_PPOLY
from pipeline.physics.kernel_laws import evaluate_kernel_law, kernel_law_eval
from pipeline.physics.structure import modes, receptance

KS = 3500e6  # N/m^2
U = 0.5  # direction factor sin(30 deg)
FEED = 0.04e-3  # m/rev
DEPTH = 2.4e-3  # m
DT = 5e-5  # s
CUT = dict(ks=KS, direction=U, feed=FEED, groove_depth=DEPTH)


# --------------------------------------------------------------------------- laws
def _tables():
    d = np.linspace(-30e-6, 30e-6, 25)
    hz = HertzJoint(7.55e9, 140.0)
    mono = TabulatedJoint(d, hz.force(d))
    # non-monotonic (a falling branch between about 6 and 10 um), F(0) = 0
    f = 4e7 * d - 5e17 * d**3 + 2e27 * d**5
    return mono, TabulatedJoint(d, f)


@pytest.mark.parametrize("law", [LinearJoint(5.995e7), HertzJoint(7.55e9, 140.0), *_tables()],
                         ids=["linear", "hertz", "table", "table-nonmono"])
def test_njit_law_twin_matches_reference(law):
    code, params = law.kernel
    assert code in (KERNEL_LINEAR, KERNEL_HERTZ, KERNEL_PPOLY)
    rng = np.random.default_rng(1)
    d = np.concatenate([rng.uniform(-45e-6, 45e-6, 300), np.linspace(-45e-6, 45e-6, 91), [0.0]])
    if code == KERNEL_PPOLY:
        d = np.concatenate([d, law.deflection])  # exactly at the breaks and the ends
    if code == KERNEL_HERTZ:
        d = np.concatenate([d, [params[1], -params[1]]])  # at the preload loss
    for di in d:
        f_ref, s_ref = evaluate_kernel_law(code, params, di)
        f, s = kernel_law_eval(code, params, di)
        assert f == pytest.approx(f_ref, rel=1e-13, abs=1e-9)
        assert s == pytest.approx(s_ref, rel=1e-13, abs=1e-3)
    # and both agree with the law object itself (force and stiffness)
    f_obj = np.array([kernel_law_eval(code, params, di)[0] for di in d])
    np.testing.assert_allclose(f_obj, law.force(d), rtol=1e-10, atol=1e-9)


def test_unknown_kernel_code():
    with pytest.raises(ValueError, match="code"):
        kernel_law_eval(7, np.array([1.0]), 0.0)


# --------------------------------------------------------------------------- inputs
@pytest.mark.parametrize("kw, name", [
    (dict(dt=1e-3), "dt"),                       # 10 steps per revolution at 6000 rpm
    (dict(dt=0.0), "dt"),
    (dict(dt=-5e-5), "dt"),
    (dict(feed=0.0), "feed"),
    (dict(feed=-1e-5), "feed"),
    (dict(ks=0.0), "ks"),
    (dict(groove_depth=0.2e-3), "groove_depth"),  # 5 revolutions
    (dict(speeds_rpm=[], chip_widths=[]), "speeds_rpm"),
    (dict(speeds_rpm=[4000.0, 5000.0], chip_widths=[1e-3]), "speeds_rpm"),
    (dict(chip_widths=[-1e-3, 1e-3]), "chip_widths"),
    (dict(speeds_rpm=[0.0, 5000.0]), "speeds_rpm"),
    (dict(start="kick"), "start"),
])
def test_bad_inputs(slide, hertz, kw, name):
    args = dict(CUT, dt=DT, speeds_rpm=[6000.0, 3000.0], chip_widths=[1e-3, 2e-3])
    args.update(kw)
    with pytest.raises(ValueError, match=name):
        simulate_cuts(slide, hertz, **args)


def test_free_response_bad_inputs(slide, hertz):
    with pytest.raises(ValueError, match="dt"):
        free_response(slide, hertz, q0=[0, 0], v0=[0, 0], dt=0.0, n_steps=10)
    with pytest.raises(ValueError, match="n_steps"):
        free_response(slide, hertz, q0=[0, 0], v0=[0, 0], dt=DT, n_steps=0)
    with pytest.raises(ValueError, match="force"):
        free_response(slide, hertz, q0=[0, 0], v0=[0, 0], dt=DT, n_steps=10, force=np.ones(5))
    with pytest.raises(ValueError, match="q0"):
        free_response(slide, hertz, q0=[0, 0, 0], v0=[0, 0], dt=DT, n_steps=10)


# --------------------------------------------------------------------------- (a)
def test_linear_joint_boundary_matches_tlusty_lobes(slide, hertz):
    """Linear joints: the smallest unstable chip width per speed of the time
    domain equals the Tlusty b_lim within one chip-width grid step."""
    from pipeline.physics.lobes import lobe_envelope

    k = 3.0 * hertz.k * np.sqrt(hertz.x0)  # tangent stiffness of the Hertz law at d = 0
    law = LinearJoint(k)
    freq = np.linspace(20.0, 400.0, 38001)
    G = U * receptance(slide, np.array([k, k]), 2 * np.pi * freq)
    grid = np.arange(3000.0, 6000.1, 10.0)
    b_all, f_all, _ = lobe_envelope(G, freq, KS, grid)
    # speeds of the paper's grid where b_lim lies inside its 0.5-5 mm chip-width range
    speeds = np.array([3000.0, 3150.0, 3300.0, 3450.0, 3600.0, 4800.0, 5000.0, 5300.0, 5600.0, 6000.0])
    idx = np.searchsorted(grid, speeds)
    b_lim, f_lim = b_all[idx], f_all[idx]
    assert np.all((b_lim > 0.5e-3) & (b_lim < 5e-3))

    step = 0.05e-3  # chip-width grid of the paper
    offsets = np.arange(-6, 7)  # band of +-0.3 mm around the expected boundary
    cut_s = np.repeat(speeds, offsets.size)
    cut_b = (np.round(b_lim / step)[:, None] + offsets[None, :]).ravel() * step
    out = simulate_cuts(slide, law, dt=DT, speeds_rpm=cut_s, chip_widths=cut_b, **CUT)
    stable = out["stable"].reshape(speeds.size, offsets.size)
    fc = out["chatter_frequency"].reshape(speeds.size, offsets.size)
    widths = cut_b.reshape(speeds.size, offsets.size)

    ok_b, ok_f = [], []
    for i in range(speeds.size):
        unstable = ~stable[i]
        if stable[i, 0] and unstable.any():  # boundary inside the band
            j = np.argmax(unstable)
            ok_b.append(abs(widths[i, j] - b_lim[i]) <= step * (1 + 1e-9))
            ok_f.append(abs(fc[i, j] - f_lim[i]) < 1.0)  # Hz, chatter on the critical lobe
        else:
            ok_b.append(False)
            ok_f.append(False)
    assert np.mean(ok_b) >= 0.9, (speeds, b_lim, stable)
    assert np.mean(ok_f) >= 0.9
    # far below / above the band everything is stable / unstable
    assert stable[:, :3].all() and not stable[:, -3:].any()


# --------------------------------------------------------------------------- (b)
def test_halving_dt_converges(slide, hertz):
    speeds = np.repeat([3000.0, 3630.0, 4260.0, 4890.0, 5520.0, 6000.0], 6)
    widths = np.tile([0.5e-3, 1.0e-3, 2.0e-3, 3.0e-3, 4.0e-3, 5.0e-3], 6)
    coarse = simulate_cuts(slide, hertz, dt=5e-5, speeds_rpm=speeds, chip_widths=widths, **CUT)
    fine = simulate_cuts(slide, hertz, dt=2.5e-5, speeds_rpm=speeds, chip_widths=widths, **CUT)
    np.testing.assert_allclose(coarse["max_deflection"], fine["max_deflection"], rtol=1e-2)
    # cuts away from the boundary: the verdict does not hinge on a ratio within 5 %
    a_end, a_prev, a_first = fine["amplitude"], fine["a_prev"], fine["a_first"]
    near = (np.abs(np.log(a_end / a_first)) < np.log(1.05)) | (
        (np.abs(np.log(a_end / a_prev)) < np.log(1.05)) & (a_end <= a_first))
    away = ~near
    assert away.mean() >= 0.8
    assert fine["stable"][away].any() and not fine["stable"][away].all()
    np.testing.assert_array_equal(coarse["stable"][away], fine["stable"][away])
    both = np.isfinite(coarse["chatter_frequency"]) & np.isfinite(fine["chatter_frequency"]) & away
    assert both.mean() > 0.5
    np.testing.assert_allclose(coarse["chatter_frequency"][both], fine["chatter_frequency"][both], atol=0.5)


# --------------------------------------------------------------------------- (c)
def test_free_vibration_matches_linearized_modes(slide, hertz):
    """Small free vibration at zero load: both modes of the linearization
    (frequency and damping) from a linear-prediction (Prony) fit, and mode 1
    from the logarithmic decrement of the late, single-mode ringing."""
    dt = DT
    fn, zeta = modes(slide, hertz.stiffness(np.zeros(2)))
    lam = 2 * np.pi * fn * (-zeta + 1j * np.sqrt(1 - zeta**2))
    out = free_response(slide, hertz, q0=[1e-8, 0.0], v0=[0.0, 0.0], dt=dt, n_steps=20000)
    x = out["x_p"]

    # Prony, order 4 (two damped modes), over the first 0.15 s
    y = x[:3000] / 1e-8
    X = np.column_stack([y[3 - i:len(y) - 1 - i] for i in range(4)])
    a = np.linalg.lstsq(X, y[4:], rcond=None)[0]
    fit = np.log(np.roots(np.r_[1.0, -a])) / dt
    fit = fit[fit.imag > 0]
    fit = fit[np.argsort(fit.imag)]
    np.testing.assert_allclose(fit.imag, lam.imag, rtol=1e-5)  # damped frequency
    np.testing.assert_allclose(fit.real, lam.real, rtol=1e-4)  # decay rate = -zeta wn

    # log decrement of mode 1 from the peaks after 0.3 s (mode 2 decayed by e^-24)
    t = out["time"]
    j = np.nonzero((x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:]) & (t[1:-1] > 0.3))[0] + 1
    y0, y1, y2 = x[j - 1], x[j], x[j + 1]
    shift = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
    tp, xp = t[j] + shift * dt, y1 - 0.25 * (y0 - y2) * shift
    delta = np.log(xp[0] / xp[-1]) / (xp.size - 1)
    assert xp.size > 40
    assert delta / np.sqrt(4 * np.pi**2 + delta**2) == pytest.approx(zeta[0], rel=1e-4)
    assert 1.0 / np.mean(np.diff(tp)) == pytest.approx(fn[0] * np.sqrt(1 - zeta[0] ** 2), rel=1e-5)


# --------------------------------------------------------------------------- (d)
@pytest.mark.parametrize("force", [150.0, 300.0])
def test_rest_position_equals_static_load_split(slide, hertz, force):
    """Under a constant tool force the motion settles on the closed-form static
    deflection (300 N is past guideway 2's preload loss at about 260 N)."""
    n = 60000  # 3 s: mode 1 decays by e^-34
    out = free_response(slide, hertz, q0=[0.0, 0.0], v0=[0.0, 0.0], dt=DT, n_steps=n,
                        force=np.full(n, force))
    f_joint = slide.load_split(force)
    d = np.array([hertz.deflections(f)[0][0] for f in f_joint])
    q = np.linalg.solve(slide.joint_matrix, d)
    np.testing.assert_allclose(out["q"][-1], q, rtol=1e-6)
    assert out["x_p"][-1] == pytest.approx(slide.tool_vector @ q, rel=1e-6)
    if force > 2**1.5 * hertz.preload * (slide.l1 + slide.l2) / (slide.l1 + slide.l3):
        assert d[1] > hertz.x0  # one ball row of guideway 2 unloaded
    np.testing.assert_allclose(static_state(slide, hertz, force), q, rtol=1e-12)
    # and the general static solver of the SLOP linearizations gives the same rest position
    from pipeline.physics.static import solve_static

    np.testing.assert_allclose(out["q"][-1], solve_static(slide, hertz, [force]).q[0, 0], rtol=1e-6)


# --------------------------------------------------------------------------- (e)
def test_deep_unstable_cut_settles_on_bounded_limit_cycle(slide, hertz):
    """5500 rpm, b = 4.5 mm (linear lobes: b_lim about 0.83 mm): the vibration
    grows, the tool leaves the cut and the motion saturates."""
    short = simulate_cuts(slide, hertz, dt=DT, speeds_rpm=[5500.0], chip_widths=[4.5e-3], **CUT)
    long = simulate_cuts(slide, hertz, dt=DT, speeds_rpm=[5500.0], chip_widths=[4.5e-3],
                         **dict(CUT, groove_depth=2 * DEPTH))
    for out in (short, long):
        for key in ("max_deflection", "amplitude", "chatter_frequency", "a_first", "a_prev"):
            assert np.all(np.isfinite(out[key])), key
        assert out["lost_contact"][0] and not out["stable"][0]
        assert out["amplitude"][0] > 5 * out["a_first"][0]  # it grew
        assert out["amplitude"][0] <= out["max_deflection"][0] < 1e-3  # and stays bounded
        assert out["amplitude"][0] / out["a_prev"][0] == pytest.approx(1.0, abs=0.02)  # saturated
    # twice the revolutions: the same orbit
    assert long["amplitude"][0] == pytest.approx(short["amplitude"][0], rel=0.02)
    assert long["chatter_frequency"][0] == pytest.approx(short["chatter_frequency"][0], abs=1.0)


# --------------------------------------------------------------------------- starts
def test_static_start_rests_without_kick(slide, hertz):
    widths = np.array([0.5e-3, 2.0e-3, 4.0e-3])
    out = simulate_cuts(slide, hertz, dt=DT, speeds_rpm=np.full(3, 4000.0), chip_widths=widths,
                        start="static", kick=0.0, **CUT)
    q = static_state(slide, hertz, U * KS * widths * FEED)
    np.testing.assert_allclose(out["max_deflection"], np.abs(q @ slide.tool_vector), rtol=1e-9)
    assert np.all(out["amplitude"] < 1e-12 * out["max_deflection"])
    assert out["stable"].all() and not out["lost_contact"].any()
    assert np.isnan(out["chatter_frequency"]).all()  # flat signal


def test_static_start_with_kick_linear_boundary(slide, hertz):
    """With linear joints the kicked static start gives the same verdict as the
    step start on both sides of the Tlusty boundary (6000 rpm: b_lim 0.725 mm)."""
    law = LinearJoint(3.0 * hertz.k * np.sqrt(hertz.x0))
    widths = np.array([0.6e-3, 0.65e-3, 0.8e-3, 0.9e-3])
    for start in ("step", "static"):
        out = simulate_cuts(slide, law, dt=DT, speeds_rpm=np.full(4, 6000.0), chip_widths=widths,
                            start=start, kick=1e-7, **CUT)
        np.testing.assert_array_equal(out["stable"], [True, True, False, False])


def test_zero_width_cut_is_flat_and_stable(slide, hertz):
    out = simulate_cuts(slide, hertz, dt=DT, speeds_rpm=[4000.0], chip_widths=[0.0], **CUT)
    assert out["max_deflection"][0] == 0.0 and out["stable"][0] and not out["lost_contact"][0]
    assert np.isnan(out["chatter_frequency"][0])
    assert out["n_steps"][0] == round(DEPTH / FEED * 60.0 / 4000.0 / DT)


def test_a_cut_does_not_depend_on_the_other_cuts_of_the_call(slide, hertz):
    """Each cut's spectrum is zero-padded to its own length: alone or batched with slower
    (longer) cuts, the same cut gives the same outputs."""
    kw = dict(ks=3500e6, direction=0.5, feed=0.04e-3, dt=5e-5, groove_depth=2.4e-3)
    alone = simulate_cuts(slide, hertz, speeds_rpm=[5700.0], chip_widths=[3e-3], **kw)
    mixed = simulate_cuts(slide, hertz, speeds_rpm=[3000.0, 5700.0, 3300.0], chip_widths=[1e-3, 3e-3, 4e-3], **kw)
    for name in ("max_deflection", "amplitude", "chatter_frequency", "stable", "lost_contact"):
        assert mixed[name][1] == alone[name][0], name
