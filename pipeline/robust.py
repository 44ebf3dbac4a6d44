"""Robust stability on the time-domain grid: the task the workers run and the
store's variables (the physics: ``pipeline.physics.robust``).

Per cut (chip width b, spindle speed n), in this order, each step only where
it can still matter:

1. **local**: the static equilibrium plus the small kick, judged by the
   sweep's criterion: ``local_stable`` (linear stability of the operating
   point, what SLOP predicts); the cuts whose verdict a longer run could
   change (``physics.robust.undecided_growth``) are run again with
   ``refine_revolutions`` when the start had fewer;
2. **step**: the paper's step entry (its verdict taken from the sweep store
   when it exists with the same inputs, else simulated): chatter when its
   criterion says unstable;
3. **seeded**, locally stable cuts only: the equilibrium on a surface waved at
   each seed frequency of the cut (the critical lobe's, and each other
   chatter band's own lobe: ``surface.seed_frequencies``) with the largest
   amplitude ``a_max``: chatter when the response does not return to the
   equilibrium (``physics.robust.sustained``; undecided verdicts run again
   longer, as in 1);
4. **bisection**, for each seed frequency whose start at ``a_max`` chatters:
   the smallest amplitude that still does, in log space from ``a_max / 1000``
   to the precision asked; ``critical_waviness`` is the smallest over the
   frequencies, ``critical_seed_frequency`` its frequency.

``critical_perturbation`` is the smallest disturbance of the family that
ends in chatter: the bisection's amplitude, or the step's own size (the
tool's distance from the static equilibrium, |x_P0|) where that is smaller
or the only one; 0 in the unstable zone, NaN where none does.
"""
from __future__ import annotations

import numpy as np

from .compile import lane_kernels
from .model import mm
from .physics import robust as rb
from .physics.cut import simulate_cuts
from .physics.integrator import static_state

#: data variables of the store: name -> (dtype, units, long_name); ``done`` is written last
VARIABLES = {
    "local_stable": ("bool", "1", "the static equilibrium plus a small kick dies out (linear stability)"),
    "chatter_coexists": ("bool", "1", "some disturbance of the family ends on sustained chatter"),
    "zone": ("i1", "1", "0 robustly stable, 1 unsafe (locally stable, chatter coexists), 2 unstable"),
    "critical_perturbation": ("f8", "m", "smallest disturbance of the family that ends in chatter "
                                         "(0: unstable; NaN: none up to the family's maximum)"),
    "chatter_amplitude": ("f8", "m", "half peak-to-peak of x_P on the chatter orbit reached (last 5 revolutions)"),
    "chatter_frequency": ("f8", "Hz", "dominant frequency of the chatter orbit reached"),
    "critical_waviness": ("f8", "m", "smallest amplitude of the seeded waviness that ends in chatter "
                                     "(NaN: none up to the family's maximum, or not locally stable)"),
    "critical_is_bound": ("bool", "1", "the bisection's smallest seed (a_max / 1000) already ends in chatter: "
                                       "critical_waviness, and critical_perturbation where it is that waviness, "
                                       "is an upper bound"),
    "step_chatters": ("bool", "1", "the paper's step entry ends in chatter"),
    "seeded_chatters": ("bool", "1", "the largest seeded waviness ends in chatter at some seed frequency"),
    "seed_frequency": ("f8", "Hz", "the critical lobe's chatter frequency at the cut's load: the first seed frequency "
                                   "(the others: each other chatter band's own lobe)"),
    "critical_seed_frequency": ("f8", "Hz", "the seed frequency of critical_waviness (NaN: no seed ends in chatter, "
                                            "or not locally stable)"),
}
FLAGS = {"zone": (list(range(3)), " ".join(rb.MEANINGS))}


def problem(ctx) -> dict:
    """What every block shares (SI): the simulation's keyword arguments, the
    revolutions per start, the family's largest amplitude, the criterion."""
    from .model import sweep

    cfg = ctx.cfg
    kw = sweep(cfg)
    kw.pop("early_stop", None)
    revs = float(cfg.robust.revolutions) if cfg.robust.revolutions is not None else \
        float(cfg.timedomain.groove_depth) / float(cfg.feed)
    kw["groove_depth"] = revs * kw["feed"]
    return {"structure": ctx.model.structure, "law": ctx.model.law, "kw": kw, "revolutions": revs,
            "a_max": float(cfg.robust.max_perturbation) * kw["feed"], "precision": float(cfg.robust.precision),
            "rho": float(cfg.robust.rho), "delta": float(cfg.robust.delta),
            "refine_band": float(cfg.robust.refine_band),
            "refine_band_sustained": float(cfg.robust.refine_band_sustained), "refine_revolutions": float(cfg.robust.refine_revolutions)}


def _run(prob, speeds, widths, *, start, q_static=None, surface=None, revolutions=None):
    kw = dict(prob["kw"])
    kw["start"] = start
    if start == "static":
        kw["q_static"] = q_static
    if surface is not None:
        kw["kick"] = 0.0
    if revolutions is not None:
        kw["groove_depth"] = revolutions * kw["feed"]
    return simulate_cuts(prob["structure"], prob["law"], speeds_rpm=speeds, chip_widths=widths, surface=surface,
                         kernels=lane_kernels, **kw)


def _refined(prob, speeds, widths, undecided, *, start, q_static=None, surface=None):
    """Run the cuts, then run again with ``prob["refine_revolutions"]`` the
    ones whose verdict ``undecided(result)`` names (when the first run was
    shorter): the results of the longer run replace theirs. ``n_steps``
    counts both runs."""
    res = _run(prob, speeds, widths, start=start, q_static=q_static, surface=surface)
    if prob["refine_revolutions"] <= prob["revolutions"]:
        return res
    again = np.flatnonzero(undecided(res))
    if again.size:
        sub = _run(prob, speeds[again], widths[again], start=start,
                   q_static=None if q_static is None else q_static[again],
                   surface=None if surface is None else surface[again], revolutions=prob["refine_revolutions"])
        n_steps = res["n_steps"].copy()
        for name, value in res.items():
            if isinstance(value, np.ndarray) and value.shape[:1] == (speeds.size,):
                value[again] = sub[name]
        res["n_steps"] = n_steps
        res["n_steps"][again] += sub["n_steps"]
    return res


def _seeded(prob, speeds, widths, q_static, freq, amplitude):
    """Sustained chatter (bool) of the seeded starts from the static states
    ``q_static``, and their runs."""
    x_p0 = q_static @ prob["structure"].tool_vector
    dt = prob["kw"]["dt"]
    period = 60.0 / speeds
    n_hist = int(np.ceil(period.max() / dt)) + 3
    surface = rb.waviness(x_p0, amplitude, freq, period, dt, n_hist)
    crit = {"rho": prob["rho"], "delta": prob["delta"]}
    res = _refined(prob, speeds, widths, lambda r: rb.undecided_sustained(
        r["a_first"], r["a_prev"], r["amplitude"], band=prob["refine_band_sustained"], **crit), start="static",
        q_static=q_static, surface=surface)
    return rb.sustained(res["a_first"], res["a_prev"], res["amplitude"], **crit), res


def _bisect(prob, speeds, widths, q_static, freq, hi):
    """The smallest seeded amplitude in (a_max / 1000, hi] that ends in chatter, per cut whose seed at
    ``hi`` does (log space, to ``prob["precision"]``): (a*, a* is the floor a_max / 1000 (an upper bound),
    the steps integrated)."""
    lo = np.full(hi.size, prob["a_max"] * 1e-3)
    hi = np.asarray(hi, dtype=float).copy()
    first, res = _seeded(prob, speeds, widths, q_static, freq, lo)
    steps = int(res["n_steps"].sum())
    hi = np.where(first, lo, hi)  # chatter already at the bottom: lo is an upper bound
    for _ in range(rb.bisect_levels(lo, hi, prob["precision"])):
        todo = hi / lo > 1 + prob["precision"]
        if not todo.any():
            break
        mid = np.sqrt(lo[todo] * hi[todo])
        chat_mid, res_mid = _seeded(prob, speeds[todo], widths[todo], q_static[todo], freq[todo], mid)
        steps += int(res_mid["n_steps"].sum())
        hi_t, lo_t = hi[todo], lo[todo]
        hi[todo] = np.where(chat_mid, mid, hi_t)
        lo[todo] = np.where(chat_mid, lo_t, mid)
    return hi, first, steps


def static_states(prob: dict, chip_widths_mm) -> np.ndarray:
    """(W, n_dof) static equilibria of the chip widths (they depend on the width
    only): solved once for a whole grid, so that a cut's result does not depend
    on the block it is computed in (the solver's last bits depend on its batch)."""
    kw = prob["kw"]
    loads = kw["direction"] * kw["ks"] * mm(np.asarray(chip_widths_mm, dtype=float)) * kw["feed"]
    return static_state(prob["structure"], prob["law"], loads)


def simulate_block(prob: dict, chip_widths_mm, speeds_rpm, seed_frequency, step=None, q_static=None) -> dict:
    """The robust map of a block (chip widths x speeds): 2-D arrays of the store's
    variables, plus ``steps``. ``seed_frequency`` (W, S, n_seeds) Hz, the
    critical lobe's first, NaN where a seed is missing (``surface.seed_frequencies``;
    (W, S): the critical lobe's alone); ``step``: the
    sweep's results of the step entry on the block, {"stable", "amplitude",
    "chatter_frequency"} (W, S) each, or None (then simulated); ``q_static``
    (W, n_dof) the widths' static states (``static_states``; None: solved here)."""
    widths_mm = np.asarray(chip_widths_mm, dtype=float)
    ss, bb = np.meshgrid(np.asarray(speeds_rpm, dtype=float), widths_mm)
    shape = ss.shape
    speeds, widths = ss.ravel(), mm(bb.ravel())
    freq = np.asarray(seed_frequency, dtype=float)
    freq = freq.reshape(speeds.size, -1)  # (cut, seed): (W, S) or (W, S, n_seeds) given
    q_w = static_states(prob, widths_mm) if q_static is None else np.asarray(q_static, dtype=float)
    qs = np.repeat(q_w, shape[1], axis=0)  # per cut, in the meshgrid's row-major order
    steps = 0
    local = _refined(prob, speeds, widths, lambda r: rb.undecided_growth(
        r["a_first"], r["a_prev"], r["amplitude"], prob["refine_band"]), start="static", q_static=qs)
    steps += int(local["n_steps"].sum())
    ok = local["stable"].copy()
    amp = np.where(ok, np.nan, local["amplitude"])
    f_ch = np.where(ok, np.nan, local["chatter_frequency"])
    x_p0 = qs @ prob["structure"].tool_vector
    if step is None:
        step = _run(prob, speeds, widths, start="step")
        steps += int(step["n_steps"].sum())
    step_chat = ~np.asarray(step["stable"], dtype=bool).ravel()
    step_amp = np.asarray(step["amplitude"], dtype=float).ravel()
    step_f = np.asarray(step["chatter_frequency"], dtype=float).ravel()
    seeded = np.zeros(speeds.size, dtype=bool)
    a_star = np.full(speeds.size, np.nan)
    bound = np.zeros(speeds.size, dtype=bool)  # a_star is the bisection's floor, an upper bound
    f_star = np.full(speeds.size, np.nan)  # the seed frequency of a_star
    # every (locally stable cut, seed frequency) pair: the largest seed; then, frequency by frequency (the
    # critical lobe's first), a bisection where it chatters, below the a* an earlier frequency found: under the
    # bisection's own assumption (a seed chatters above its a* and not below), a frequency whose seed does not
    # chatter at that a* cannot make it smaller (one run instead of a bisection)
    cut, col = np.nonzero(ok[:, None] & np.isfinite(freq))
    a_max = prob["a_max"]
    if cut.size:
        fq = freq[cut, col]
        chat, res = _seeded(prob, speeds[cut], widths[cut], qs[cut], fq, np.full(cut.size, a_max))
        steps += int(res["n_steps"].sum())
        seeded[cut[chat]] = True
        for m in range(freq.shape[1]):
            pairs = np.flatnonzero(chat & (col == m))
            c_m = cut[pairs]
            prev = a_star[c_m]
            again = np.isfinite(prev)  # an earlier frequency's a*: does this one chatter there too?
            below = np.ones(pairs.size, dtype=bool)
            if again.any():
                chat_prev, res_prev = _seeded(prob, speeds[c_m[again]], widths[c_m[again]], qs[c_m[again]],
                                              fq[pairs[again]], prev[again])
                steps += int(res_prev["n_steps"].sum())
                below[again] = chat_prev
            pairs, c_m, hi0 = pairs[below], c_m[below], np.where(again, prev, a_max)[below]
            if not pairs.size:
                continue
            hi, first, n = _bisect(prob, speeds[c_m], widths[c_m], qs[c_m], fq[pairs], hi0)
            steps += n
            better = ~np.isfinite(a_star[c_m]) | (hi < a_star[c_m])
            c_b, p_b = c_m[better], pairs[better]
            a_star[c_b], f_star[c_b], bound[c_b] = hi[better], fq[p_b], first[better]
            amp[c_b], f_ch[c_b] = res["amplitude"][p_b], res["chatter_frequency"][p_b]
    step_size = np.abs(x_p0)
    coexists = ok & (seeded | step_chat)
    crit = np.where(~ok, 0.0, np.where(seeded & step_chat, np.minimum(a_star, step_size),
                                       np.where(seeded, a_star, np.where(step_chat, step_size, np.nan))))
    only_step = ok & step_chat & ~seeded
    amp[only_step], f_ch[only_step] = step_amp[only_step], step_f[only_step]
    zone = rb.zones(ok, coexists)
    out = {"local_stable": ok, "chatter_coexists": coexists, "zone": zone, "critical_perturbation": crit,
           "chatter_amplitude": amp, "chatter_frequency": f_ch, "critical_waviness": a_star,
           "critical_is_bound": bound, "step_chatters": step_chat,
           "seeded_chatters": seeded, "seed_frequency": freq[:, 0], "critical_seed_frequency": f_star}
    out = {k: np.asarray(v).reshape(shape).astype(VARIABLES[k][0]) for k, v in out.items()}
    out["steps"] = steps
    return out


def warm_kernel(prob: dict, chip_width_mm, spindle_speed_rpm) -> None:
    """Load (or compile and cache) the kernels the task uses, with one cut of
    the grid: its shortest (the fastest speed, the narrowest chip)."""
    simulate_block(prob, [float(np.min(chip_width_mm))], [float(np.max(spindle_speed_rpm))], [[80.0]], None)
