"""Joint laws against the closed forms of docs/model.md section 2."""
import numpy as np
import pytest

from pipeline.physics.joints import HertzJoint, LinearJoint, TabulatedJoint
from pipeline.physics.kernel_laws import evaluate_kernel_law


def test_preload_deflection_and_closed_forms(hertz):
    k, fp = 7.55e9, 140.0
    x0 = (fp / k) ** (2 / 3)
    assert hertz.x0 == pytest.approx(x0, rel=1e-14)
    assert x0 == pytest.approx(7.006e-6, rel=1e-3)  # docs/model.md: about 7.006 um
    # F(x0) is the preload-loss force 2^1.5 Fp: one row carries (2 x0)^1.5, the other nothing
    assert hertz.force(x0) == pytest.approx(2**1.5 * fp, rel=1e-12)
    assert hertz.preload_loss_force == pytest.approx(395.98, rel=1e-4)
    # tangent stiffness at zero deflection 3 k sqrt(x0) (~59.95 N/um), at x0 1/sqrt(2) of it (-29 %)
    assert hertz.stiffness(0.0) == pytest.approx(3 * k * np.sqrt(x0), rel=1e-12)
    assert hertz.stiffness(0.0) == pytest.approx(59.95e6, rel=1e-4)
    assert hertz.stiffness(x0) / hertz.stiffness(0.0) == pytest.approx(1 / np.sqrt(2), rel=1e-12)


def test_stiffness_is_the_derivative_of_force_and_continuous(hertz):
    x0 = hertz.x0
    d = np.linspace(-3 * x0, 3 * x0, 2001)
    h = 1e-12
    numeric = (hertz.force(d + h) - hertz.force(d - h)) / (2 * h)
    np.testing.assert_allclose(hertz.stiffness(d), numeric, rtol=1e-5)
    # continuous force and slope across the preload-loss points +-x0
    for edge in (-x0, x0):
        eps = 1e-15
        assert hertz.force(edge - eps) == pytest.approx(hertz.force(edge + eps), rel=1e-9)
        # the slope is continuous but has a square-root cusp: 1.5 k sqrt(1e-15 m) ~ 360 N/m here
        assert hertz.stiffness(edge - eps) == pytest.approx(hertz.stiffness(edge + eps), rel=2e-5)
    # minimum of the tangent stiffness is at the preload loss: the dip that bends the lobes
    assert d[np.argmin(hertz.stiffness(d[d >= 0])) + np.count_nonzero(d < 0)] == pytest.approx(x0, rel=2e-3)


def test_deflections_invert_force(hertz):
    f = np.array([-500.0, -10.0, 0.0, 100.0, 395.0, 900.0])
    d = np.concatenate(hertz.deflections(f))
    np.testing.assert_allclose(hertz.force(d), f, rtol=1e-10, atol=1e-9)


def test_tabulated_law_reproduces_hertz_from_samples(hertz, tmp_path):
    x0 = hertz.x0
    d = np.linspace(-3 * x0, 3 * x0, 121)
    csv = tmp_path / "hertz.csv"
    np.savetxt(csv, np.c_[d * 1e6, hertz.force(d)], delimiter=",", header="deflection_um,force_N", comments="")
    table = TabulatedJoint.from_csv(csv)
    assert table.monotonic
    dd = np.linspace(-2.9 * x0, 2.9 * x0, 777)
    np.testing.assert_allclose(table.force(dd), hertz.force(dd), rtol=2e-3, atol=0.05)
    # the Hertz slope has a square-root cusp in its derivative at +-x0 (a row unloads), where a
    # piecewise cubic through 0.15 um-spaced samples is a few per cent off; elsewhere it is close
    np.testing.assert_allclose(table.stiffness(dd), hertz.stiffness(dd), rtol=5e-2)
    away = np.abs(np.abs(dd) - x0) > 0.3 * x0
    np.testing.assert_allclose(table.stiffness(dd[away]), hertz.stiffness(dd[away]), rtol=5e-3)
    # linear extrapolation beyond the table with the end slope
    beyond = 4 * x0
    assert table.force(beyond) == pytest.approx(table.force(3 * x0) + table.stiffness(3 * x0) * x0, rel=1e-12)


@pytest.mark.parametrize("header,message", [("x,y", "header"), ("deflection_um,force_N,extra", "header")])
def test_tabulated_bad_header(tmp_path, header, message):
    csv = tmp_path / "bad.csv"
    csv.write_text(header + "\n-1,-1\n0,0\n1,1\n")
    with pytest.raises(ValueError, match=message):
        TabulatedJoint.from_csv(csv)


def test_tabulated_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        TabulatedJoint.from_csv(tmp_path / "nope.csv")


def test_tabulated_needs_zero_force_at_zero_deflection():
    with pytest.raises(ValueError, match="F\\(0\\) must be 0"):
        TabulatedJoint(np.array([-1e-6, 0.0, 1e-6]), np.array([0.0, 10.0, 20.0]))


def nonmonotonic_table():
    """A stiff curve with a local snap-through between about 10 and 16 um."""
    d = np.linspace(-40e-6, 40e-6, 81)
    f = 6e7 * d - 300 * np.exp(-((d - 8e-6) / 2e-6) ** 2)
    f = f - np.interp(0.0, d, f)
    return TabulatedJoint(d, f)


def test_nonmonotonic_table_has_every_root():
    law = nonmonotonic_table()
    assert not law.monotonic
    d = np.linspace(-40e-6, 40e-6, 40001)
    for f in (100.0, 200.0, 240.0, 500.0):
        roots = law.deflections(f)[0]
        # count sign changes of F(d) - f on a dense grid: an independent root count
        s = np.sign(law.force(d) - f)
        assert len(roots) == np.count_nonzero(s[1:] != s[:-1])
        np.testing.assert_allclose(law.force(roots), f, atol=1e-6)


@pytest.mark.parametrize("law", [LinearJoint(6e7), HertzJoint(7.55e9, 140.0), nonmonotonic_table()],
                         ids=["linear", "hertz", "tabulated"])
def test_kernel_description_matches_the_law(law):
    code, params = law.kernel
    for d in np.linspace(-50e-6, 50e-6, 301):
        f, k = evaluate_kernel_law(code, params, d)
        assert f == pytest.approx(float(law.force(d)), rel=1e-9, abs=1e-9)
        assert k == pytest.approx(float(law.stiffness(d)), rel=1e-9, abs=1e-6)


class _Kernel:
    """A law known only by its kernel description (what a new law class would give)."""

    def __init__(self, code, params):
        self.kernel = (code, np.asarray(params, dtype=float))


@pytest.mark.parametrize("params, message", [
    ([2, 0.0, 1.0, 1.0, *[0.0] * 8], "strictly increasing"),       # x_1 == x_2: an empty interval
    ([2, 0.0, 2.0, 1.0, *[0.0] * 8], "strictly increasing"),       # decreasing breaks
    ([2, 0.0, 1.0, 2.0, *[0.0] * 7], r"\[n, n \+ 1 breaks"),       # a coefficient missing
    ([1.5, 0.0, 1.0, *[0.0] * 4], r"\[n, n \+ 1 breaks"),          # n not an integer
    ([0, 0.0], r"\[n, n \+ 1 breaks"),                             # no piece
])
def test_piecewise_cubic_kernel_parameters_are_checked_for_both_engines(slide, params, message):
    """law_args (the one door of both time-domain engines) refuses a piecewise
    cubic whose breaks do not increase or whose size is not 5 n + 2, before
    any work: the lane engine's window of three intervals needs increasing
    bounds, and a misread table must not give a plausible number."""
    from pipeline.physics.cut import simulate_cuts
    from pipeline.physics.kernel_laws import PPOLY, law_args

    law = _Kernel(PPOLY, params)
    with pytest.raises(ValueError, match=message):
        law_args(law)
    for engine in ("scalar", "lanes"):
        with pytest.raises(ValueError, match=message):
            simulate_cuts(slide, law, speeds_rpm=[3000.0], chip_widths=[1e-3], ks=3500e6, direction=0.5,
                          feed=4e-5, dt=5e-5, groove_depth=2.4e-3, engine=engine)
    # the tabulated joint's own description passes
    law_args(nonmonotonic_table())
