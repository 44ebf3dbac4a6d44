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
import json
import math
import os
import time
from pathlib import Path

from . import __version__, store
from .config import to_yaml
from .context import Context


def _env():
    from jinja2 import Environment, FileSystemLoader, select_autoescape

    return Environment(loader=FileSystemLoader(Path(__file__).parent / "templates"),
                       autoescape=select_autoescape(["html", "j2"]))


def _pct(x):
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * float(x):.2f} %"


def _num(x, unit):
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{float(x):.3f} {unit}"


def _attrs(path: Path) -> dict:
    try:
        return json.loads((path / "zarr.json").read_text()).get("attributes", {})
    except (OSError, ValueError):
        return {}


def sections(ctx: Context) -> list[dict]:
    """Numbers of the feed's stores, each marked when its key is not this run's."""
    out = []
    cmp_path = ctx.output("compare")
    a = _attrs(cmp_path)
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
    s = _attrs(ctx.output("slop"))
    if s:
        h = json.loads(s.get("headline", "{}"))
        out.insert(0, {"title": "SLOP map", "rows": [("unstable share of the grid", _pct(h.get("unstable_share"))),
                                                     ("smallest b_crit", _num(h.get("min_b_crit_mm"), "mm"))],
                       "stale": "" if s.get("input_key") == ctx.key("slop") else "slop.zarr"})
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
                       "when": entry.get("when", ""), "stale": entry.get("key") not in (None, current)})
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
    from .experiment_store import identity_params

    params = identity_params(ctx.cfg)
    defaults = default_params()
    diff = differing(params, defaults)
    page = _env().get_template("report.html.j2").render(
        feed=f"{ctx.feed:g}", experiment_id=ctx.experiment_id, experiment_text=describe(diff),
        root=str(ctx.root), version=__version__, written=time.strftime("%Y-%m-%d %H:%M:%S"),
        index_link=os.path.relpath(ctx.root / "index.html", feed_dir),
        differing=[(k, v, defaults.get(k, "")) for k, v in diff.items()],
        stages=stages, sections=sections(ctx), figures=figures, config=to_yaml(_experiment_config(ctx.cfg)))
    return store.write_text(feed_dir / "report.html", page)


def _experiment_config(cfg):
    """The configuration of the experiment and feed, without what only says how
    this run was started (``stage``, ``alone``: under DVC the last stage run
    would otherwise name the whole report)."""
    from omegaconf import OmegaConf

    return OmegaConf.masked_copy(cfg, [k for k in cfg.keys() if k not in ("stage", "alone")])


def write_index(root: Path) -> Path:
    """The experiment index at the store root."""
    from .experiment_store import table

    df = table(root)
    rows = []
    for r in df.to_dict("records"):
        report = Path(r["path"]) / "report.html"
        rows.append({"experiment": r["experiment"], "differs": r["differs"],
                     "feed": "" if math.isnan(r["feed"]) else f"{r['feed']:g}", "complete": r["complete"],
                     "unstable": _pct(r["unstable_share"]), "b_crit": _num(r["min_b_crit_mm"], ""),
                     "agreement": _pct(r["agreement"]),
                     "link": os.path.relpath(report, root) if report.is_file() else ""})
    size = df.attrs.get("total_bytes", 0)
    page = _env().get_template("index.html.j2").render(
        root=str(root), rows=rows, size=f"{size / 1e6:.1f} MB", written=time.strftime("%Y-%m-%d %H:%M:%S"),
        studies=[])
    return store.write_text(Path(root) / "index.html", page)


__all__ = ["write", "write_index", "to_yaml"]
