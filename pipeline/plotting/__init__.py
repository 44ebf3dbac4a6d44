"""The figures, registered once.

Every figure is a function decorated with ``@figure(name, caption, stage)``
in a module of this package: ``name`` is its file stem, ``caption`` what the
report says under it, ``stage`` the stage that draws it (and whose DVC
outputs it is). The function takes the stage's inputs object and returns a
matplotlib ``Figure``; ``draw`` saves it atomically. The report, the stages
and ``dvc.yaml`` read this registry (``figures_of``).
"""
from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class FigureSpec:
    name: str  # file stem, e.g. fig05_linear_lobes
    caption: str
    stage: str
    draw: Callable  # (inputs) -> matplotlib.figure.Figure


_REGISTRY: dict[str, FigureSpec] = {}


def figure(name: str, caption: str, stage: str):
    def register(fn):
        if name in _REGISTRY and _REGISTRY[name].draw.__qualname__ != fn.__qualname__:
            raise RuntimeError(f"figure {name!r} registered twice")
        _REGISTRY[name] = FigureSpec(name, caption, stage, fn)
        return fn
    return register


def registry() -> dict[str, FigureSpec]:
    """Every figure, by name (importing every module of this package once)."""
    for mod in pkgutil.iter_modules(__path__):
        importlib.import_module(f"{__name__}.{mod.name}")
    return dict(sorted(_REGISTRY.items()))


def figures_of(stage: str) -> list[FigureSpec]:
    return [f for f in registry().values() if f.stage == stage]


def save_figure(fig, path: Path, dpi: int) -> Path:
    """Write a PNG atomically (``store.write_text``: a temporary file, then a
    rename, and no leftover a killed run's next write or ``gc`` does not
    remove) and free the figure."""
    import io

    from ..store import write_text

    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    write_text(Path(path), buf.getvalue())
    fig.clf()
    return path


def _specs(stage: str, names=None) -> list[FigureSpec]:
    """The figures of ``stage``, or only those ``names`` (the ones its inputs call for)."""
    specs = figures_of(stage)
    if names is None:
        return specs
    unknown = set(names) - {s.name for s in specs}
    if unknown:
        raise KeyError(f"no figure(s) {sorted(unknown)} of stage {stage!r}")
    return [s for s in specs if s.name in names]


def draw(stage: str, inputs, folder: Path, dpi: int, names=None) -> list[Path]:
    """Draw every figure of ``stage`` (or those ``names``) into ``folder``."""
    return [save_figure(spec.draw(inputs), Path(folder) / f"{spec.name}.png", dpi) for spec in _specs(stage, names)]


def _record(stage: str, folder: Path) -> Path:
    return Path(folder) / f".{stage}-figures.json"


def drawn(stage: str, key: str, folder: Path, names=None) -> bool:
    """The figures of ``stage`` (or those ``names``) in ``folder`` were drawn from
    inputs with this ``key`` and are intact (each file's checksum as recorded)."""
    from ..store import DamagedStore, file_hash, read_json

    try:
        rec = read_json(_record(stage, folder))
    except DamagedStore:
        return False
    if not rec or rec.get("key") != key:
        return False
    files = {f"{spec.name}.png" for spec in _specs(stage, names)}
    if set(rec.get("files", {})) != files:
        return False
    for name, crc in rec["files"].items():
        p = Path(folder) / name
        if not p.is_file() or file_hash(p.read_bytes()) != crc:
            return False
    return True


def draw_recorded(stage: str, key: str, make_inputs, folder: Path, dpi: int, names=None) -> tuple[list[Path], bool]:
    """Draw the figures of ``stage`` (or only those ``names``) unless ``drawn``
    (then nothing is computed: ``make_inputs`` is not called); returns (paths,
    drawn now)."""
    import json

    from ..store import file_hash, write_text

    folder = Path(folder)
    paths = [folder / f"{spec.name}.png" for spec in _specs(stage, names)]
    if drawn(stage, key, folder, names):
        return paths, False
    paths = draw(stage, make_inputs(), folder, dpi, names)
    write_text(_record(stage, folder), json.dumps(
        {"key": key, "files": {p.name: file_hash(p.read_bytes()) for p in paths}}, indent=1, sort_keys=True))
    return paths, True


# ---------------------------------------------------------------------------
# shared helpers of the figure modules
# ---------------------------------------------------------------------------
STABLE_C, UNSTABLE_C = "#cfe3f7", "#e6e6e6"  # light blue / light grey (paper: blue stable, grey unstable)
STRIPE_STABLE, STRIPE_UNSTABLE = "#7fb2e5", "#9a9a9a"


def cell_edges(x) -> np.ndarray:
    """Cell edges of a grid of centres (for pcolormesh)."""
    x = np.asarray(x, dtype=float)
    if x.size == 1:
        return np.array([x[0] - 0.5, x[0] + 0.5])
    mid = 0.5 * (x[1:] + x[:-1])
    return np.r_[x[0] - (mid[0] - x[0]), mid, x[-1] + (x[-1] - mid[-1])]


def mpl():
    """The matplotlib pieces the figures use, imported on the first figure drawn:
    the registry (names, captions, stages) is read by every run, matplotlib's
    0.6 s import only by the runs that draw."""
    global _MPL
    if _MPL is None:
        from types import SimpleNamespace

        from matplotlib import colormaps
        from matplotlib.colors import ListedColormap, LogNorm
        from matplotlib.figure import Figure
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch, Rectangle

        _MPL = SimpleNamespace(Figure=Figure, colormaps=colormaps, ListedColormap=ListedColormap, LogNorm=LogNorm,
                               Line2D=Line2D, Patch=Patch, Rectangle=Rectangle)
    return _MPL


_MPL = None


def stability_cmap():
    return mpl().ListedColormap([UNSTABLE_C, STABLE_C])


def shade_map(ax, slop_ds, alpha=1.0, zorder=0):
    """A SLOP stable/unstable map as background cells."""
    ax.pcolormesh(cell_edges(slop_ds.spindle_speed.values), cell_edges(slop_ds.chip_width.values),
                  slop_ds.stable.values.astype(float), cmap=stability_cmap(), vmin=0, vmax=1,
                  alpha=alpha, shading="flat", zorder=zorder, rasterized=True)


def chip_ylim(chip, top=None):
    """Chip-width axis over the grid cells (a map is not defined below its first width)."""
    e = cell_edges(chip)
    return (float(e[0]), float(e[-1]) if top is None else max(float(e[-1]), top))


def map_legend_handles():
    Patch = mpl().Patch
    return [Patch(facecolor=STABLE_C, edgecolor="none", label="SLOP stable"),
            Patch(facecolor=UNSTABLE_C, edgecolor="none", label="SLOP unstable")]


def feed_text(h: float) -> str:
    return f"{float(h):g} mm/rev"
