"""What a stage gets: the configuration, the SI model, where its experiment
lives, and the keys of every store, derived from the stage declarations.

Keys
----
One place, one style: a stage's inputs are ``{"format": its format, "params":
the values of its declared configuration keys, "needs": the keys of the
stages it needs, ...its extra inputs}``; its key is a short hash of them.
Every store records both (``input`` as JSON, ``input_key``), so a rebuild or a
refusal can say exactly what changed (``differences``). The joint law enters
by its identity (a table by its content, not its path).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

from omegaconf import DictConfig, OmegaConf

from .config import ConfigError, feed_label, plain, resolved, select
from .declared import COORDS
from .model import Model, law_identity


def digest(obj) -> str:
    """Short stable hash of a JSON-able object."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def param_value(cfg: DictConfig, key: str, tree: dict | None = None, joint: dict | None = None):
    """The value of a declared configuration key in a key: plain JSON; the joint
    group (or any key in it) by the law's identity. ``tree``: the resolved
    configuration (``config.resolved(cfg)``) and ``joint``: the law's identity,
    when the caller has them already."""
    if key == "joint" or key.startswith("joint."):
        ident = law_identity(cfg) if joint is None else joint
        return ident if key == "joint" else ident.get(key.split(".", 1)[1])
    return plain(OmegaConf.select(cfg, key) if tree is None else select(tree, key))


def flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def differences(old: dict, new: dict) -> list[str]:
    """What differs between two recorded inputs, key by key, readable."""
    a, b = flat(old or {}), flat(new or {})
    return [f"{k}: {a.get(k, '(absent)')!r} in the store, {b.get(k, '(absent)')!r} now"
            for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


class MissingInput(ConfigError):
    """A stage's input store is missing, stale or incomplete (a stage run with
    ``alone=true`` refuses instead of computing its inputs; README: `alone`)."""


@dataclass
class Context:
    cfg: DictConfig
    model: Model
    root: Path
    experiment_dir: Path
    experiment_id: str
    echo: Callable = print
    notes: list = field(default_factory=list)
    _inputs: dict = field(default_factory=dict, repr=False)  # memo: the configuration does not change
    _memo: dict = field(default_factory=dict, repr=False)  # the resolved configuration, its identity
    #: the shared caches (paths under root) the experiment's catalogue entry records (``run._new_cache``)
    recorded_caches: set = field(default_factory=set, repr=False)

    # -- the configuration, converted once (a run reads it often; it does not change) -----
    @property
    def tree(self) -> dict:
        """The resolved configuration as plain Python (``config.resolved``)."""
        if "tree" not in self._memo:
            self._memo["tree"] = resolved(self.cfg)
        return self._memo["tree"]

    def param(self, key: str):
        """``param_value`` of a declared key."""
        if "joint" not in self._memo:
            self._memo["joint"] = law_identity(self.cfg)
        return param_value(self.cfg, key, self.tree, self._memo["joint"])

    @property
    def identity(self) -> dict:
        """The experiment identity of the configuration (``experiment_store.identity_params``)."""
        if "identity" not in self._memo:
            from .experiment_store import identity_params

            self._memo["identity"] = identity_params(self.cfg, value=self.param)
        return self._memo["identity"]

    # -- the configuration ------------------------------------------------------
    @property
    def feed(self) -> float:
        """Feed per revolution, mm/rev."""
        return float(self.cfg.feed)

    def with_feed(self, feed: float) -> "Context":
        cfg = OmegaConf.merge(self.cfg, {"feed": float(feed)})
        return replace(self, cfg=cfg, _inputs={}, _memo={})

    # -- places -------------------------------------------------------------------
    def feed_dir(self, feed: float | None = None) -> Path:
        return self.experiment_dir / feed_label(self.feed if feed is None else feed)

    def output(self, stage: str) -> Path:
        """The store of a stage for this configuration (where its declaration says)."""
        from stages import registry

        return registry()[stage].store_path(self)

    # -- keys -----------------------------------------------------------------------
    def inputs(self, stage: str) -> dict:
        if stage not in self._inputs:
            self._inputs[stage] = self._make_inputs(stage)
        return self._inputs[stage]

    def _make_inputs(self, stage: str) -> dict:
        from stages import registry

        st = registry()[stage]
        parts = {"format": st.format,
                 "params": {p: self.param(p) for p in (*st.params, *st.private)},
                 "needs": {dep: self.key(dep) for dep in st.needs}}
        if st.inputs is not None:
            parts.update(st.inputs(self))
        return parts

    def key(self, stage: str) -> str:
        return digest(self.inputs(stage))

    def stamp(self, ds, stage: str, *, per_feed: bool | None = None, **attrs):
        """Attach the inputs and key of ``stage``, the configuration it was made
        from and the package version (``stamp_attrs``), and to a per-feed store
        the feed as a scalar coordinate."""
        extra, feed = self.stamp_attrs(stage, per_feed=per_feed, **attrs)
        ds.attrs.update(extra)
        if feed is not None:
            from .store import variable

            ds = ds.assign_coords(feed=variable((), feed, *FEED))
        return ds

    def catalog_entry(self, stage: str, path: Path | None, numbers: dict, *, complete: bool = True,
                      caches: dict | None = None) -> tuple:
        """What ``Catalog.record`` notes of ``stage``'s store at ``path`` (None:
        a stage without one): (stage, this run's feed or None for a store
        shared across feeds, the record, the caches it used)."""
        from stages import registry

        from .experiment_store import store_record

        info = store_record(path, self.key(stage), numbers, complete=complete) if path is not None else \
            {"key": self.key(stage), "complete": True, "numbers": numbers, "bytes": 0}
        return stage, self.feed if registry()[stage].per_feed else None, info, caches

    def record_started(self, stage: str, path: Path) -> None:
        """Note in the catalogue that ``stage``'s store at ``path`` exists and is
        not complete: a sweep's template, written before its first task. A run
        records its stages when they finish; one killed in between (SIGKILL, a
        power cut) never does, and ``list`` showed its experiment with no stage
        at all although its store holds the cuts done so far, which the same
        command resumes."""
        from .experiment_store import Catalog

        Catalog(self.root).record(self.experiment_id, [self.catalog_entry(stage, path, {}, complete=False)])

    def stamp_attrs(self, stage: str, *, per_feed: bool | None = None, **attrs) -> tuple[dict, float | None]:
        """What ``stamp`` attaches: the attributes, and the feed (mm/rev) of the
        scalar coordinate ``feed`` (``FEED``), None for a store shared across
        feeds, which gets the configuration without ``feed`` and ``stage`` (it
        would only name whichever run wrote it last). For stores written
        without xarray (``sweep.template_files``)."""
        from stages import registry

        from . import __version__
        from .config import to_yaml

        st = registry()[stage]
        per_feed = st.per_feed if per_feed is None else per_feed
        inputs = self.inputs(stage)
        config = to_yaml(self.tree, drop=() if per_feed else ("feed", "stage", "alone"))
        out = {"config": config, "pipeline_version": __version__, "stage": stage, "format": st.format,
               "input_key": digest(inputs), "input": json.dumps(inputs, sort_keys=True), **attrs}
        out["experiment"] = self.experiment_id
        if not per_feed:
            return out, None
        out.update({"feed": self.feed, "feed_units": "mm/rev"})
        return out, self.feed


#: the scalar coordinate ``feed`` of a per-feed store: (units, long_name) (``declared.COORDS``)
FEED = COORDS["feed"]


def existing(ctx: Context, stage: str, path: Path):
    """``(dataset, note)``: the store at ``path`` loaded into memory when it is
    whole and was made with this stage's inputs (key and format), else
    ``(None, why not)``: missing, damaged (naming the file) or made from other
    inputs (naming what differs). Call it holding the store's lock."""
    from . import store

    for line in store.recover(path):
        ctx.notes.append(f"{path.name}: {line} (left by a run that died)")
    if not Path(path).exists():
        return None, ""
    try:
        ds = store.open_dataset(path)
    except store.DamagedStore as exc:
        return None, f"{exc}; rebuilt"
    if ds.attrs.get("input_key") == ctx.key(stage):
        return ds, ""
    try:
        old = json.loads(ds.attrs.get("input", "{}"))
    except ValueError:
        old = {}
    diff = differences(old, ctx.inputs(stage)) or ["the store records no readable inputs"]
    return None, f"{Path(path).name} was made from other inputs ({'; '.join(diff[:4])}); rebuilt"


def nearest(ctx: Context, stage: str) -> str:
    """For a new shared cache: how it differs from the closest cache of the same
    stage already in the store (so the user sees why nothing was reused)."""
    from stages import registry

    folder = ctx.root / "cache" / registry()[stage].store
    mine = ctx.inputs(stage)
    best = None
    for p in sorted(folder.glob("*.zarr")) if folder.is_dir() else []:
        try:
            attrs = json.loads((p / "zarr.json").read_text()).get("attributes", {})
            other = json.loads(attrs.get("input", "{}"))
        except (OSError, ValueError):
            continue
        diff = differences(other, mine)
        if diff and (best is None or len(diff) < len(best[1])):
            best = (p.name, diff)
    if best is None:
        return ""
    return f"new cache: the closest one, {best[0]}, differs in {'; '.join(best[1][:3])}"
