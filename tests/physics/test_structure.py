"""Slide model: modes from the eigenproblem vs receptance peaks, the numbers of docs/model.md section 3."""
import numpy as np
import pytest
from scipy.linalg import eigh
from scipy.signal import find_peaks

from pipeline.physics.structure import Slide, modes, receptance


def test_unloaded_modes_match_spec(slide, hertz):
    k0 = np.full(2, hertz.stiffness(0.0))
    fn, zeta = modes(slide, k0)
    # docs/model.md section 3: about 76 Hz and 203 Hz, 2.4 % and 6.4 % of critical damping
    np.testing.assert_allclose(fn, [76.2, 202.9], rtol=2e-3)
    np.testing.assert_allclose(zeta, [0.024, 0.064], rtol=2e-2)


def test_undamped_frequencies_match_generalized_eigenproblem(slide):
    k = np.array([5.1e7, 4.4e7])
    undamped = Slide(slide.mass, slide.inertia, slide.l1, slide.l2, slide.l3, 0.0, 0.0)
    w2 = eigh(slide.stiffness_matrix(k), slide.mass_matrix, eigvals_only=True)
    fn, zeta = modes(undamped, k)
    np.testing.assert_allclose(fn, np.sqrt(w2) / (2 * np.pi), rtol=1e-10)
    np.testing.assert_allclose(zeta, 0.0, atol=1e-12)


def test_receptance_peaks_at_the_natural_frequencies(slide):
    """Light damping: |G_xx| peaks within 0.05 % of the eigenproblem's frequencies."""
    k = np.array([5.9e7, 4.2e7])
    light = Slide(slide.mass, slide.inertia, slide.l1, slide.l2, slide.l3, 20.0, 20.0)
    w2 = eigh(light.stiffness_matrix(k), light.mass_matrix, eigvals_only=True)
    f = np.linspace(10, 400, 400001)
    mag = np.abs(receptance(light, k, 2 * np.pi * f))
    peaks, _ = find_peaks(mag)
    top = np.sort(f[peaks[np.argsort(mag[peaks])[-2:]]])
    np.testing.assert_allclose(top, np.sqrt(w2) / (2 * np.pi), rtol=5e-4)


def test_receptance_static_limit_is_the_static_compliance(slide):
    k = np.array([6e7, 6e7])
    g0 = receptance(slide, k, np.array([0.0]))[0]
    p = slide.tool_vector
    assert g0.real == pytest.approx(p @ np.linalg.solve(slide.stiffness_matrix(k), p), rel=1e-12)
    assert g0.imag == 0.0


def test_receptance_vectorizes_over_loads(slide):
    k = np.array([[6e7, 6e7], [5e7, 4e7], [3e7, 7e7]])
    w = 2 * np.pi * np.array([50.0, 80.0, 200.0])
    g = receptance(slide, k, w)
    assert g.shape == (3, 3)
    for i in range(3):
        np.testing.assert_allclose(g[i], receptance(slide, k[i], w), rtol=1e-14)
        dyn = slide.stiffness_matrix(k[i]) - w[1] ** 2 * slide.mass_matrix + 1j * w[1] * slide.damping_matrix
        p = slide.tool_vector
        assert g[i, 1] == pytest.approx(p @ np.linalg.solve(dyn, p), rel=1e-12)


def test_loaded_modes_match_spec(slide, hertz):
    """docs/model.md section 3: the first mode is lowest at guideway 2's preload loss (67.33 Hz,
    2.78 %, at 2^1.5 Fp (l1 + l2) / (l1 + l3) = 260.2 N), 67.90 Hz at 260 N just below it, 69.7 Hz
    at 350 N; section 5: the unconditional limit 0.588 mm at 260.5 N."""
    from pipeline.physics.lobes import unconditional_limit
    from pipeline.physics.static import solve_static

    loss = hertz.preload_loss_force * (slide.l1 + slide.l2) / (slide.l1 + slide.l3)
    sol = solve_static(slide, hertz, np.array([loss, 260.0, 350.0, 260.5]))
    fn, zeta = modes(slide, sol.stiffness[0])
    np.testing.assert_allclose(sol.deflection[0, 0, 1], hertz.x0, rtol=1e-9)
    np.testing.assert_allclose(fn[:3, 0], [67.33, 67.90, 69.70], atol=0.005)
    np.testing.assert_allclose(zeta[:2, 0], [0.0278, 0.0275], atol=5e-5)
    f = 20 + 0.125 * np.arange(4641)
    b_min = unconditional_limit(0.5 * receptance(slide, sol.stiffness[0, 3], 2 * np.pi * f), 3500e6)
    assert b_min * 1e3 == pytest.approx(0.588, abs=5e-4)


@pytest.mark.parametrize("alpha", [0.004, 0.012])
def test_overdamped_modes_against_proportional_damping(slide, alpha):
    """Joint dampers b = alpha k make B = alpha K (proportional damping): the
    modes keep the undamped shapes and frequencies w_i, and zeta_i = alpha w_i / 2
    exactly. alpha = 0.004 s leaves mode 1 underdamped and makes mode 2
    overdamped (one conjugate pair and two real eigenvalues); 0.012 s makes
    both overdamped (four real eigenvalues, paired by their shapes). Before,
    one real eigenvalue alone stood for an overdamped mode (zeta = 1)."""
    k = np.array([5.1e7, 4.4e7])
    damped = Slide(slide.mass, slide.inertia, slide.l1, slide.l2, slide.l3, alpha * k[0], alpha * k[1])
    w = np.sqrt(eigh(damped.stiffness_matrix(k), damped.mass_matrix, eigvals_only=True))
    fn, zeta = modes(damped, k)
    np.testing.assert_allclose(fn, w / (2 * np.pi), rtol=1e-9)
    np.testing.assert_allclose(zeta, alpha * w / 2, rtol=1e-9)
    assert (zeta > 1).sum() == (1 if alpha < 0.01 else 2)


def test_mode_invariants_with_nonproportional_overdamping(slide):
    """Whatever the pairing: prod wn^2 = det(M^-1 K), sum 2 zeta wn = trace(M^-1 B)."""
    k = np.array([[5.1e7, 4.4e7], [3e7, 6e7]])
    heavy = Slide(slide.mass, slide.inertia, slide.l1, slide.l2, slide.l3, 9e5, 2e5)
    fn, zeta = modes(heavy, k)
    assert fn.shape == zeta.shape == (2, 2)
    wn = 2 * np.pi * fn
    m_inv = np.linalg.inv(heavy.mass_matrix)
    for r in range(2):
        np.testing.assert_allclose(np.prod(wn[r] ** 2), np.linalg.det(m_inv @ heavy.stiffness_matrix(k[r])),
                                   rtol=1e-9)
        np.testing.assert_allclose(np.sum(2 * zeta[r] * wn[r]), np.trace(m_inv @ heavy.damping_matrix), rtol=1e-9)
    assert (zeta > 1).any()
