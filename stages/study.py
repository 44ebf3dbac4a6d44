"""Stage `study`: a design (grid) or uncertainty (montecarlo) study of the
experiment's configuration -> <experiment>/studies/<study.name>.zarr and its
figures (docs/studies.md). Run by name only: ``python -m pipeline stage=study
study=preload``.

The study's own keys are private: they enter this stage's key, not the
experiment's identity, so a study belongs to the experiment of its base
configuration. A store made from another definition is refused with the
differences; a killed study resumes where it stopped (``pipeline.study``).
"""
from __future__ import annotations

from pipeline import study
from pipeline.context import Context

from . import Stage, StageResult


def run(ctx: Context) -> StageResult:
    if study.kind(ctx.cfg) == "none":  # only under DVC (alone=true): nothing configured, nothing to do
        return StageResult("no study configured (study=none): nothing to do", [], {"computed": 0})
    summary, outputs, numbers = study.run(ctx)
    return StageResult(summary, outputs, numbers)


STAGE = Stage(
    name="study", run=run, variables=study.table(), scope="experiment", in_all=False,
    outputs=lambda ctx: [study.store_path(ctx)] if study.kind(ctx.cfg) != "none" else [],
    params=("structure", "joint", "cutting.ks", "cutting.angle", "feed", "grid.chip_width", "grid.spindle_speed",
            "lobes.f_min", "lobes.f_max", "lobes.df", "slop.baseline_load"),
    private=("study", "cutting.workpiece_diameter", "robust.width_margin", "robust.speed_margin"), inputs=study.inputs, format=2)
