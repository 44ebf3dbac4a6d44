"""The lane engine (pipeline.physics.lanes) against the scalar engine
(simulate_cuts(..., engine="scalar")): every output of every cut bit-identical."""
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.physics.joints import HertzJoint, LinearJoint, TabulatedJoint
from functools import partial

from pipeline.physics import cut, lanes
from pipeline.physics.cut import CUT_OUTPUTS
from pipeline.physics.kernel_laws import PPOLY, PPOLY_BISECT, PPOLY_STAY
from pipeline.physics.lanes import LANES

simulate_cuts = partial(cut.simulate_cuts, engine="scalar")
simulate_cuts_lanes = partial(cut.simulate_cuts, engine="lanes")

KS = 3500e6  # N/m^2
U = math.sin(math.radians(30.0))
DEPTH = 2.4e-3  # m
DT = 1e-4  # s (coarser than the paper's 5e-5: fast, still >= 100 steps per revolution)


def _subgrid():
    """A few hundred cuts of the paper grid: 8 of its speeds x every 3rd width."""
    speeds = np.round(3000.0 + 30.0 * np.array([0, 9, 23, 40, 57, 71, 88, 100]), 10)
    widths = np.round(0.5 + 0.05 * np.arange(0, 91, 3), 10) * 1e-3
    ss, bb = np.meshgrid(speeds, widths)
    return ss.ravel(), bb.ravel()


def _args(speeds, widths, feed_mm, start, **kw):
    return dict(ks=KS, direction=U, feed=feed_mm * 1e-3, speeds_rpm=speeds, chip_widths=widths,
                dt=DT, groove_depth=DEPTH, start=start, **kw)


def _assert_identical(ref, out):
    assert set(out) == set(ref) == set(CUT_OUTPUTS)
    for k in ref:
        a, b = ref[k], out[k]
        assert b.dtype == a.dtype and b.shape == a.shape, k
        if not np.array_equal(b, a, equal_nan=True):
            same = (a == b) | (np.isnan(a) & np.isnan(b)) if a.dtype.kind == "f" else a == b
            raise AssertionError(f"{k}: {np.sum(~same)} of {a.size} cuts differ")


@pytest.fixture(scope="module")
def table_law(tmp_path_factory):
    """The Hertz law tabulated at 41 points over +-20 um, through a CSV file."""
    hz = HertzJoint(k=7.55e9, preload=140.0)
    d = np.linspace(-20e-6, 20e-6, 41)
    path = tmp_path_factory.mktemp("law") / "hertz_table.csv"
    np.savetxt(path, np.c_[d * 1e6, hz.force(d)], delimiter=",", header="deflection_um,force_N",
               comments="", fmt="%.10g")
    return TabulatedJoint.from_csv(path)


@pytest.mark.parametrize("feed_mm", [0.04, 0.16])
@pytest.mark.parametrize("start", ["step", "static"])
def test_hertz_bit_identical(slide, hertz, feed_mm, start):
    speeds, widths = _subgrid()
    args = _args(speeds, widths, feed_mm, start)
    ref = simulate_cuts(slide, hertz, **args)
    out = simulate_cuts_lanes(slide, hertz, **args)
    _assert_identical(ref, out)
    # the subgrid exercises both verdicts, lost contact and flat spectra
    assert 0 < ref["stable"].sum() < ref["stable"].size
    assert ref["lost_contact"].any() or start == "static"


def _block_steps(slide, law, args):
    """Block steps of a run: 2 per step of each group of LANES cuts (grouped as
    run_lanes groups them, by delay), each group running to its longest cut."""
    prob = cut.prepare(slide, law, **args)
    order = np.argsort(prob.delays, kind="stable")
    return 2 * sum(int(prob.nsteps[order[g:g + LANES]].max()) for g in range(0, order.size, LANES))


def _has_avx512():
    """Whether numba compiles the kernels with AVX-512 on this machine."""
    from pipeline.physics import jit
    from pipeline.physics.window import has_avx512

    jit.materialize()
    from numba.core.registry import cpu_target
    return has_avx512(cpu_target.target_context.codegen())


def _tallied(slide, law, args):
    tally = np.zeros(len(lanes.TALLY), dtype=np.int64)
    out = simulate_cuts_lanes(slide, law, tally=tally, **args)
    return out, dict(zip(lanes.TALLY, tally.tolist()))


@pytest.mark.parametrize("start", ["step", "static"])
def test_tabulated_bit_identical(slide, table_law, start):
    """Bit-identical, and both of the lane engine's forms of the step are
    taken: every block step is a fast step or a window step, some of each."""
    speeds, widths = _subgrid()
    args = _args(speeds, widths, 0.04, start)
    out, tally = _tallied(slide, table_law, args)
    _assert_identical(simulate_cuts(slide, table_law, **args), out)
    assert tally["fast"] + tally["window"] == _block_steps(slide, table_law, args)
    assert 0 < tally["missed"] <= tally["window"]
    assert tally["fast"] > 0.2 * (tally["fast"] + tally["window"])  # 56 % / 78 % on bench_kernel's slice
    if _has_avx512():  # window steps as vector code (window.window_step) and by the lane loops
        assert 0.5 * tally["window"] < tally["vector"] < tally["window"]  # 88 % / 85 % on bench_kernel's slice
    else:
        assert tally["vector"] == 0


def test_fine_table_falls_back_to_bisection(slide):
    """A table with breaks 0.1 um apart: deflections cross several breaks in
    one stage, those lanes redo the step by bisection, and still match."""
    hz = HertzJoint(k=7.55e9, preload=140.0)
    d = np.linspace(-20e-6, 20e-6, 401)
    law = TabulatedJoint(d, hz.force(d))
    speeds = np.repeat([3000.0, 4470.0], 24)
    widths = np.tile(np.linspace(1e-3, 5e-3, 24), 2)
    args = _args(speeds, widths, 0.16, "step")
    out, tally = _tallied(slide, law, args)
    _assert_identical(simulate_cuts(slide, law, **args), out)
    assert 0 < tally["redone"] <= lanes.BLOCK * tally["window"]  # lanes, only in window steps
    assert tally["fast"] + tally["window"] == _block_steps(slide, law, args)


def test_the_tally_counts_the_tabulated_law_only(slide, hertz):
    """The other laws have no fast and window steps: their tally stays zero,
    and a run adds to a tally rather than overwriting it."""
    speeds, widths = _subgrid()
    args = _args(speeds[:20], widths[:20], 0.04, "step")
    _, tally = _tallied(slide, hertz, args)
    assert set(tally.values()) == {0}
    hz = HertzJoint(k=7.55e9, preload=140.0)
    d = np.linspace(-20e-6, 20e-6, 41)
    law = TabulatedJoint(d, hz.force(d))
    counts = np.zeros(len(lanes.TALLY), dtype=np.int64)
    simulate_cuts_lanes(slide, law, tally=counts, **args)
    once = counts.copy()
    simulate_cuts_lanes(slide, law, tally=counts, **args)
    assert once.sum() > 0 and np.array_equal(counts, 2 * once)


def test_the_tally_adds_over_the_compiled_calls(slide, monkeypatch):
    """run_lanes calls the kernel once per _PER_CALL groups: with one group per
    call the counts are the same as with all groups in one call."""
    hz = HertzJoint(k=7.55e9, preload=140.0)
    d = np.linspace(-20e-6, 20e-6, 41)
    law = TabulatedJoint(d, hz.force(d))
    speeds, widths = _subgrid()
    args = _args(speeds[::3], widths[::3], 0.04, "step")  # 83 cuts: 6 groups
    _, whole = _tallied(slide, law, args)
    monkeypatch.setattr(lanes, "_PER_CALL", 1)
    _, apart = _tallied(slide, law, args)
    assert whole == apart and whole["fast"] + whole["window"] == _block_steps(slide, law, args)


@pytest.mark.parametrize("kw, match", [
    (dict(tally=np.zeros(len(lanes.TALLY))), r"tally: .*not ndarray float64"),
    (dict(tally=np.zeros(3, dtype=np.int64)), r"tally: .*not ndarray int64 \(3,\)"),
    (dict(tally=[0] * len(lanes.TALLY)), r"tally: .*not list$"),
    (dict(tally=np.broadcast_to(np.zeros(1, dtype=np.int64), (len(lanes.TALLY),))),
     rf"tally: .*not ndarray int64 \({len(lanes.TALLY)},\) read-only$"),
    (dict(engine="scalar", tally=np.zeros(len(lanes.TALLY), dtype=np.int64)), "tally: only the lane engine"),
    (dict(engine="scalar", early_stop=True), "early_stop: only the lane engine"),
    (dict(engine="gpu"), "engine='gpu': allowed are 'lanes', 'scalar'"),
])
def test_bad_engine_options_are_refused_before_the_work(slide, hertz, monkeypatch, kw, match):
    def no_work(*a, **k):
        raise AssertionError("prepare ran before the engine options were checked")

    monkeypatch.setattr(cut, "prepare", no_work)
    with pytest.raises(ValueError, match=match):
        cut.simulate_cuts(slide, hertz, **kw, **_args([4000.0], [1e-3], 0.04, "step"))


def _window_probe():
    """An njit caller of the lane engine's piecewise-cubic helpers (they have
    no Python entry points): the windows ``window.window_rows`` writes for 8
    lanes of the kept intervals ``los`` and deflection rates ``rates`` (joint
    1; joint 2 the same intervals, the opposite rates), each lane's 2 x 17
    values as ``lanes._window_of`` reads them; and PPOLY on lane k's window
    of joint 1 at d beside PPOLY_BISECT at d, each as (force, interval, lb,
    ub, verified, cf)."""
    from numba import njit

    from pipeline.physics.kernel_laws import NO_WINDOW, lane_force
    from pipeline.physics import window as wi  # an intrinsic is typed as a module's attribute, not a closure's
    from pipeline.physics.lanes import _LO1, _LO2, _NROWS, _V1, _V2, _window_of

    # st[4:8] = (1, 0, 0, -1): joint 1's rate is v1, joint 2's -v2
    st = (0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0)

    @njit(cache=False)
    def windows(tab, cols, pc, los, rates):
        S = np.zeros(_NROWS * LANES)
        for k in range(8):
            S[_LO1 * LANES + k] = los[k]
            S[_LO2 * LANES + k] = los[k]
            S[_V1 * LANES + k] = rates[k]
            S[_V2 * LANES + k] = rates[k]
        wi.window_rows(st, cols, S, float(pc[0]) - 2.0, LANES, 0)
        return [(_window_of(S, k, 0), _window_of(S, k, 1)) for k in range(8)]

    @njit(cache=False)
    def probe(tab, cols, pc, los, rates, k, d):
        win = windows(tab, cols, pc, los, rates)[k][0]
        lo = int(los[k])
        o = 8 * (lo + 1)
        cf = (tab[o + 2], tab[o + 3], tab[o + 4], tab[o + 5], tab[o + 6])
        return (lane_force(PPOLY, 0.0, 0.0, tab, pc, d, lo, 0.0, 0.0, cf, win),
                lane_force(PPOLY_BISECT, 0.0, 0.0, tab, pc, d, 0, 0.0, 0.0, cf, NO_WINDOW))
    return windows, probe


def _table(n, seed=7):
    """lane_table and columns of a table of n unequal pieces."""
    from pipeline.physics.kernel_laws import lane_table
    from pipeline.physics.window import columns

    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.uniform(0.25, 2.5, n + 1)) * 1e-6
    x -= x[n // 2]
    coef = rng.normal(size=(n, 4)) * np.array([1e15, 1e9, 1e7, 1.0])
    tab, pc = lane_table(PPOLY, np.concatenate([[n], x, coef.ravel()]))
    return x, tab, columns(tab), pc


@pytest.mark.parametrize("n", [1, 2, 5])
def test_the_window_gives_the_bisection_interval_or_refuses(n):
    """window.window_rows / kernel_laws.lane_force(PPOLY): on tables of 1, 2
    and 5 unequal pieces, from every kept interval lo = -1..n in both
    directions and at deflections on and between all breaks, beyond both
    ends, +-inf and NaN. Where d lies in one of the window's three intervals
    (lo and the next two in the direction of the rate, shifted inwards at
    the ends of the table) the step is verified and gives bisection's force
    bit for bit, with that interval's bounds and coefficients; anywhere else
    it refuses (and the kernel redoes the step by bisection)."""
    x, tab, cols, pc = _table(n)
    rows = tab.reshape(n + 2, 8)
    _, probe = _window_probe()
    mids = (x[:-1] + x[1:]) / 2
    ds = np.concatenate([x, mids, np.nextafter(x, -np.inf), [-9e-4, 9e-4, -np.inf, np.inf, np.nan, 0.0]])
    verified = refused = 0
    for lo in range(-1, n + 1):
        for rate in (1.0, -1.0, 0.0):
            base = min(max(lo if rate >= 0.0 else lo - 2, -1), n - 2)  # three consecutive intervals, lo among them
            window = {base, base + 1, base + 2}
            assert lo in window
            los = np.full(8, float(lo))
            rates = np.full(8, rate)
            for d in ds:
                (f, i, lb, ub, ok, cf), (fb, ib, lbb, ubb, _, cfb) = probe(tab, cols, pc, los, rates, 3, d)
                inside = [r for r in range(-1, n + 1) if rows[r + 1, 0] <= d < rows[r + 1, 1] and d > -np.inf]
                if inside and inside[0] in window:
                    r = inside[0]
                    assert ok, (lo, rate, d)
                    assert (i, lb, ub) == (r, rows[r + 1, 0], rows[r + 1, 1]), (lo, rate, d)
                    assert np.float64(f).tobytes() == np.float64(fb).tobytes(), (lo, rate, d, f, fb)
                    assert cf == tuple(rows[r + 1, 2:7]), (lo, rate, d)
                    verified += 1
                else:
                    assert not ok, (lo, rate, d, i)
                    refused += 1
    assert verified > 10 * n and refused > 10 * n  # both outcomes exercised


@pytest.mark.parametrize("n, spread", [(5, 6), (40, 6), (40, 41), (100, 6), (100, 101)])
def test_the_window_rows_are_the_tables_values(n, spread):
    """window.window_rows writes, for every lane and joint, its window's first
    interval, the 4 bounds and the 12 coefficients of the table's three
    rows from it, bit for bit, whichever way it looks them up: 8 lanes whose
    kept intervals lie within ``spread`` consecutive intervals (a few: the
    16 rows from the lowest; far apart in a table of up to 64 rows: the
    permutes of the whole table; in a longer one: loads), in random
    directions, the ends of the table included."""
    x, tab, cols, pc = _table(n, seed=n + spread)
    rows = tab.reshape(n + 2, 8)
    windows, _ = _window_probe()
    rng = np.random.default_rng(spread)
    for trial in range(40):
        lo0 = rng.integers(-1, n + 2 - min(spread, n + 1))
        los = (lo0 + rng.integers(0, min(spread, n + 2), 8)).astype(float)
        los[trial % 8] = [-1, n, lo0][trial % 3]  # the ends of the table
        rates = rng.choice([-1.0, 0.0, 1.0], 8)
        got = windows(tab, cols, pc, los, rates)
        for k in range(8):
            for jt, rate in enumerate((rates[k], -rates[k])):
                lo = int(los[k])
                i = min(max(lo if rate >= 0.0 else lo - 2, -1), n - 2)
                want = ([rows[i + 1, 0], rows[i + 2, 0], rows[i + 3, 0], rows[i + 3, 1]]
                        + [rows[i + 1 + r, c] for r in range(3) for c in (2, 3, 4, 5)] + [float(i)])
                assert np.array(got[k][jt]).tobytes() == np.array(want).tobytes(), (trial, k, jt, lo, rate)


@pytest.mark.parametrize("spread_um, vector, edge", [(3.0, True, False), (20.0, True, False), (46.0, False, False),
                                                     ((3.0, 46.0), False, False), ((20.0, 46.0), False, False),
                                                     (3.0, True, True)])
def test_the_vector_window_step_is_the_lane_loops_step(slide, table_law, spread_um, vector, edge):
    """window.window_step against the lane loops' window step (window_rows,
    then lanes._advance per lane): 8 lanes with random states whose joint
    deflections spread over ``spread_um`` of the 1 um table: within 16 rows
    (one permute per value) and within 32 (two and a select) the vector step
    runs and writes every row the lane loops write bit for bit (the new
    state, the delayed surfaces, the intervals, their bounds and
    coefficients, the verdict of the window); farther apart (for either
    joint; ``spread_um`` per joint where it is a pair) it leaves the step to
    the lane loops, and has written each lane's windows to the rows they
    read as ``window_rows`` writes them (not checked by the engines'
    comparisons: a wrong window fails its bracket and the step is redone
    by bisection, bit-identical). ``edge``: the lanes at the table's lower
    end, where the left extension's origin is its upper bound, not its
    lower one (-inf), and lanes 0..3 with a deflection of -inf, NaN, a NaN
    rate and an overflow (NaN fails every comparison: the window refuses)."""
    from numba import njit

    from pipeline.physics import lanes as ln, window as wi
    from pipeline.physics.kernel_laws import lane_table

    if not _has_avx512():
        pytest.skip("the vector step needs AVX-512 (without it window_step always leaves the step to the loops)")
    prob = cut.prepare(slide, table_law, **_args([4000.0], [2e-3], 0.04, "step"))
    tab, pc = lane_table(prob.code, prob.lp)
    cols = wi.columns(tab)
    L = LANES
    kept = [ln._N1, ln._N2, ln._N3, ln._N4, ln._RDB, ln._RDC, ln._LO1, ln._XL1, ln._XH1, ln._LO2, ln._XL2,
            ln._XH2, ln._OK] + list(range(ln._CF1, ln._CF1 + 5)) + list(range(ln._CF2, ln._CF2 + 5))

    @njit(cache=False)
    def both(st, k0, k1, tab, cols, pc, h0, dt, S, R):
        last = float(pc[0]) - 2.0
        S2 = S.copy()
        stepped = wi.window_step(st, cols, S, R, h0, dt, last, (0, L, 2 * L, 3 * L, 4 * L), L, 0)
        wi.window_rows(st, cols, S2, last, L, 0)
        for l in range(8):
            win = (ln._window_of(S2, l, 0), ln._window_of(S2, l, 1))
            q1, q2, v1, v2, rdb, rdc, j = ln._advance(st, PPOLY, k0, k1, tab, pc, h0, dt, S2, R, l,
                                                      0, L, 2 * L, 3 * L, 4 * L, win)
            ln._keep(S2, l, q1, q2, v1, v2)
            S2[ln._RDB * L + l] = rdb
            S2[ln._RDC * L + l] = rdc
            ln._store_j(S2, l, j)
        return stepped, S, S2

    st = np.array(prob.st)
    A = st[4:8].reshape(2, 2)
    half = np.asarray(spread_um) / 2  # per joint, or both
    rng = np.random.default_rng(int(np.sum(spread_um)))
    x = tab.reshape(-1, 8)[1:-1, 0]  # the table's breaks
    ok_lanes = 0
    for trial in range(20):
        S = np.zeros(ln._NROWS * L)
        d = rng.uniform(-half, half, (8, 2)) * 1e-6 + (rng.uniform(-2e-6, 2e-6) if not edge else x[0] + 0.5e-6)
        if np.ndim(spread_um):  # joint 2's windows far apart: lanes 0 and 1 beyond the two ends of the table
            d[:2, 1] = np.array([-half[1], half[1]]) * 1e-6
        q = np.linalg.solve(A, d.T).T  # the state whose joint deflections are d
        for row, v in ((ln._Q1, q[:, 0]), (ln._Q2, q[:, 1]), (ln._V1, rng.normal(0, 1e-3, 8)),
                       (ln._V2, rng.normal(0, 1e-3, 8)), (ln._GAIN, rng.uniform(0, 1e7, 8)),
                       (ln._RD, rng.normal(0, 1e-6, 8)), (ln._SH, rng.integers(0, 2, 8))):
            S[row * L:row * L + 8] = v
        for row in (ln._WB0, ln._WB1, ln._WB2, ln._WB3, ln._WC0, ln._WC1, ln._WC2, ln._WC3):
            S[row * L:row * L + 8] = rng.uniform(-0.2, 1.0, 8)
        for jt, row in enumerate((ln._LO1, ln._LO2)):  # the kept intervals: those of d, or one off
            S[row * L:row * L + 8] = np.clip(np.searchsorted(x, d[:, jt], side="right") - 1 + rng.integers(-1, 2, 8),
                                             -1, pc[0])
        if edge:  # d = -inf at both joints (st[4] = st[6] = 1 > 0), NaN, a NaN rate, an overflow
            for row, lane, v in ((ln._Q1, 0, -np.inf), (ln._Q2, 0, 0.0), (ln._Q1, 1, np.nan), (ln._V1, 2, np.nan),
                                 (ln._Q1, 3, -1e308), (ln._LO1, 0, -1.0), (ln._LO2, 0, -1.0)):
                S[row * L + lane] = v
        R = rng.normal(0, 1e-6, 5 * L)
        stepped, S1, S2 = both(prob.st, prob.k0, prob.k1, tab, cols, pc, prob.h0, prob.dt, S, R)
        assert stepped == vector, trial
        if vector:
            for row in kept:
                assert S1[row * L:row * L + 8].tobytes() == S2[row * L:row * L + 8].tobytes(), (trial, row)
            ok_lanes += int(S1[ln._OK * L:ln._OK * L + 8].sum())
        else:  # the windows the lane loops read
            for row in [ln._WF, ln._WF + 1] + list(range(ln._WIN, ln._WIN + 32)):
                assert S1[row * L:row * L + 8].tobytes() == S2[row * L:row * L + 8].tobytes(), (trial, row)
    assert not vector or 0 < ok_lanes < 20 * 8  # both verdicts of the window exercised


def test_linear_bit_identical(slide):
    law = LinearJoint(k=5.995083e7)
    speeds, widths = _subgrid()
    args = _args(speeds, widths, 0.04, "step")
    _assert_identical(simulate_cuts(slide, law, **args), simulate_cuts_lanes(slide, law, **args))


def test_mixed_speeds_random_order(slide, hertz):
    """Cuts of many speeds (off the paper grid too) in random order, and
    widths 0 (no cutting at all) and a repeated cut."""
    rng = np.random.default_rng(7)
    speeds = np.concatenate([rng.choice([3000.0, 3450.0, 5010.0], 60), rng.uniform(3000.0, 6000.0, 45),
                             [4000.0, 4000.0]])
    widths = np.concatenate([rng.uniform(0.0, 5e-3, 105), [0.0, 2e-3]])
    widths[:3] = 0.0
    perm = rng.permutation(speeds.size)
    speeds, widths = speeds[perm], widths[perm]
    for start in ("step", "static"):
        args = _args(speeds, widths, 0.16, start)
        _assert_identical(simulate_cuts(slide, hertz, **args), simulate_cuts_lanes(slide, hertz, **args))


@pytest.mark.parametrize("n_cuts", [1, LANES - 1, LANES + 5, 3 * LANES + 7])
def test_group_not_multiple_of_lanes(slide, hertz, n_cuts):
    """One speed with a cut count that is not a multiple of the lane count
    (padding lanes are discarded), plus a second speed of 5 cuts."""
    speeds = np.concatenate([np.full(n_cuts, 4170.0), np.full(5, 5580.0)])
    widths = np.concatenate([np.linspace(0.5e-3, 5e-3, n_cuts), np.linspace(1e-3, 3e-3, 5)])
    args = _args(speeds, widths, 0.16, "step")
    _assert_identical(simulate_cuts(slide, hertz, **args), simulate_cuts_lanes(slide, hertz, **args))


def test_options_pass_through(slide, hertz):
    """Non-default criterion, spectrum and q_static arguments."""
    speeds, widths = _subgrid()
    speeds, widths = speeds[::4], widths[::4]
    qs = np.column_stack([np.linspace(-1e-6, 1e-6, speeds.size), np.zeros(speeds.size)])
    args = _args(speeds, widths, 0.16, "static", r1=1.5, r0=0.5, kick=3e-7, q_static=qs,
                 spectrum_revs=4, spectrum_rate=2000.0, flat_tol=1e-9)
    _assert_identical(simulate_cuts(slide, hertz, **args), simulate_cuts_lanes(slide, hertz, **args))


@pytest.mark.parametrize("kw, name", [
    (dict(dt=1e-3), "dt"),
    (dict(feed=0.0), "feed"),
    (dict(groove_depth=0.2e-3), "groove_depth"),
    (dict(speeds_rpm=[4000.0, 5000.0], chip_widths=[1e-3]), "speeds_rpm"),
    (dict(chip_widths=[-1e-3, 1e-3]), "chip_widths"),
    (dict(start="kick"), "start"),
])
def test_bad_inputs(slide, hertz, kw, name):
    args = dict(ks=KS, direction=U, feed=0.04e-3, groove_depth=DEPTH, dt=5e-5,
                speeds_rpm=[6000.0, 3000.0], chip_widths=[1e-3, 2e-3])
    args.update(kw)
    with pytest.raises(ValueError, match=name):
        simulate_cuts_lanes(slide, hertz, **args)


def test_early_stop_small(slide, hertz):
    """early_stop: the same verdicts; cuts ended early are unstable, lost
    contact, have fewer steps, NaN a_prev and chatter frequency; the others
    keep every output bit for bit."""
    speeds, widths = _subgrid()
    args = _args(speeds, widths, 0.04, "step")
    ref = simulate_cuts_lanes(slide, hertz, **args)
    out = simulate_cuts_lanes(slide, hertz, early_stop=True, **args)
    assert np.array_equal(out["stable"], ref["stable"])
    early = out["n_steps"] < ref["n_steps"]
    assert early.any()
    assert not out["stable"][early].any() and out["lost_contact"][early].all()
    assert np.isnan(out["a_prev"][early]).all() and np.isnan(out["chatter_frequency"][early]).all()
    assert np.array_equal(out["a_first"], ref["a_first"])
    assert np.all(out["max_deflection"][early] <= ref["max_deflection"][early])
    for k in ref:
        assert np.array_equal(out[k][~early], ref[k][~early], equal_nan=True), k


@pytest.mark.slow
@pytest.mark.parametrize("feed_mm", [0.04, 0.16])
def test_early_stop_same_verdicts_paper_grid(slide, hertz, feed_mm):
    """On the paper grid (9191 cuts, dt 5e-5 s, step start) early_stop changes
    no verdict."""
    speeds = np.round(3000.0 + 30.0 * np.arange(101), 10)
    widths = np.round(0.5 + 0.05 * np.arange(91), 10) * 1e-3
    ss, bb = np.meshgrid(speeds, widths)
    args = dict(_args(ss.ravel(), bb.ravel(), feed_mm, "step"), dt=5e-5)
    ref = simulate_cuts_lanes(slide, hertz, **args)
    out = simulate_cuts_lanes(slide, hertz, early_stop=True, **args)
    assert np.array_equal(out["stable"], ref["stable"])
    assert out["n_steps"].sum() < ref["n_steps"].sum()


def test_a_waved_surface_is_the_same_in_both_engines(slide, hertz):
    """The seeded start of the robust-stability stage: the static equilibrium on a
    surface the previous revolution left waved (physics.robust.waviness)."""
    from pipeline.physics.integrator import static_state
    from pipeline.physics.robust import waviness

    speeds = np.repeat([3300.0, 4410.0, 5970.0], 7)
    widths = np.tile(np.linspace(1.0, 4.0, 7), 3) * 1e-3
    args = dict(ks=3500e6, direction=0.5, feed=0.04e-3, speeds_rpm=speeds, chip_widths=widths, dt=1e-4,
                groove_depth=30 * 0.04e-3, start="static", kick=0.0)
    xp0 = static_state(slide, hertz, 0.5 * 3500e6 * widths * 0.04e-3) @ slide.tool_vector
    n_hist = int(np.ceil(60 / speeds.min() / 1e-4)) + 3
    surface = waviness(xp0, np.full(speeds.size, 20e-6), np.full(speeds.size, 80.0), 60 / speeds, 1e-4, n_hist)
    _assert_identical(simulate_cuts(slide, hertz, surface=surface, **args),
                      simulate_cuts_lanes(slide, hertz, surface=surface, **args))
    waved = simulate_cuts_lanes(slide, hertz, surface=surface, **args)
    flat = simulate_cuts_lanes(slide, hertz, surface=waviness(xp0, np.zeros(speeds.size), np.full(speeds.size, 80.0),
                                                                60 / speeds, 1e-4, n_hist), **args)
    assert np.all(waved["a_first"] > 1e-6)  # the waviness of 20 um makes the tool vibrate
    assert np.all(flat["max_deflection"] - np.abs(xp0) < 1e-12)  # a flat surface leaves it at rest
    with pytest.raises(ValueError, match="surface"):
        simulate_cuts_lanes(slide, hertz, surface=surface[:, :10], **args)


_TYPED = r"""
import inspect, json
from pipeline.physics import cut, jit, kernel_laws, lanes
from pipeline.physics.joints import HertzJoint
from pipeline.physics.structure import Slide
jit.materialize()
import numba
for early in (False, True):  # each kernel compiled afresh; the functions it calls compiled, or reused from the first
    fresh = numba.njit(**dict(lanes._JIT, cache=False))(lanes.kernel_of(kernel_laws.HERTZ, early).py_func)
    cut.simulate_cuts(Slide(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3),
                      HertzJoint(k=7.55e9, preload=140.0), ks=3500e6, direction=0.5, feed=0.04e-3,
                      speeds_rpm=[4000.0], chip_widths=[1e-3], dt=1e-4, groove_depth=30 * 0.04e-3,
                      early_stop=early, kernels=lambda code, e: (fresh, lanes._hann))
    typed = {}
    for module in (lanes, kernel_laws):
        for name, obj in vars(module).items():
            if isinstance(obj, numba.core.registry.CPUDispatcher) and obj.py_func.__module__ == module.__name__:
                params = list(inspect.signature(obj.py_func).parameters)
                typed[name] = [[str(t) for t in sig] for sig in obj.signatures], params
    print(json.dumps(typed))
"""


def test_a_kernel_types_each_function_once_and_only_what_it_uses(tmp_path):
    """Compile only what is used (a first run compiles the kernel it runs):
    the Hertz law's kernel, compiled with an empty numba cache, types each
    function it calls once per law code (no second signature from a literal
    that numba's type inference saw before a loop's type: that compiled
    _verdicts, _spectra and _accel twice, about 3 s of a 15 s build), never
    the tabulated law's start (_start_intervals) nor its law codes, and
    early_stop's bookkeeping (_early_lane) only in early_stop's kernel; nor
    the table's window (_window_of)."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    run = subprocess.run([sys.executable, "-c", _TYPED], capture_output=True, text=True, timeout=900, env=env,
                         cwd=Path(__file__).resolve().parents[2])
    assert run.returncode == 0, run.stderr[-3000:]
    plain, early = (json.loads(line) for line in run.stdout.strip().splitlines()[-2:])
    table_codes = {f"Literal[int]({c})" for c in (PPOLY, PPOLY_BISECT, PPOLY_STAY)}
    assert plain["_accel"][0] and plain["_verdicts"][0], "the kernel's functions were not typed"
    for name, (sigs, params) in early.items():
        keys = [sig[params.index("code")] if "code" in params else None for sig in sigs]
        assert len(set(keys)) == len(keys), f"{name} typed {len(sigs)} times: {sigs}"
        assert not any(t in table_codes for sig in sigs for t in sig), f"{name} typed for the table law: {sigs}"
    assert not early["_start_intervals"][0] and not early["_window_of"][0]
    assert not plain["_early_lane"][0] and early["_early_lane"][0]


_NO_AVX512 = r"""
import json
import numpy as np
from pipeline.physics import cut, jit, lanes
from pipeline.physics.joints import HertzJoint, TabulatedJoint
from pipeline.physics.structure import Slide
from pipeline.physics.window import has_avx512
jit.materialize()
from numba.core.registry import cpu_target
hz = HertzJoint(k=7.55e9, preload=140.0)
d = np.linspace(-20e-6, 20e-6, 41)
law = TabulatedJoint(d, hz.force(d))
slide = Slide(mass=85.0, inertia=6.0, l1=0.21, l2=0.02, l3=0.14, b1=6e3, b2=6e3)
speeds, widths = np.repeat([3000.0, 4470.0], 24), np.tile(np.linspace(1e-3, 5e-3, 24), 2)
args = dict(ks=3500e6, direction=0.5, feed=0.04e-3, speeds_rpm=speeds, chip_widths=widths, dt=1e-4,
            groove_depth=2.4e-3, start="step")
tally = np.zeros(len(lanes.TALLY), dtype=np.int64)
ref = cut.simulate_cuts(slide, law, engine="scalar", **args)
out = cut.simulate_cuts(slide, law, engine="lanes", tally=tally, **args)
same = all(np.array_equal(ref[k], out[k], equal_nan=True) for k in ref)
print(json.dumps(dict(avx512=has_avx512(cpu_target.target_context.codegen()), same=same,
                      tally=dict(zip(lanes.TALLY, tally.tolist())))))
"""


def test_without_avx512_the_windows_are_loaded_and_bit_identical(tmp_path):
    """On a machine without AVX-512 (here: numba told to compile without it,
    NUMBA_CPU_FEATURES) window.window_step never steps a block itself and
    writes the windows by loads and inserts; the tabulated law's lane engine
    stays bit-identical to the scalar engine."""
    import json
    import os
    import subprocess
    import sys

    import llvmlite.binding as llvm

    features = ",".join(("-" + f[1:]) if f[1:].startswith("avx512") else f
                        for f in llvm.get_host_cpu_features().flatten().split(","))
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path), NUMBA_CPU_FEATURES=features)
    run = subprocess.run([sys.executable, "-c", _NO_AVX512], capture_output=True, text=True, timeout=900, env=env,
                         cwd=Path(__file__).resolve().parents[2])
    assert run.returncode == 0, run.stderr[-3000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got["avx512"] is False and got["same"] is True
    assert got["tally"]["window"] > 0 and got["tally"]["vector"] == 0


def test_each_kernel_has_its_own_name_and_pickles_by_it():
    """The six kernels of one closure (lanes._kernel) under six names, module
    attributes: numba's cache keeps one index file per name (two processes
    saving two kernels to one index at once could file one's machine code
    under the other's key), and a kernel is pickled and copied by its name."""
    import copy
    import pickle

    from pipeline.physics import lanes
    from pipeline.physics.kernel_laws import CODES

    kernels = {(code, early): lanes.kernel_of(code, early) for code in CODES.values() for early in (False, True)}
    names = {k.py_func.__qualname__ for k in kernels.values()}
    assert len(names) == len(kernels) == 2 * len(CODES)
    for (code, early), k in kernels.items():
        assert getattr(lanes, k.py_func.__qualname__) is k
        assert pickle.loads(pickle.dumps(k)).py_func is k.py_func
        assert copy.copy(k).py_func is k.py_func
        assert k.py_func.__closure__ is not None and ("early" in k.py_func.__qualname__) == early
    with pytest.raises(ValueError, match="law code 7"):
        lanes.kernel_of(7, False)
