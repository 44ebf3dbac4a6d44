"""Per-feed HTML report (feed-<h>/report.html), readable offline.

Every run appends what its stages did to ``feed-<h>/stages.json`` (the last
result of each stage, with its wall time and date) and rewrites the report from
it: the configuration, the summary numbers of every stage (loads computed vs
reused, SLOP and comparison fractions, impact resonances), timings, and every
figure of that feed (relative links into ``figures/``).
"""
from __future__ import annotations

import html
import json
import time
from pathlib import Path

from . import __version__, store
from .config import to_yaml

CAPTIONS = {
    "fig05": "Fig. 5: linear lobe diagram at one load",
    "fig06": "Fig. 6: joint stiffness vs deflection",
    "fig10": "Fig. 10: per-load lobe diagrams and the synthesized SLOP map",
    "fig12": "Fig. 12: simulated impact compliances",
    "fig13": "Fig. 13: time-domain maximal deflection",
    "fig14": "Fig. 14: SLOP vs time domain",
    "fig15": "Fig. 15: chatter-frequency maps, SLOP and time domain",
    "fig16": "Fig. 16: surface b_lim(load, spindle speed)",
    "fig17": "Fig. 17: SLOP for several feeds",
    "fig18": "Fig. 18: SLOP vs linear lobes over a wide speed range",
}


def _jsonable(numbers: dict) -> dict:
    out = {}
    for k, v in numbers.items():
        try:
            json.dumps(v)
            out[k] = v
        except TypeError:
            out[k] = float(v) if hasattr(v, "__float__") else str(v)
    return out


def record(cfg, results: dict) -> Path:
    """Merge this run's stage results into feed-<h>/stages.json."""
    path = store.feed_dir(cfg) / "stages.json"
    log = json.loads(path.read_text()) if path.exists() else {}
    now = time.strftime("%Y-%m-%d %H:%M:%S")
    for name, res in results.items():
        log[name] = {"summary": res.summary, "seconds": res.numbers.get("seconds"), "when": now,
                     "outputs": [str(p) for p in res.outputs], "numbers": _jsonable(res.numbers)}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(log, indent=1))
    return path


def write(cfg, results: dict) -> Path:
    """Record ``results`` and rewrite the report of the current feed."""
    log = json.loads(record(cfg, results).read_text())
    feed_dir = store.feed_dir(cfg)
    esc = html.escape
    rows = "".join(
        f"<tr><td>{esc(name)}</td><td>{esc(entry['summary'])}</td>"
        f"<td class=n>{entry['seconds']:.2f}</td><td>{esc(entry['when'])}</td></tr>"
        for name, entry in log.items() if entry.get("seconds") is not None)
    figures = sorted((feed_dir / "figures").glob("*.png"))
    figs = "".join(
        f"<figure><img src=\"figures/{esc(p.name)}\" alt=\"{esc(p.stem)}\">"
        f"<figcaption>{esc(CAPTIONS.get(p.stem[:5], p.stem))} ({esc(p.name)})</figcaption></figure>"
        for p in figures)
    comparison = store.open_dataset(store.path_of(cfg, "comparison"))
    numbers = ""
    if comparison is not None:
        a = comparison.attrs
        items = [("agreement (both stable + both unstable)", a.get("agreement_fraction"), "%"),
                 ("both stable", a.get("fraction_both_stable"), "%"),
                 ("both unstable", a.get("fraction_both_unstable"), "%"),
                 ("SLOP-only unstable (conservative)", a.get("fraction_slop_only_unstable"), "%"),
                 ("time-domain-only unstable (missed chatter)", a.get("fraction_timedomain_only_unstable"), "%"),
                 ("mean |boundary distance|", a.get("mean_abs_boundary_distance_mm"), "mm"),
                 ("mean boundary distance (SLOP - time domain)", a.get("mean_boundary_distance_mm"), "mm"),
                 ("median |chatter-frequency error|", a.get("median_abs_frequency_error_hz"), "Hz")]
        numbers = "<h2>SLOP vs time domain</h2><table>" + "".join(
            f"<tr><td>{esc(label)}</td><td class=n>"
            + (f"{100 * value:.2f} %" if unit == "%" else f"{value:.3f} {unit}") + "</td></tr>"
            for label, value, unit in items if value is not None) + "</table>"
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>SLOP report, feed {float(cfg.feed):g} mm/rev</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 1300px; }}
table {{ border-collapse: collapse; margin-bottom: 1.5em; }}
td, th {{ border: 1px solid #ccc; padding: 4px 8px; vertical-align: top; font-size: 90%; }}
td.n {{ text-align: right; white-space: nowrap; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; border: 1px solid #ddd; }}
pre {{ background: #f6f6f6; padding: 1em; font-size: 85%; }}
</style></head><body>
<h1>SLOP report: feed {float(cfg.feed):g} mm/rev</h1>
<p>pipeline {esc(__version__)}, written {esc(time.strftime('%Y-%m-%d %H:%M:%S'))}; store root
<code>{esc(str(store.root(cfg)))}</code>.</p>
<h2>Stages (last run of each)</h2>
<table><tr><th>stage</th><th>what it did</th><th>wall s</th><th>when</th></tr>{rows}</table>
{numbers}
<h2>Figures</h2>
{figs or '<p>No figures yet: run stage=figures.</p>'}
<h2>Configuration of this run</h2>
<pre>{esc(to_yaml(cfg))}</pre>
</body></html>
"""
    out = feed_dir / "report.html"
    out.write_text(page)
    return out
