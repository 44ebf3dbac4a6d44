"""What the stores hold, declared once: the table of each store's data
variables, which the code writing the store reads, and from which the
contract check (``pipeline.contract``, docs/contract.md) is derived, so the
two cannot disagree.

A table maps a variable's name to ``Var(dims, units, long_name)``. A stage
names its store's table in its declaration (``Stage.variables``,
``stages/*.py``); the writer builds the store's variables from the same table
(``data_vars``), which refuses a variable the table does not declare and a
declared one missing. ``dims`` are the variable's own: a cache store
(linearization, lobes) leads them with ``branch`` when a joint law gives
several stable static branches, a study's per-point ones with all of its
point dims (``lead="points"``). ``long_name`` may
hold ``{fields}`` the writer fills in. ``when`` says in words when a store
holds the variable (None: always).

This module imports nothing heavy: the sweep's workers import it.
"""
from __future__ import annotations

from typing import NamedTuple


class Var(NamedTuple):
    dims: tuple[str, ...]
    units: str
    long_name: str
    #: when the store holds the variable, in words (None: always)
    when: str | None = None
    #: "points": its dims are led by all of the store's point dims (a study's, those of its ``done``);
    #: None: by none (but a cache's optional ``branch``)
    lead: str | None = None


#: the coordinates the stores share: name -> (units, long_name); the contract checks their units in every store
COORDS = {
    "load": ("N", "tool X-force (static operating point)"),
    "chip_width": ("mm", "chip width"),
    "spindle_speed": ("rpm", "spindle speed"),
    "frequency": ("Hz", "frequency"),
    "feed": ("mm/rev", "feed per revolution"),  # the scalar coordinate of a per-feed store
}


def coord(name: str, values):
    """The coordinate ``name`` along its own dim, with its declared units and long_name (``COORDS``)."""
    from .store import variable

    return variable((name,), values, *COORDS[name])


def data_vars(table: dict, values: dict, *, lead: tuple = (), attrs: dict | None = None, **fields) -> dict:
    """A store's data variables from its table: ``values`` by name, exactly the
    variables the table declares (one with a ``when`` may be left out), in the
    table's order, each with the table's dims (after ``lead``), units and
    long_name (filled with ``fields`` when given); ``attrs``: more attributes by
    name (flags)."""
    from .store import variable

    unknown = [n for n in values if n not in table]
    missing = [n for n, v in table.items() if v.when is None and n not in values]
    if unknown or missing:
        raise ValueError(f"the store's variables are not its table's: undeclared {unknown}, missing {missing} "
                         "(declare a variable in the table its writer and the contract read)")
    attrs = attrs or {}
    return {name: variable(tuple(lead) + tuple(v.dims), values[name], v.units,
                           v.long_name.format(**fields) if fields else v.long_name, **attrs.get(name, {}))
            for name, v in table.items() if name in values}


def of_dtypes(table: dict, dims: tuple | None = None) -> dict:
    """A table of ``name -> (dtype, units, long_name)`` on ``dims`` (a sweep's),
    or of ``name -> (dtype, units, long_name, dims)`` (a study's per-point
    variables, their dims after the point dims) as ``Var``s."""
    return {name: Var(tuple(entry[3]) if dims is None else tuple(dims), entry[1], entry[2])
            for name, entry in table.items()}
