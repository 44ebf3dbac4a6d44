"""SLOP synthesis on synthetic surfaces: interpolation in load, islands, b_crit."""
import numpy as np
import pytest

from pipeline.physics.slop import stability_map, surface_at_loads


def test_islands_are_kept_and_b_crit_is_the_smallest_unstable_width():
    chip = np.array([1.0, 2.0, 3.0, 4.0])
    # one speed column; b_lim seen by each chip width (at its own load): 1 and 2 mm stable,
    # 3 mm unstable, 4 mm stable again (an island above the boundary)
    b_at = np.array([[[5.0], [5.0], [2.5], [4.5]]])
    f_at = np.full_like(b_at, 100.0)
    stable, freq, b_crit = stability_map(chip, b_at, f_at)
    np.testing.assert_array_equal(stable[:, 0], [True, True, False, True])
    assert b_crit[0] == 3.0
    assert np.isnan(freq[0, 0]) and freq[2, 0] == 100.0


def test_every_branch_must_be_stable():
    chip = np.array([1.0, 2.0])
    b_at = np.array([[[3.0], [3.0]], [[np.nan], [1.5]]])  # branch 1 exists only at the 2nd load
    f_at = np.array([[[80.0], [80.0]], [[np.nan], [90.0]]])
    stable, freq, b_crit = stability_map(chip, b_at, f_at)
    np.testing.assert_array_equal(stable[:, 0], [True, False])
    assert freq[1, 0] == 90.0  # the critical branch's frequency


def test_no_unstable_width_gives_nan_b_crit():
    stable, _, b_crit = stability_map(np.array([1.0]), np.array([[[np.inf]]]), np.array([[[np.nan]]]))
    assert stable.all() and np.isnan(b_crit[0])


def test_surface_interpolates_inverse_b_lim_linearly_in_load():
    loads = np.array([0.0, 10.0])
    b = np.array([[[1.0, np.inf], [2.0, 4.0]]])  # (branch, load, speed)
    f = np.array([[[80.0, np.nan], [90.0, 95.0]]])
    b_at, f_at = surface_at_loads(b, f, loads, [2.5, 7.5])
    # 1/b: 1 -> 0.5 (speed 0), 0 -> 0.25 (speed 1)
    np.testing.assert_allclose(1 / b_at[0, :, 0], [1 - 0.25 * 0.5, 1 - 0.75 * 0.5])
    np.testing.assert_allclose(1 / b_at[0, :, 1], [0.25 * 0.25, 0.75 * 0.25])
    np.testing.assert_array_equal(f_at[0, :, 0], [80.0, 90.0])
    assert f_at[0, 0, 1] == 95.0  # NaN at the nearer load: the other load's frequency
    with pytest.raises(ValueError, match="outside the cached range"):
        surface_at_loads(b, f, loads, [11.0])
