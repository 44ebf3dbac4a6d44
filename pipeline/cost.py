"""What a run will cost, estimated before any work, and the limits.

For every stage the run will execute: the memory of its largest array and
its wall time at the measured rate. A run beyond ``limits.memory_gib`` or
``limits.hours`` is refused, naming the keys that drive the estimate, the
estimate and the limit; raise the limit key for a run that really is that
big. A run expected to take longer than ``limits.announce_s`` says so first.
The robust stage's work depends on its own results (only the cuts whose
largest seed chatters are bisected): its time is the bound of every cut
bisected, and the messages say "up to".

Rates: the time-domain integrators' throughput is the one the last sweep of
this store measured (``<root>/rates.json``), else a conservative default;
the static analysis and the lobes cost a measured time per load and per
frequency sample (this machine, 2026: 0.6 ms per load; 0.4 us per
frequency sample and load).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import ConfigError, grid_values

#: integration steps per second per worker when the store has not measured it yet
DEFAULT_STEPS_PER_S = 15e6
STATIC_S_PER_LOAD = 1e-3
LOBES_S_PER_SAMPLE = 5e-7
GIB = 2.0**30
#: what decides the largest load of a run
LOADS_KEYS = "lobes.load_step, grid.chip_width, timedomain.chip_width, feed, cutting.ks"


@dataclass
class Cost:
    stage: str
    what: str
    keys: str  # the configuration keys that drive it
    bytes: float
    seconds: float
    bound: bool = False  # seconds is an upper bound (the work depends on results), not an estimate


def steps_per_second(root) -> float:
    try:
        return float(json.loads((Path(root) / "rates.json").read_text())["steps_per_second_per_worker"])
    except (OSError, ValueError, KeyError, TypeError):
        return DEFAULT_STEPS_PER_S


def record_rate(root, steps: float, seconds: float, workers: int) -> None:
    """Note the throughput a sweep measured (for the next estimates)."""
    from .store import write_text

    if steps > 1e7 and seconds > 0 and workers > 0:
        write_text(Path(root) / "rates.json", json.dumps({"steps_per_second_per_worker": steps / seconds / workers}))


def sweep_steps(speeds_rpm, n_widths: int, revolutions: float, dt: float) -> float:
    return float(np.sum(revolutions * 60.0 / (np.asarray(speeds_rpm) * dt))) * n_widths


def block_edge(cfg, n_chip: int, n_speed: int) -> tuple[int, bool]:
    """The longer edge of the largest block the sweep makes (``pipeline.sweep.block_edge``),
    and whether ``timedomain.chunk`` is what sets it (false: the grid, smaller
    than a chunk, is one block along both axes)."""
    from .sweep import block_edge as edge_of

    edge = edge_of(cfg.timedomain.chunk, n_chip, n_speed)
    return edge, edge == int(cfg.timedomain.chunk)


def estimate(cfg, stages: list[str], model) -> list[Cost]:
    from .model import cut_loads, feed

    out = []
    step = float(cfg.lobes.load_step)
    lob = cfg.lobes  # the frequency grid's size, counted without making it
    n_freq = math.floor((float(lob.f_max) - float(lob.f_min)) / float(lob.df) + 1e-9) + 1
    chip = grid_values(cfg.grid.chip_width)
    speeds = grid_values(cfg.grid.spindle_speed)
    b_max = max(float(chip.max()), float(grid_values(cfg.timedomain.chip_width).max()))
    f_run = max(float(cut_loads(model, b_max, feed(cfg))), float(cfg.slop.baseline_load))
    loads = f_run / step
    if {"linearize", "lobes", "slop"} & set(stages):
        out.append(Cost("linearize", f"{loads:.3g} cached loads up to {f_run:.4g} N", LOADS_KEYS, loads * 200,
                        loads * STATIC_S_PER_LOAD))
    if "lobes" in stages:
        block = min(256.0, loads + 1)
        out.append(Cost("lobes", f"{loads:.3g} loads x {n_freq} frequencies x {speeds.size} speeds",
                        f"lobes.df, lobes.f_min, lobes.f_max, grid.spindle_speed, {LOADS_KEYS}",
                        # the receptance block, or the surface with the copies its growth makes
                        max(block * n_freq * 16 * 3, (loads + 1) * speeds.size * 8 * 4 * 3),
                        (loads + 1) * n_freq * LOBES_S_PER_SAMPLE))
    if "slop" in stages:
        out.append(Cost("slop", f"{chip.size} x {speeds.size} cuts", "grid.chip_width, grid.spindle_speed",
                        chip.size * speeds.size * 8 * 8, chip.size * speeds.size * 1e-7))
    if "figures" in stages:
        f_fig = max([float(cut_loads(model, chip.max(), feed(cfg, h))) for h in cfg.figures.feeds] + [f_run])
        on_grid = abs(float(cfg.figures.fig5_load) / step - round(float(cfg.figures.fig5_load) / step)) < 1e-9
        if on_grid:
            f_fig = max(f_fig, float(cfg.figures.fig5_load))
        if f_fig / step > loads:
            out.append(Cost("figures", f"{f_fig / step:.3g} linearizations up to {f_fig:.4g} N",
                            f"figures.fig5_load, figures.feeds, {LOADS_KEYS}", f_fig / step * 200,
                            f_fig / step * STATIC_S_PER_LOAD))
        wide = grid_values(cfg.figures.wide_speed)
        out.append(Cost("figures", f"SLOP over {wide.size} x {chip.size} cuts", "figures.wide_speed, grid.chip_width",
                        wide.size * chip.size * 8 * 4, 2 * chip.size * n_freq * LOBES_S_PER_SAMPLE))
    workers = max(int(cfg.cluster.n_workers), 1)
    rate = steps_per_second(cfg.store.root)
    if "timedomain" in stages:
        td_speeds = grid_values(cfg.timedomain.spindle_speed)
        td_chip = grid_values(cfg.timedomain.chip_width)
        revs = float(cfg.timedomain.groove_depth) / float(cfg.feed)
        steps = sweep_steps(td_speeds, td_chip.size, revs, float(cfg.timedomain.dt))
        per_cut = revs * 60.0 / (float(td_speeds.min()) * float(cfg.timedomain.dt))
        edge, by_chunk = block_edge(cfg, td_chip.size, td_speeds.size)
        out.append(Cost("timedomain", f"{td_chip.size * td_speeds.size} cuts, {steps:.3g} integration steps "
                                      f"({per_cut:.3g} per cut at {td_speeds.min():g} rpm, blocks of up to "
                                      f"{edge} cuts a side)",
                        "timedomain.dt, timedomain.groove_depth / feed, timedomain.spindle_speed, "
                        "timedomain.chip_width" + (", timedomain.chunk" if by_chunk else ""),
                        per_cut * 8 * (edge + 4), steps / (rate * workers)))
    if "robust" in stages:
        out.append(robust_cost(cfg, rate * workers, seeds=int(model.structure.n_dof)))
    if "impact" in stages:
        n = float(cfg.impact.length) / float(cfg.impact.dt)
        pulses = len(cfg.impact.peak_forces)
        out.append(Cost("impact", f"{pulses} pulses of {n:.3g} steps", "impact.length, impact.dt",
                        n * 8 * 8 * 2, pulses * n / rate * 2))
    return out


#: what drives the robust stage's cost
ROBUST_KEYS = ("robust.revolutions (null: timedomain.groove_depth / feed), robust.refine_revolutions, "
               "robust.precision, timedomain.dt, timedomain.spindle_speed, timedomain.chip_width")


def robust_cost(cfg, rate: float, seeds: int = 1) -> Cost:
    """The robust stage (``pipeline.robust.simulate_block``) on the time-domain
    grid, at most. Per cut: the step start of ``R`` revolutions
    (``robust.revolutions``, or the sweep's groove_depth / feed), then the
    local start and, for each of ``seeds`` seed frequencies (one per chatter
    band: at most one per mode, so the caller passes the structure's DOFs),
    the seeded start at ``a_max``, the bisection's bottom at ``a_max / 1000``
    and one start per bisection level (``robust.precision``), and for each but
    the first the start at the a* found before it; each of ``R`` revolutions
    plus its rerun of ``robust.refine_revolutions`` when that is longer. That is every cut bisected and rerun; a real map
    bisects only its unsafe cuts and may reuse the sweep's step starts
    (README: 2.3-4.4x the sweep's steps), hence ``bound``. Memory: the longest
    start's signal, as the sweep's."""
    from .physics.robust import bisect_levels

    td_speeds = grid_values(cfg.timedomain.spindle_speed)
    td_chip = grid_values(cfg.timedomain.chip_width)
    dt = float(cfg.timedomain.dt)
    revs = (float(cfg.robust.revolutions) if cfg.robust.revolutions is not None
            else float(cfg.timedomain.groove_depth) / float(cfg.feed))
    refine = float(cfg.robust.refine_revolutions)
    rerun = refine if refine > revs else 0.0
    # the bisection runs in log space from a_max / 1000 to a_max, whatever robust.max_perturbation is
    levels = bisect_levels(1e-3, 1.0, float(cfg.robust.precision))
    # local; per seed frequency: seeded at a_max, the bottom a_max / 1000, one per level; the later ones' check
    starts = 1 + seeds * (2 + levels) + (seeds - 1)
    per_cut_revs = revs + starts * (revs + rerun)
    steps = sweep_steps(td_speeds, td_chip.size, per_cut_revs, dt)
    longest = max(revs, rerun) * 60.0 / (float(td_speeds.min()) * dt)
    edge, by_chunk = block_edge(cfg, td_chip.size, td_speeds.size)
    return Cost("robust", f"{td_chip.size * td_speeds.size} cuts, at most {steps:.3g} integration steps (per cut "
                          f"the step start and {starts} more: local, and for each of {seeds} seed frequencies seeded, "
                          f"the bisection's bottom and its {levels} levels, of {revs:g}" + (f" + {rerun:g}" if rerun else "") +
                          f" revolutions; {longest:.3g} steps for the longest at {td_speeds.min():g} rpm)",
                ROBUST_KEYS + (", timedomain.chunk" if by_chunk else ""), longest * 8 * (edge + 4), steps / rate,
                bound=True)


def check(cfg, stages: list[str], model, echo=print) -> list[Cost]:
    """Refuse a run beyond the limits; announce a long one."""
    costs = estimate(cfg, stages, model)
    mem_limit = float(cfg.limits.memory_gib) * GIB
    for c in costs:
        if not math.isfinite(c.bytes) or c.bytes > mem_limit:
            raise ConfigError(
                f"{c.keys}: stage {c.stage} would need about {c.bytes / GIB:.3g} GiB for its largest array "
                f"({c.what}); the limit is limits.memory_gib={float(cfg.limits.memory_gib):g} GiB (raise it if "
                "this machine has the memory)")
    total = sum(c.seconds for c in costs)
    if not math.isfinite(total) or total > float(cfg.limits.hours) * 3600:
        worst = max(costs, key=lambda c: c.seconds)
        raise ConfigError(
            f"{worst.keys}: stage {worst.stage} would take {'up to' if worst.bound else 'about'} "
            f"{_duration(worst.seconds)} ({worst.what}, "
            f"at the measured rates); the limit is limits.hours={float(cfg.limits.hours):g} h (raise it for a run "
            "that really is that long)")
    if total > float(cfg.limits.announce_s):
        parts = "; ".join(f"{c.stage}: {c.what}, {'up to' if c.bound else 'about'} {_duration(c.seconds)}"
                          for c in costs if c.seconds > 1)
        echo(f"[  estimate] this run will take {'up to' if any(c.bound for c in costs) else 'about'} "
             f"{_duration(total)} ({parts})")
    return costs


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "forever"
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    if seconds < 86400 * 3:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.3g} days"
