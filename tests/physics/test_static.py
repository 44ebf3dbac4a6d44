"""General static solver vs the closed-form load split (docs/model.md sections 3 and 6)."""
import numpy as np
import pytest

from pipeline.physics.joints import LinearJoint, TabulatedJoint
from pipeline.physics.static import solve_static

from .test_joints import nonmonotonic_table


def test_load_split_closed_form(slide):
    f1, f2 = slide.load_split(100.0)
    assert f1 == pytest.approx(-52.17, rel=1e-3)  # docs/model.md: F1 = -0.522 F
    assert f2 == pytest.approx(152.17, rel=1e-3)  # docs/model.md: F2 = 1.522 F
    # guideway 2 reaches the preload-loss force 2^1.5 * 140 N at a tool force of about 260 N
    assert 2**1.5 * 140 / (f2 / 100.0) == pytest.approx(260.2, rel=1e-3)


def test_general_solver_agrees_with_closed_form_split(slide, hertz):
    loads = np.arange(0.0, 1400.0, 2.5)
    sol = solve_static(slide, hertz, loads)
    assert sol.n_branch == 1
    np.testing.assert_allclose(sol.joint_force[0], slide.load_split(loads), rtol=1e-9, atol=1e-7)
    expected = np.stack([np.concatenate(hertz.deflections(f)) for f in slide.load_split(loads).T], axis=-1)
    np.testing.assert_allclose(sol.deflection[0], expected, rtol=1e-8, atol=1e-15)
    np.testing.assert_allclose(sol.stiffness[0], hertz.stiffness(expected), rtol=1e-8)
    # equilibrium of the rigid body: sum of forces and moments
    q = sol.q[0]
    assert np.allclose(sol.joint_force[0].sum(axis=1), loads, rtol=1e-9)
    assert np.allclose(-slide.l1 * sol.joint_force[0][:, 0] + slide.l2 * sol.joint_force[0][:, 1],
                       slide.l3 * loads, rtol=1e-9, atol=1e-9)
    assert q.shape == (loads.size, 2)


def test_linear_law_gives_the_linear_solution(slide):
    law = LinearJoint(6e7)
    loads = np.array([0.0, 10.0, 500.0])
    sol = solve_static(slide, law, loads)
    k = slide.stiffness_matrix(np.array([6e7, 6e7]))
    expected = np.linalg.solve(k, np.outer(slide.tool_vector, loads)).T
    np.testing.assert_allclose(sol.q[0], expected, rtol=1e-12)


def test_coarse_wide_table_gives_the_linear_solution(slide):
    """A table whose values dwarf the load (a linear law sampled at 5 points over +-1 m:
    3e7 N at the origin of the interval [-0.5 m, 0)): the residual's floor, eps times those
    values, lies above the path's tolerance, where the continuation stalled and refused
    ("did not reach the load"). It stops at that floor now, and the equilibria are the
    linear law's, from the closed-form split."""
    k = 6e7
    d = np.linspace(-1.0, 1.0, 5)
    law = TabulatedJoint(d, k * d)
    loads = np.array([0.0, 10.0, 35.0])
    sol = solve_static(slide, law, loads)
    assert sol.n_branch == 1
    split = slide.load_split(loads)
    np.testing.assert_allclose(sol.joint_force[0], split, rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(sol.deflection[0], split / k, rtol=1e-9, atol=1e-16)


def test_nonmonotonic_law_yields_every_stable_branch(slide):
    law = nonmonotonic_table()
    loads = np.arange(0.0, 500.0, 1.0)
    sol = solve_static(slide, law, loads)
    assert sol.n_branch >= 2
    # independent count: the slide is determinate, so every equilibrium is a pair of roots of the
    # law at the split forces; stable when both slopes are positive
    expected = []
    for f1, f2 in slide.load_split(loads):
        r1 = [d for d in law.deflections(f1)[0] if law.stiffness(d) > 0]
        r2 = [d for d in law.deflections(f2)[0] if law.stiffness(d) > 0]
        expected.append(len(r1) * len(r2))
    found = np.count_nonzero(~np.isnan(sol.q[..., 0]), axis=0)
    np.testing.assert_array_equal(found, expected)
    assert max(expected) >= 2
    # only statically stable solutions are kept
    k = sol.stiffness[~np.isnan(sol.stiffness)]
    assert np.all(k > 0)
    # every returned solution is an equilibrium at its load
    ok = ~np.isnan(sol.joint_force[..., 0])
    np.testing.assert_allclose(sol.joint_force[ok], np.broadcast_to(slide.load_split(loads), sol.joint_force.shape)[ok],
                               rtol=1e-8, atol=1e-6)


def test_bad_loads(slide, hertz):
    with pytest.raises(ValueError, match=">= 0"):
        solve_static(slide, hertz, [-1.0])
    with pytest.raises(ValueError, match="non-empty"):
        solve_static(slide, hertz, [])


def test_a_tool_at_the_centre_of_stiffness_is_solved(hertz):
    """With the tool where its force leaves x at rest in the linear response (l3 = (l1^2 + l2^2) /
    (l2 - l1) for equal joints: guideway 2 far from the centre of gravity, the tool beyond it),
    the continuation scaled x by 1e-30 and never reached the load ('did not reach the load in
    20000 steps'), down to within 1 um of that tool position; it agrees with the closed form."""
    from pipeline.physics.structure import Slide

    l1, l2 = 0.02, 0.21
    for l3 in ((l1**2 + l2**2) / (l2 - l1), (l1**2 + l2**2) / (l2 - l1) + 1e-6):
        slide = Slide(mass=85.0, inertia=6.0, l1=l1, l2=l2, l3=l3, b1=6e3, b2=6e3)
        loads = np.linspace(0.0, 400.0, 41)
        sol = solve_static(slide, hertz, loads)
        np.testing.assert_allclose(sol.joint_force[0], slide.load_split(loads), rtol=1e-9, atol=1e-7)
