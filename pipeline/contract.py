"""Check a store root against the dataset contract (``docs/contract.md``).

    python -m pipeline check [ROOT]        (or python -m pipeline.contract [ROOT]; default: the store root)

One line per problem and a closing summary line (``N stores checked, M
problems``); exit 1 when any point fails, 0 when all hold, 2 when there is
nothing to check. Checked: every store can prove it is whole (its manifest;
for a sweep, its metadata and every block marked done), the dimensions,
variables and units of its kind as its stage declares them (``stores``: derived
from ``Stage.variables``, the tables the writers read; no variable is listed
here), the units of the shared coordinates, ``units`` and ``long_name`` on every
variable and coordinate, the recorded configuration, version, inputs, key and
format; the catalogue is readable and names every experiment folder; every
JSON file of the root the contract names (``JSON_FILES``: the catalogue,
each experiment's ``experiment.json``, each feed's ``stages.json``, the
figures' records, ``rates.json``, ``dvc/*.json``) is readable JSON of its
shape, each problem naming the file; every experiment's record has the
parameters that give its id and that its stores were computed with (their
``config``), and so has every entry of the catalogue. Nothing is changed (a damaged sweep
block is only reported).
"""
from __future__ import annotations

import functools
import json
import sys
from pathlib import Path

from .declared import COORDS

ATTRS = ("config", "pipeline_version", "input", "input_key", "format", "stage", "experiment")


def is_sweep(kind: str) -> bool:
    """Whether the stores of ``kind`` are written block by block (a sweep,
    ``pipeline.sweep``): checked by their metadata and done blocks. Derived
    from the stage's declaration: a sweep's table is ``sweep.table(...)``,
    whose ``done`` is declared on the sweep's dims."""
    from .sweep import table

    return stores()[kind]["vars"].get("done") == table({})["done"]


@functools.cache
def stores() -> dict[str, dict]:
    """The contract, by kind of store, derived from the stage declarations
    (``stages/*.py``; nothing of it is kept here): each stage's store (a study's:
    ``study``), its table of variables (``Stage.variables``: the table its
    writer reads, ``pipeline.declared``), the dims its stores all have (those
    of the variables declared without a ``when``), the stage that
    writes it and where (its ``scope``)."""
    from stages import registry

    out = {}
    for st in registry().values():
        if st.variables:
            out[st.store or st.name] = {"stage": st.name, "scope": st.scope, "vars": dict(st.variables),
                                        # the dims every such store has: those of the variables it always holds
                                        "dims": set().union(*(v.dims for v in st.variables.values() if v.when is None))}
    return out


#: the units of the shared coordinates, checked wherever a store has one (``declared.COORDS``)
COORD_UNITS = {name: units for name, (units, _) in COORDS.items()}


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _shape_catalog(d) -> str | None:
    from .experiment_store import FORMAT

    if not isinstance(d, dict):
        return "not a JSON object"
    if d.get("format") != FORMAT:
        return f"format {d.get('format')!r}, expected {FORMAT}"
    exps = d.get("experiments")
    if not isinstance(exps, dict):
        return "no 'experiments' object"
    for eid, e in exps.items():
        if not isinstance(e, dict) or not isinstance(e.get("dir"), str) or not isinstance(e.get("params"), dict):
            return f"experiment {eid!r} has no 'dir' and 'params'"
        for part in ("feeds", "stages", "caches"):
            if not isinstance(e.get(part, {}), dict):
                return f"experiment {eid!r}: {part!r} is not an object"
    if not isinstance(d.get("caches", {}), dict):
        return "'caches' is not an object"
    return None


def _shape_experiment(d) -> str | None:
    if not isinstance(d, dict) or not isinstance(d.get("id"), str) or not isinstance(d.get("params"), dict):
        return "not an experiment's identity ({\"id\", \"params\", \"created\"})"
    return None


def _shape_stages(d) -> str | None:
    if not isinstance(d, dict):
        return "not a JSON object of stages"
    for name, entry in d.items():
        if not isinstance(entry, dict) or "summary" not in entry or "key" not in entry:
            return f"stage {name!r}: not a record with 'summary' and 'key'"
    return None


def _shape_figures(d) -> str | None:
    if not isinstance(d, dict) or not isinstance(d.get("key"), str) or not isinstance(d.get("files"), dict):
        return "not a figures record ({\"key\", \"files\": {png: hash}})"
    return None


def _shape_rates(d) -> str | None:
    if not isinstance(d, dict) or not _number(d.get("steps_per_second_per_worker")):
        return "no number 'steps_per_second_per_worker'"
    return None


def _shape_dvc(d) -> str | None:
    if not isinstance(d, dict) or not isinstance(d.get("stage"), str) or not isinstance(d.get("written"), dict):
        return "not a stage's DVC record ({\"stage\", \"experiment\", \"key\", \"written\"})"
    return None


def _shape_metrics(d) -> str | None:
    if not isinstance(d, dict) or not all(_number(v) for v in d.values()):
        return "not a JSON object of numbers"
    return None


#: the JSON files of a store root (docs/contract.md): where they are (globs relative to the root; an
#: experiment's folder is the root or ``experiments/<name>``), the shape each must have, and what a
#: damaged one costs (said with the problem)
JSON_FILES = {
    "catalog.json": (("catalog.json",), _shape_catalog, "the next run rebuilds it from the stores"),
    "experiment.json": (("experiment.json", "experiments/*/experiment.json"), _shape_experiment,
                        "a catalogue rebuilt from the stores would leave this experiment out"),
    "stages.json": (("feed-*/stages.json", "experiments/*/feed-*/stages.json"), _shape_stages,
                    "the next run of this feed starts it afresh"),
    "figures record": (("feed-*/figures/.*-figures.json", "experiments/*/feed-*/figures/.*-figures.json",
                        "studies/*-figures/.*-figures.json", "experiments/*/studies/*-figures/.*-figures.json"),
                       _shape_figures, "the next run of its stage draws the figures again"),
    "rates.json": (("rates.json",), _shape_rates, "cost estimates use the default throughput until a sweep "
                                                  "measures it again"),
    "dvc/metrics.json": (("dvc/metrics.json",), _shape_metrics, "the next `dvc repro` of compare rewrites it"),
    "dvc record": (("dvc/*.json",), _shape_dvc, "the next `dvc repro` of its stage rewrites it"),
}


def check_json(root: Path) -> list[str]:
    """The JSON files of ``JSON_FILES`` under ``root``: readable JSON of their
    shape (one problem per file, naming it); every ``experiment.json`` one
    that can be trusted (``experiment_store.record_problem``: its parameters
    give its id, its folder's stores were computed with them), every entry of
    a readable catalogue too (its parameters give its id), and every
    experiment folder with an ``experiment.json`` listed in it."""
    from . import store
    from .experiment_store import CATALOG, EXPERIMENT, experiment_id, experiment_stores, record_problem

    root = Path(root)
    problems, seen, parsed = [], set(), {}
    for kind, (patterns, shape, cost) in JSON_FILES.items():
        for pattern in patterns:
            for path in sorted(root.glob(pattern)):
                if path in seen or not path.is_file():
                    continue
                seen.add(path)
                try:
                    data = json.loads(path.read_text(encoding="utf-8"))
                except (OSError, ValueError, UnicodeDecodeError) as exc:
                    problems.append(f"{path}: not readable JSON ({exc}); {cost}")
                    continue
                reason = shape(data)
                if reason is not None:
                    problems.append(f"{path}: {reason}; {cost}")
                    continue
                parsed[path] = data
    for path, info in parsed.items():  # an experiment's record: its parameters give its id, its stores agree
        if path.name == EXPERIMENT:
            folder = path.parent
            stores = [(z.relative_to(folder).as_posix(), store.root_attrs(z)) for z in experiment_stores(folder)]
            reason = record_problem(info, stores)
            if reason is not None:
                problems.append(f"{path}: experiment folder {folder}: {reason}")
    cat = parsed.get(root / CATALOG)
    if cat is not None:
        for eid, entry in cat["experiments"].items():
            if experiment_id(entry["params"]) != eid:
                problems.append(f"{root / CATALOG}: experiment {eid} ({entry['dir']}): its parameters give the id "
                                f"{experiment_id(entry['params'])}: the entry was changed; the next run rebuilds "
                                "the catalogue from the experiments' records")
        dirs = {e["dir"] for e in cat["experiments"].values()} | set(cat.get("damaged") or {})
        for exp in [root / EXPERIMENT, *sorted((root / "experiments").glob(f"*/{EXPERIMENT}"))]:
            if exp.is_file():
                rel = exp.parent.relative_to(root).as_posix() or "."
                if rel not in dirs:
                    problems.append(f"{exp}: experiment not in the catalogue (the next run adds it)")
    return problems


def _kind(path: Path) -> str | None:
    name = path.name[:-len(".zarr")]
    kinds = stores()
    if path.parent.name == "studies":
        return "study"
    if path.parent.parent.name == "cache":
        kind = path.parent.name
        return kind if kinds.get(kind, {}).get("scope") == "cache" else None
    return name if name in kinds and kinds[name]["scope"] != "cache" else None


def check_store(path: Path, kind: str) -> list[str]:
    from . import store, sweep

    spec = stores()[kind]
    problems, man = [], None
    try:
        if is_sweep(kind):
            variables = [v for v in spec["vars"] if v != "done"]
            st = sweep.state(path, variables, repair=False)
            for (rows, cols), names in st.damaged:
                problems.append(f"{path}: block chip_width[{rows.start}:{rows.stop}], spindle_speed"
                                f"[{cols.start}:{cols.stop}] is marked done but damaged ({', '.join(names)}); "
                                "the next run of its stage recomputes it")
        else:
            man = store.verify(path)
        ds = store.open_zarr(path, man, chunks=None)
    except store.DamagedStore as exc:
        return [str(exc)]
    except Exception as exc:  # noqa: BLE001 - report any failure to open
        return [f"{path}: cannot be opened as a zarr dataset ({type(exc).__name__}: {exc})"]
    problems += _metadata_agrees(path)
    for name in ds.variables:  # every chunk's CRC-32C: a chunk changed with its manifest entry is still found
        try:
            ds[name].values
        except store.DamagedStore as exc:  # a chunk's CRC-32C (store.open_zarr): names the chunk and the remedy
            problems.append(f"{path}: {name} cannot be read: {exc.file}: {exc.reason}")
        except Exception as exc:  # noqa: BLE001 - any failure to read is the problem
            problems.append(f"{path}: {name} cannot be read ({type(exc).__name__}: {exc}); the next run of its "
                            "stage computes the store again")
    missing = spec["dims"] - set(ds.dims)
    if missing:
        problems.append(f"{path}: missing dims {sorted(missing)}")
    for name, unit in COORD_UNITS.items():
        if name in ds.coords and ds[name].attrs.get("units") != unit:
            problems.append(f"{path}: coordinate {name} units {ds[name].attrs.get('units')!r}, expected {unit!r}")
    # each variable's dims: its declared dims, after all of the point dims where it declares them to lead (a
    # study's, the dims of its done) or, in a cache, after an optional branch dim (a joint law with several
    # stable static branches); units as declared
    lead = {"branch"} if spec["scope"] == "cache" else set()
    points = tuple(ds["done"].dims) if "done" in ds.variables else ()
    for name, var in spec["vars"].items():
        if name not in ds.variables:
            if var.when is None:
                problems.append(f"{path}: missing variable {name}")
            continue
        got = ds[name].dims
        need = points if var.lead == "points" else ()
        own, before = got[len(got) - len(var.dims):], got[:len(got) - len(var.dims)]
        if own != tuple(var.dims) or before[:len(need)] != need or not set(before[len(need):]) <= lead:
            problems.append(f"{path}: {name} has dims {got}, expected {need + tuple(var.dims)}"
                            + (f" after any of {sorted(lead)}" if lead else ""))
        if ds[name].attrs.get("units") != var.units:
            problems.append(f"{path}: {name} units {ds[name].attrs.get('units')!r}, expected {var.units!r}")
    for name in ds.data_vars:
        if name not in spec["vars"]:
            problems.append(f"{path}: variable {name} is not one of a {kind} store's (docs/contract.md)")
    for name, var in ds.variables.items():
        for attr in ("units", "long_name"):
            if not isinstance(var.attrs.get(attr), str) or not var.attrs[attr].strip():
                problems.append(f"{path}: {name} has no {attr}")
        if "flag_values" in var.attrs and "flag_meanings" not in var.attrs:
            problems.append(f"{path}: {name} has flag_values but no flag_meanings")
    for attr in ATTRS:
        if attr not in ds.attrs:
            problems.append(f"{path}: no {attr!r} attribute")
    try:
        json.loads(ds.attrs.get("input", "{}"))
    except ValueError:
        problems.append(f"{path}: attribute 'input' is not JSON")
    stage = spec["stage"]
    if "stage" in ds.attrs and ds.attrs["stage"] != stage:
        problems.append(f"{path}: attribute 'stage' is {ds.attrs['stage']!r}, expected {stage!r} (a {kind} store)")
    if "format" in ds.attrs and (not isinstance(ds.attrs["format"], int) or isinstance(ds.attrs["format"], bool)):
        problems.append(f"{path}: attribute 'format' is {ds.attrs['format']!r}, not a format number")
    if spec["scope"] == "feed":
        problems += _feed_agrees(path, ds)
    return problems


def _feed_agrees(path: Path, ds) -> list[str]:
    """A per-feed store: its scalar coordinate ``feed`` and attributes ``feed``,
    ``feed_units`` there, and its feed the one of its folder (``feed-<h>``; a
    store copied into another feed's folder would be loaded as that feed)."""
    problems = []
    if "feed" not in ds.coords or ds["feed"].ndim != 0:
        problems.append(f"{path}: no scalar coordinate feed")
    for attr in ("feed", "feed_units"):
        if attr not in ds.attrs:
            problems.append(f"{path}: no {attr!r} attribute")
    if ds.attrs.get("feed_units", "mm/rev") != "mm/rev":
        problems.append(f"{path}: attribute 'feed_units' is {ds.attrs['feed_units']!r}, expected 'mm/rev'")
    from .config import feed_of_label, stored_feeds

    folder = path.parent.name
    expected = feed_of_label(folder)
    if expected is None:
        return problems + [f"{path}: a per-feed store outside a feed-<h> folder"]
    for what, value in stored_feeds(ds).items():
        if value != expected:
            problems.append(f"{path}: {what} is {value!r}, but the store is in {folder}: it holds another "
                            "feed's results (copied or moved); load would give them for this feed")
    return problems


def _metadata_agrees(path: Path) -> list[str]:
    """Every array's own ``zarr.json`` against its entry in the root's
    consolidated metadata, which is what xarray reads: an attribute (say
    ``units``) changed in one of them only is a store that reads differently
    by the way it is opened."""
    try:
        root = json.loads((path / "zarr.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return []  # reported when the store is opened
    consolidated = ((root.get("consolidated_metadata") or {}).get("metadata") or {}) if isinstance(root, dict) else {}
    problems = []
    for rel, meta in sorted(consolidated.items()):
        try:
            own = json.loads((path / rel / "zarr.json").read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            problems.append(f"{path}: {rel}/zarr.json cannot be read ({type(exc).__name__}) but the root's "
                            "consolidated metadata lists it")
            continue
        differ = sorted(k for k in set(own) | set(meta) if own.get(k) != meta.get(k))
        if differ:
            problems.append(f"{path}: {rel}/zarr.json disagrees with the root's consolidated metadata in "
                            f"{', '.join(differ)} (edited in one of them)")
    return problems


def check(root: Path) -> tuple[int, list[str]]:
    """(stores checked, problems) of a store root."""
    from .experiment_store import CATALOG

    root = Path(root)
    found = sorted((p, _kind(p)) for p in root.rglob("*.zarr")
                   if p.is_dir() and ".tmp-" not in p.name and ".old-" not in p.name and ".meta-" not in p.name)
    found = [(p, k) for p, k in found if k is not None]
    problems = []
    for path, kind in found:
        problems += check_store(path, kind)
    if found and not (root / CATALOG).exists():
        problems.append(f"{root / CATALOG}: missing (the next run rebuilds it from the stores)")
    problems += check_json(root)
    return len(found), problems


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    from .experiment_store import find_root

    root = find_root(argv[0] if argv else None)
    if not root.is_dir():
        print(f"check: no store at {root}")
        return 2
    n, problems = check(root)
    if not n:
        print(f"check: no contract stores under {root}")
        return 2
    for line in problems:
        print(line)
    from .store import leftover_note, leftovers_under

    for path in leftovers_under(root, remove=False):  # harmless: said, not counted
        print(f"note: {leftover_note(path)}")
    print(f"check: {n} stores checked, {len(problems)} problems")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
