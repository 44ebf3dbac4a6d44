"""Reports: one self-contained HTML page per experiment and feed
(``feed-<h>/report.html``: every figure embedded, readable when copied or
mailed), and an index of every experiment at the store root (``index.html``).

Each report is built from the stores' own records: a stage's line, a section
of numbers or a figure whose recorded key differs from what this run's
configuration gives is marked as made from another configuration. Nothing in
a report comes from another experiment: it reads only its experiment's folder.
Templates: ``pipeline/templates/*.html.j2`` (Jinja2, autoescaped).
"""
from __future__ import annotations

import base64
import functools
import json
import math
import os
import time
from pathlib import Path

from . import __version__, store
from .config import to_yaml
from .context import Context


@functools.lru_cache(maxsize=1)
def _env():
    """One Jinja2 environment per process: it compiles each template once (and
    recompiles one whose file changed: ``auto_reload``)."""
    from jinja2 import Environment, FileSystemLoader, select_autoescape

    return Environment(loader=FileSystemLoader(Path(__file__).parent / "templates"),
                       autoescape=select_autoescape(["html", "j2"]))


def _pct(x):
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * float(x):.2f} %"


def _num(x, unit):
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{float(x):.3f} {unit}"


def sections(ctx: Context) -> list[dict]:
    """Numbers of the feed's stores, each marked when its key is not this run's."""
    out = []
    cmp_path = ctx.output("compare")
    a = store.root_attrs(cmp_path)
    if a:
        rows = [("agreement (both stable + both unstable)", _pct(a.get("agreement_fraction"))),
                ("both stable", _pct(a.get("fraction_both_stable"))),
                ("both unstable", _pct(a.get("fraction_both_unstable"))),
                ("SLOP-only unstable (conservative)", _pct(a.get("fraction_slop_only_unstable"))),
                ("time-domain-only unstable (missed chatter)", _pct(a.get("fraction_timedomain_only_unstable"))),
                ("mean |boundary distance|", _num(a.get("mean_abs_boundary_distance_mm"), "mm")),
                ("mean boundary distance (SLOP - time domain)", _num(a.get("mean_boundary_distance_mm"), "mm")),
                ("median |chatter-frequency error|", _num(a.get("median_abs_frequency_error_hz"), "Hz"))]
        out.append({"title": "SLOP vs time domain", "rows": rows,
                    "stale": "" if a.get("input_key") == ctx.key("compare") else "comparison.zarr"})
    r = store.root_attrs(ctx.output("robust"))
    if r.get("complete"):
        out.append(robust_section(ctx, r))
    s = store.root_attrs(ctx.output("slop"))
    if s:
        h = json.loads(s.get("headline", "{}"))
        out.insert(0, {"title": "SLOP map", "rows": [("unstable share of the grid", _pct(h.get("unstable_share"))),
                                                     ("smallest b_crit", _num(h.get("min_b_crit_mm"), "mm"))],
                       "stale": "" if s.get("input_key") == ctx.key("slop") else "slop.zarr"})
    return out


def robust_section(ctx: Context, attrs: dict) -> dict:
    """The zones' shares and the recommended cuts (robust.zarr, robust.csv)."""
    h = json.loads(attrs.get("headline", "{}"))
    zone = {0: "robustly stable", 1: "unsafe", 2: "unstable", -1: "none on the grid"}
    rows = [("robustly stable", _pct(h.get("robust_share"))), ("unsafe (stable, but chatter coexists)",
                                                               _pct(h.get("unsafe_share"))),
            ("unsafe share of SLOP's stable cuts", _pct(h.get("unsafe_share_of_slop_stable"))),
            ("local stability vs SLOP (same grid)", _pct(h.get("local_vs_slop_agreement")))]
    csv = ctx.feed_dir() / "robust.csv"
    if csv.is_file():
        import pandas as pd

        for k, rec in enumerate(pd.read_csv(csv, comment="#").itertuples()):
            rows.append((("best cut" if k == 0 else f"best in the pocket {rec.pocket_rpm} rpm"),
                         f"{rec.chip_width_mm:g} mm at {rec.spindle_speed_rpm:g} rpm, {rec.removal_rate_cm3_min:.0f} "
                         f"cm3/min (margins checked on {getattr(rec, 'checked_mm', '?')} mm x "
                         f"{getattr(rec, 'checked_rpm', '?')} rpm); SLOP alone: {rec.slop_promise_mm:g} mm ({zone[int(rec.slop_promise_zone)]}), "
                         f"linear lobes: {rec.linear_promise_mm:g} mm ({zone[int(rec.linear_promise_zone)]})"))
    return {"title": "Robust stability (zones, recommended cuts with margins)", "rows": rows,
            "stale": "" if attrs.get("input_key") == ctx.key("robust") else "robust.zarr"}


def study_sections(ctx: Context, embed: bool = True) -> list[dict]:
    """The experiment's studies made at this feed (``studies/<name>.zarr``): their
    definition, headline numbers and figures (``pipeline.study``)."""
    from .plotting import registry
    from .study import headline_text

    out = []
    folder = ctx.experiment_dir / "studies"
    for path in sorted(folder.glob("*.zarr")) if folder.is_dir() else []:
        a = store.root_attrs(path)
        if a.get("stage") != "study" or abs(float(a.get("feed", -1)) - ctx.feed) > 1e-12:
            continue
        h = json.loads(a.get("headline", "{}"))
        defs = json.loads(a.get("definition", "{}"))
        rows = [("kind", a.get("kind", "")), ("points", str(h.get("points", h.get("samples", ""))))]
        rows += [(key, text) for key, text in defs.items()]
        figures = []
        specs = registry()
        for png in sorted(p for p in (folder / f"{a.get('study')}-figures").glob("*.png")
                          if not store.is_temporary(p.name)):  # a killed write's leftover is no figure
            caption = specs[png.stem].caption if png.stem in specs else png.stem
            figures.append({"name": png.stem, "caption": caption,
                            "data": base64.b64encode(png.read_bytes()).decode() if embed else ""})
        out.append({"name": a.get("study", path.stem), "kind": a.get("kind", ""), "rows": rows,
                    "text": headline_text(a.get("kind", ""), h) if a.get("complete") else
                    "not complete: rerun its command to compute the rest", "figures": figures,
                    "path": str(path)})
    return out


def write(ctx: Context, results: dict | None = None) -> Path:
    """Rewrite the report of the run's experiment and feed."""
    from .experiment_store import default_params, differing, describe
    from .plotting import registry

    feed_dir = ctx.feed_dir()
    try:
        log = store.read_json(feed_dir / "stages.json", default={})
    except store.DamagedStore:
        log = {}
    stages = []
    for name, entry in log.items():
        try:
            current = ctx.key(name)
        except KeyError:
            current = None
        stages.append({"name": name, "summary": entry.get("summary", ""), "seconds": entry.get("seconds") or 0.0,
                       "when": entry.get("when", ""),
                       # a study's line is checked by its own section (each study has its own key)
                       "stale": entry.get("key") not in (None, current) and name != "study"})
    figures = []
    folder = feed_dir / "figures"
    for spec in registry().values():
        p = folder / f"{spec.name}.png"
        if not p.is_file():
            continue
        rec = {}
        try:
            rec = store.read_json(folder / f".{spec.stage}-figures.json", default={}) or {}
        except store.DamagedStore:
            pass
        key = ctx.key(spec.stage)
        stale = bool(rec) and not str(rec.get("key", "")).startswith(key)
        figures.append({"name": spec.name, "caption": spec.caption, "stale": stale,
                        "data": base64.b64encode(p.read_bytes()).decode()})
    params = ctx.identity
    defaults = default_params()
    diff = differing(params, defaults)
    page = _env().get_template("report.html.j2").render(
        feed=f"{ctx.feed:g}", experiment_id=ctx.experiment_id, experiment_text=describe(diff),
        root=str(ctx.root), version=__version__, written=time.strftime("%Y-%m-%d %H:%M:%S"),
        index_link=os.path.relpath(ctx.root / "index.html", feed_dir),
        differing=[(k, v, defaults.get(k, "")) for k, v in diff.items()],
        stages=stages, sections=sections(ctx), figures=figures, config=to_yaml(ctx.tree, drop=("stage", "alone")),  # not how the last run started
        studies=study_sections(ctx))
    return store.write_text(feed_dir / "report.html", page)


def write_index(root: Path) -> Path:
    """The experiment index at the store root. The records the catalogue cannot
    trust (``listing``'s ``damaged``) are on it too, each with its folder, its
    problem and the ways out: left off, a damaged experiment would just be
    missing from the page, with nothing to say its folder is still there."""
    from .experiment_store import gc_command, listing

    records, attrs = listing(root)
    rows = []
    for r in records:
        report = Path(r["path"]) / "report.html"
        rows.append({"experiment": r["experiment"], "differs": r["differs"],
                     "feed": "" if math.isnan(r["feed"]) else f"{r['feed']:g}", "complete": r["complete"],
                     "unstable": _pct(r["unstable_share"]), "b_crit": _num(r["min_b_crit_mm"], ""),
                     "agreement": _pct(r["agreement"]),
                     "link": os.path.relpath(report, root) if report.is_file() else ""})
    damaged = [{"folder": os.path.relpath(folder, root), "problem": problem,
                "command": gc_command(root, os.path.relpath(folder, root))}
               for folder, problem in attrs.get("damaged", {}).items()]
    size = attrs.get("total_bytes", 0)
    page = _env().get_template("index.html.j2").render(
        root=str(root), rows=rows, size=f"{size / 1e6:.1f} MB", written=time.strftime("%Y-%m-%d %H:%M:%S"),
        studies=_studies(Path(root)), damaged=damaged)
    return store.write_text(Path(root) / "index.html", page)


def _studies(root: Path) -> list[dict]:
    """Every study of every experiment, for the index: name, link (its section of
    the report of its feed), what it found."""
    from .config import feed_label
    from .experiment_store import Catalog, describe, default_params, differing
    from .study import headline_text

    out = []
    cat = Catalog(root).read()
    for e in cat["experiments"].values():
        folder = root / e["dir"] / "studies"
        for path in sorted(folder.glob("*.zarr")) if folder.is_dir() else []:
            a = store.root_attrs(path)
            if a.get("stage") != "study":
                continue
            report = root / e["dir"] / feed_label(float(a.get("feed", 0.04))) / "report.html"
            h = json.loads(a.get("headline", "{}"))
            text = (f"{a.get('kind', '')} over {', '.join(json.loads(a.get('keys', '[]')))} (experiment: "
                    f"{describe(differing(e['params'], default_params()))}, feed {float(a.get('feed', 0)):g} "
                    f"mm/rev): " + (headline_text(a.get("kind", ""), h) if a.get("complete") else "not complete"))
            out.append({"name": a.get("study", path.stem), "text": text,
                        "link": (os.path.relpath(report, root) + f"#study-{a.get('study', path.stem)}")
                        if report.is_file() else os.path.relpath(path, root)})
    return out


__all__ = ["write", "write_index", "to_yaml"]
