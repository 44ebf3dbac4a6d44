"""``dvc.yaml``, derived from the stage declarations (``python -m pipeline dvc``).

Every declared stage is a DVC stage running ``python -m pipeline stage=NAME
alone=true``: that stage only, its dependencies being DVC's business. Its
DVC output is its record ``<root>/dvc/<stage>.json`` (what it wrote and a
digest of the content, no time stamps), on which the stages that need it
depend; the datasets themselves live in the experiment store, which DVC does
not copy. Params: the configuration keys the stage declares (its key, what
decides a cache's coverage, its private keys), found in the files of
``conf/``; the defaults list of ``conf/config.yaml`` (which option of each
group) for every stage. Code deps: the repository modules the stage imports,
followed through the imports; the joint table, when ``conf/joint/*.yaml``
sets one outside ``conf/joint`` (a CSV in ``conf/joint`` is a dependency
already), and a stage run by DVC refuses a table that is neither
(``untracked_table``). A test checks the committed ``dvc.yaml`` against
``render()``.
"""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
HEADER = ("# Generated from the stage declarations (stages/*.py) by `python -m pipeline dvc > dvc.yaml`;\n"
          "# tests/test_dvc.py checks that it is current. Each stage runs alone (alone=true) and records what\n"
          "# it wrote in <root>/dvc/<stage>.json; the datasets live in the experiment store (README, DVC).\n")


def _module_file(name: str) -> Path | None:
    parts = name.split(".")
    if parts[0] not in ("pipeline", "stages"):
        return None
    p = REPO.joinpath(*parts)
    if (p / "__init__.py").is_file():
        return p / "__init__.py"
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    return None


def code_deps(start: Path) -> list[str]:
    """Repository files imported, transitively, by ``start``."""
    seen, todo = set(), [start]
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        pkg = ".".join(f.relative_to(REPO).with_suffix("").parts)
        if f.name == "__init__.py":
            pkg = pkg.rsplit(".", 1)[0]
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = pkg.split(".")
                    anchor = anchor[:len(anchor) - node.level + (1 if f.name == "__init__.py" else 0)]
                    base = ".".join(anchor + ([node.module] if node.module else []))
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            for name in names:
                parts = name.split(".")
                for i in range(len(parts), 0, -1):  # the module, and the packages above it
                    m = _module_file(".".join(parts[:i]))
                    if m is not None:
                        todo.append(m)
    return sorted(str(p.relative_to(REPO)) for p in seen)


def _params(stage) -> dict[str, list[str] | None]:
    """{conf file: keys (None: the whole file)} of a stage's configuration keys."""
    out: dict[str, list | None] = {"conf/config.yaml": ["defaults"]}
    for key in (*stage.params, *stage.covers, *stage.private, *stage.view_params):
        group, _, rest = key.partition(".")
        folder = CONF / group
        if not folder.is_dir():  # a top-level key of config.yaml
            out["conf/config.yaml"].append(group)
            continue
        for option in sorted(folder.glob("*.yaml")):
            rel = str(option.relative_to(REPO))
            if not rest:
                out[rel] = None
            elif out.get(rel, []) is not None:
                top = rest.split(".")[0]
                out.setdefault(rel, [])
                if top not in out[rel]:
                    out[rel].append(top)
    return out


def _tables() -> list[str]:
    """Joint tables set in ``conf/joint/*.yaml`` outside ``conf/joint`` (a CSV there is a
    dependency already): dependencies of the stages that use the joint law, so that an
    edited table reruns them (``table: ???``, the shipped value, adds none)."""
    import yaml

    out = []
    for option in sorted((CONF / "joint").glob("*.yaml")):
        table = (yaml.safe_load(option.read_text()) or {}).get("table")
        if not isinstance(table, str) or table in ("???", ""):
            continue
        path = Path(table) if Path(table).is_absolute() else REPO / table
        try:
            path.resolve().relative_to((CONF / "joint").resolve())
            continue
        except ValueError:
            out.append(table)
    return out


def untracked_table(cfg) -> str | None:
    """Under ``dvc repro`` (DVC sets ``DVC_STAGE`` and ``DVC_ROOT`` for a stage's command):
    why the stage's joint table is not one of its dependencies in ``dvc.yaml`` (DVC would
    then not rerun the stage when the table changes, and keep its old result), or None."""
    import os

    import yaml

    stage, root = os.environ.get("DVC_STAGE"), os.environ.get("DVC_ROOT")
    table = cfg.joint.get("table") if "joint" in cfg else None
    if not stage or not root or not isinstance(table, str):
        return None
    root = Path(root).resolve()
    try:
        deps = yaml.safe_load((root / "dvc.yaml").read_text())["stages"][stage.split("@")[0]].get("deps", [])
    except (OSError, KeyError, TypeError, yaml.YAMLError):
        return None  # not our dvc.yaml: nothing to compare with
    if "conf/joint" not in deps:
        return None  # the stage reads the law through the records of the stages it needs
    path = Path(table).resolve()
    for dep in deps:
        dep_path = (root / str(dep)).resolve()
        if path == dep_path or dep_path in path.parents:
            return None
    return (f"joint.table={table}: under dvc repro the table must be a dependency of stage {stage!r} in "
            "dvc.yaml, or DVC keeps the stage's old result when the file changes; put the CSV in "
            "conf/joint/ (a dependency of every stage that uses the joint law), or set "
            "conf/joint/tabulated.yaml's table to it and regenerate dvc.yaml "
            "(python -m pipeline dvc > dvc.yaml)")


def render() -> str:
    from stages import registry

    lines = [HEADER, "vars:", "  - conf/store/default.yaml:root", "", "stages:"]
    for name, st in registry().items():
        lines.append(f"  {name}:")
        lines.append(f"    cmd: python -m pipeline stage={name} alone=true")
        deps = code_deps(REPO / "stages" / f"{name}.py") + [f"${{root}}/dvc/{dep}.json" for dep in st.needs]
        if "joint" in st.params:
            deps.append("conf/joint")  # a tabulated law's CSV may live beside its YAML
            deps += _tables()  # or where conf/joint/tabulated.yaml says
        lines.append("    deps:")
        lines += [f"      - {d}" for d in deps]
        lines.append("    params:")
        for rel, keys in _params(st).items():
            if keys is None:
                lines.append(f"      - {rel}:")
            else:
                lines.append(f"      - {rel}:")
                lines += [f"          - {k}" for k in keys]
        lines.append("    outs:")
        lines.append(f"      - ${{root}}/dvc/{name}.json:")
        lines.append("          cache: false")
        if st.dvc_metrics:
            lines.append("    metrics:")
            for m in st.dvc_metrics:
                lines += [f"      - ${{root}}/{m}:", "          cache: false"]
        if st.dvc_plots:
            lines.append("    plots:")
            for m in st.dvc_plots:
                lines += [f"      - ${{root}}/{m}:", "          cache: false", "          x: spindle_speed_rpm"]
        lines.append("")
    return "\n".join(lines)
