"""Reading a tabulated joint law (force-deflection curve of one linear ball
guideway) from a CSV file.

The law is deflection d, measured from the preloaded equilibrium, -> restoring
force F: ``F(0) = 0``, deflection strictly increasing and spanning both sides
of 0. The curve may be non-monotonic away from the equilibrium (snap-through).
``read_joint_table`` returns it in SI units (m, N); the physics
(``pipeline.physics.joints.TabulatedJoint``) takes the arrays and does no I/O.

File format
-----------
- Text in UTF-8, with or without a byte-order mark (as Excel writes "CSV UTF-8").
- Lines starting with ``#`` are comments; a ``#`` also ends a line's data
  (so Excel's ``#N/A`` reads as an empty cell). Blank lines and rows whose
  cells are all empty (``;;`` as Excel exports them) are skipped.
- The first line that is not a comment is the header. The separator is taken
  from it: ``;`` if it contains one, else a tab if it contains one, else ``,``.
  With ``;`` or tab, numbers may use a decimal comma (``-1,5``); with ``,``
  they must use a decimal point. Numbers have no thousands separators: in a ``;`` or tab
  file, cells with a ``,`` and cells with a ``.`` (or one cell with both: ``1.234,5``) are
  refused, since one of the two marks then groups thousands; and a column that rises only
  when its ``1.234`` (or ``1,234``) cells are read as 1234 is refused (German Excel writes
  1014 with a 1000 separator as ``1.014``: read as 1.014 N beside 944 N, the force would
  fall 1000x and pass as a snap-through).
- Surrounding whitespace of names and cells is ignored.

Header: exactly one deflection column and exactly one force column, in any
order, each naming its unit. A name is a quantity and a unit, case-insensitive:

- quantity: ``deflection`` or ``d`` (deflection), ``force`` or ``F`` (force);
  the short names are accepted because with the required unit they cannot be
  mistaken;
- unit as a suffix ``_um``, in brackets ``[um]``, in parentheses ``(um)`` or
  after a slash ``/ um`` (ISO 80000 axis labels).

Examples: ``deflection_um``, ``Deflection [um]``, ``deflection (µm)``,
``Deflection [μm]``, ``d / mm``, ``force_N``, ``Force [kN]``, ``force (kN)``,
``F_N``. Units: deflection ``m``, ``mm``, ``um`` (also ``µm``, ``μm``,
``micron``), ``nm``; force ``N``, ``kN``. Any other column is refused (a
column with an empty name and no values, left by a trailing separator, is
ignored).

Limits (to catch a wrong unit or a corrupted file): every |deflection| <= 1 mm
(an elastic ball contact deflects some tens of micrometres) and the largest
|deflection| >= 0.1 um (a table spanning less is a spring its own linear
ends extend; mm values under a um header read 1000x too small); every |force| <= 1e7 N (ten meganewtons, far above any
guideway's load rating) and not every force 0. At least 3 data rows.

Physics checks: F(0) = 0 (interpolated with the same shape-preserving cubic as
``TabulatedJoint``, tolerance 1e-6 * max |F|), and the force must not fall
with deflection next to the equilibrium (the unloaded slide would be
statically unstable). Falling parts elsewhere (snap-through) are allowed.

Errors
------
Every refusal is a ``JointTableError`` (a ``ValueError``) naming the file,
the line (1-based, as an editor shows it: header and comment lines count) and
the problem. A message shows at most the offending field, with ``repr`` (so an
invisible character such as a byte-order mark shows) and cut to 40
characters; never the contents of other rows. A missing file raises
``FileNotFoundError``.
"""
from __future__ import annotations

import re
import unicodedata
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["JointTableError", "read_joint_table"]

#: unit -> factor to SI, per quantity (keys are casefolded: "µ" folds to "μ")
DEFLECTION_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "μm": 1e-6, "micron": 1e-6, "nm": 1e-9}
FORCE_UNITS = {"n": 1.0, "kn": 1e3}
_ALLOWED = {"deflection": "m, mm, um (also µm, μm, micron), nm", "force": "N, kN"}
_EXAMPLES = {"deflection": "'deflection_um' or 'Deflection [um]'", "force": "'force_N' or 'Force [kN]'"}
_QUANTITIES = {"deflection": "deflection", "d": "deflection", "force": "force", "f": "force"}

#: limits (SI): plausibility, size of the table, F(0) tolerance
MAX_DEFLECTION = 1e-3  # m, on every row
MIN_DEFLECTION_RANGE = 1e-7  # m, on the largest |deflection| (a preloaded ball contact deflects micrometres)
MAX_FORCE = 1e7  # N, on every row
MIN_ROWS = 3
_LIMITS = f"|deflection| <= {MAX_DEFLECTION * 1e3:g} mm and |force| <= {MAX_FORCE:g} N"
F0_TOLERANCE = 1e-6  # relative to max |F|, as TabulatedJoint

_SHOW = 40  # characters of a field shown in a message

_NAME = re.compile(r"""
    (?P<quantity>[^\W\d_]+) \s*          # letters: deflection, force, d, F
    (?: _ \s* (?P<suffix>\S*)            # deflection_um
      | \[ \s* (?P<bracket>[^\]]*?) \s* \]   # Deflection [um]
      | \( \s* (?P<paren>[^)]*?) \s* \)      # deflection (um)
      | / \s* (?P<slash>\S*)             # Deflection / um
    )?""", re.VERBOSE)


class JointTableError(ValueError):
    """A joint table file that cannot be read as a force-deflection law."""


def read_joint_table(path: str | Path, *, mirror: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Read a force-deflection table; return (deflection in m, force in N).

    Both are float64 arrays, deflection strictly increasing and spanning both
    sides of 0, F(0) = 0. See the module docstring for the file format.

    ``mirror=True`` reads a one-sided catalogue curve (compression only, as
    manufacturers print it): deflection >= 0, its first row at deflection 0
    with force 0 (to the F(0) tolerance; it is then set to exactly 0). A
    table starting above 0 is refused rather than completed with a guessed
    origin. The curve is extended to F(-d) = -F(d): a guideway's two opposed
    ball rows respond alike in either direction, so the catalogue's
    compression curve, mirrored, is the restoring force of the pair. The
    result has 2 n - 1 rows for n rows in the file. A table that already
    spans both sides of 0 is refused with ``mirror=True``.
    """
    path = Path(path)
    if not path.is_file():
        where = "" if path.is_absolute() else f" (a relative path is relative to the working directory, {Path.cwd()})"
        raise FileNotFoundError(f"joint table not found: {path}{where}")
    text = _text_lines(path)
    records = [n for n, line in enumerate(text, 1) if line.split("#", 1)[0].strip()]
    if not records:
        raise _refuse(path, None, "empty file: no header line (e.g. 'deflection_um,force_N')")
    header_line = records[0]
    header_text = text[header_line - 1].split("#", 1)[0]
    sep = ";" if ";" in header_text else "\t" if "\t" in header_text else ","
    cells = _read_cells(path, sep, records)
    header, body = cells.iloc[0], cells.iloc[1:]
    columns = _find_columns(path, header_line, header)
    (d_col, d_factor), (f_col, f_factor) = columns["deflection"], columns["force"]
    used = body[[d_col, f_col]]
    keep = (used != "").any(axis=1).to_numpy()  # rows with no value at all are blank rows
    used, lines = used[keep], np.asarray(records[1:])[keep]
    if sep != ",":
        _one_decimal_mark(path, used, lines, header)
    d = _numbers(path, text, used[d_col], lines, header[d_col], d_factor, MAX_DEFLECTION, sep != ",")
    f = _numbers(path, text, used[f_col], lines, header[f_col], f_factor, MAX_FORCE, sep != ",")
    for column, values, factor in ((d_col, d, d_factor), (f_col, f, f_factor)):
        _no_thousands_separators(path, used[column], lines, header[column], values, factor)
    return _check_law(path, d, f, lines, header_line, mirror)


# -- reading --------------------------------------------------------------------------------------

def _refuse(path: Path, where: str | None, problem: str) -> JointTableError:
    """The error for a problem at ``where`` ("line 7", "lines 2-12", None for the whole file)."""
    return JointTableError(f"joint table {path}{', ' + where if where else ''}: {problem}")


def _show(field: str) -> str:
    """A field for a message: repr (invisible characters show), at most 40 characters."""
    return repr(field) if len(field) <= _SHOW else f"{field[:_SHOW]!r}... ({len(field)} characters)"


def _text_lines(path: Path) -> list[str]:
    """The file's lines as an editor shows them (line n is item n - 1)."""
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise _refuse(path, f"line {line}", "the file is not UTF-8 text (in Excel save it as "
                      "'CSV UTF-8')") from None
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def _read_cells(path: Path, sep: str, records: list[int]) -> pd.DataFrame:
    """Every record as stripped strings ("" for an empty or missing cell), the header as
    row 0; row i is line ``records[i]`` of the file, column labels are positions (0-based)."""
    try:
        cells = pd.read_csv(path, sep=sep, header=None, dtype=str, keep_default_na=False,
                            comment="#", skip_blank_lines=True, skipinitialspace=True,
                            encoding="utf-8-sig", engine="python")
    except pd.errors.ParserError as exc:  # "Expected 2 fields in line 7, saw 3"
        found = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", str(exc))
        if found:
            expected, line, saw = found.groups()
            raise _refuse(path, f"line {line}", f"{saw} cells, the header has {expected}") from None
        raise _refuse(path, None, f"not a readable CSV table (pandas: {str(exc)[:100]})") from None
    if len(cells) != len(records):  # a quoted cell spanning lines would shift every row after it
        raise _refuse(path, None, "cannot match the rows to lines: quoted cells spanning lines "
                      "are not supported")
    cells = cells.fillna("").apply(lambda column: column.str.strip())
    # a trailing separator leaves a column with no name and no values: not a column
    return cells.loc[:, (cells != "").any(axis=0)]


def _find_columns(path: Path, header_line: int, header: pd.Series) -> dict[str, tuple[int, float]]:
    """{"deflection": (column label, factor to SI), "force": (...)} from the header names."""
    line = f"line {header_line}"
    expected = ("the header needs exactly one deflection and one force column, "
                "e.g. 'deflection_um,force_N' or 'Deflection [um];Force [kN]'")
    found: dict[str, list[tuple[int, float, str]]] = {"deflection": [], "force": []}
    for i, name in header.items():
        where = f"header column {i + 1} {_show(name)}"
        match = _NAME.fullmatch(re.sub(r"\s+", " ", name).casefold())
        quantity = _QUANTITIES.get(match["quantity"]) if match else None
        if quantity is None:
            hint = (" (is the header missing? the first line that is not a comment must name "
                    "the columns)" if _is_number(name) else "")
            raise _refuse(path, line, f"{where} is neither a deflection nor a force column{hint}; "
                          f"{expected}; extra columns are not allowed")
        unit = next((u for u in match.group("suffix", "bracket", "paren", "slash") if u is not None), "")
        units = DEFLECTION_UNITS if quantity == "deflection" else FORCE_UNITS
        if unit not in units:
            problem = f"unknown unit {_show(unit)}" if unit else "no unit"
            raise _refuse(path, line, f"{where}: {problem}; allowed {quantity} units: "
                          f"{_ALLOWED[quantity]}, e.g. {_EXAMPLES[quantity]}")
        found[quantity].append((i, units[unit], name))
    for quantity, columns in found.items():
        if len(columns) > 1:
            listed = ", ".join(f"{_show(name)} (column {i + 1})" for i, _, name in columns)
            raise _refuse(path, line, f"header: {len(columns)} {quantity} columns: {listed}; {expected}")
    for quantity, columns in found.items():
        if not columns:
            raise _refuse(path, line, f"header: no {quantity} column; {expected}")
    return {quantity: columns[0][:2] for quantity, columns in found.items()}


def _is_number(text: str) -> bool:
    return bool(np.isfinite(pd.to_numeric(pd.Series([text.replace(",", ".")]), errors="coerce")).all())


def _numbers(path: Path, text: list[str], column: pd.Series, lines: np.ndarray, name: str,
             factor: float, limit: float, decimal_comma: bool) -> np.ndarray:
    """The cells of one column in SI as float64, or a refusal naming the first bad cell."""
    numbers = column.str.replace(",", ".", regex=False) if decimal_comma else column
    values = pd.to_numeric(numbers, errors="coerce").to_numpy(dtype=float)
    for raw, value, line in zip(column, values, lines):
        where = f"line {line}"
        cell = f"column {_show(name)}"
        if raw == "":
            comment = " ('#' starts a comment)" if "#" in text[line - 1] else ""
            raise _refuse(path, where, f"{cell}: empty or missing cell{comment}")
        if np.isnan(value) and raw.lower().lstrip("+-") != "nan":
            raise _refuse(path, where, f"{cell}: {_show(raw)} is not a number{_odd_characters(raw)}")
        if not np.isfinite(value):
            raise _refuse(path, where, f"{cell}: {_show(raw)} is not a finite number")
        if abs(value) > limit / factor:  # compared in the file's unit: no overflow
            raise _refuse(path, where, f"{cell}: {_show(raw)} is an implausible magnitude; allowed "
                          f"are {_LIMITS} (is the unit in the header right?)")
    return values * factor


def _one_decimal_mark(path: Path, cells: pd.DataFrame, lines: np.ndarray, header: pd.Series) -> None:
    """A ``;`` or tab file writes its numbers with one decimal mark: cells with a ``,`` and
    cells with a ``.`` in one file mean that one of them is a thousands separator (German
    Excel writes 1234,5 with a 1000 separator as ``1.234,5`` and 1234 as ``1.234``), which
    would read 1000x too small."""
    first = {}
    for column in cells.columns:
        for raw, line in zip(cells[column], lines):
            if "," in raw and "." in raw:
                raise _refuse(path, f"line {line}", f"column {_show(header[column])}: {_show(raw)} has "
                              "both ',' and '.': one of them is a thousands separator; save the table "
                              "without thousands separators (in Excel: a number format without "
                              "'Use 1000 Separator')")
            for mark in ",.":
                if mark in raw and mark not in first:
                    first[mark] = (line, header[column], raw)
    if len(first) == 2:
        (lc, nc, rc), (lp, np_, rp) = first[","], first["."]
        later, earlier = ((lp, np_, rp, "."), (lc, nc, ",")) if lp >= lc else ((lc, nc, rc, ","), (lp, np_, "."))
        raise _refuse(path, f"line {later[0]}", f"column {_show(later[1])}: {_show(later[2])} has a "
                      f"'{later[3]}', but line {earlier[0]} (column {_show(earlier[1])}) a '{earlier[2]}': "
                      "a file with both ',' and '.' in its numbers has a thousands separator (1.234 or "
                      "1,234 for 1234) or mixed decimal marks; save the table with one decimal mark and "
                      "no thousands separators (in Excel: a number format without 'Use 1000 Separator')")


#: a number written with thousands separators: 1.234, -12,345, 1.234.567 (one mark throughout)
_GROUPED = re.compile(r"[+-]?[1-9]\d{0,2}(?:(?P<mark>[.,])\d{3})(?:(?P=mark)\d{3})*")


def _no_thousands_separators(path: Path, column: pd.Series, lines: np.ndarray, name: str,
                             values: np.ndarray, factor: float) -> None:
    """Refuse a column that rises only when its ``1.234`` cells are read as thousands
    (1234): integers with a 1000 separator (944, 1.014, 1.083 read as 944, 1.014, 1.083
    N: a force falling 1000x, which would pass as a snap-through)."""
    if np.all(np.diff(values) > 0):
        return
    grouped = np.array([bool(_GROUPED.fullmatch(raw)) for raw in column])
    if not grouped.any():
        return
    thousands = values.copy()
    for i in np.flatnonzero(grouped):
        thousands[i] = float(column.iloc[i].replace(".", "").replace(",", "")) * factor
    if np.all(np.diff(thousands) > 0):
        i = int(np.flatnonzero(grouped)[0])
        raw = column.iloc[i]
        raise _refuse(path, f"line {lines[i]}", f"column {_show(name)}: {_show(raw)} reads as "
                      f"{float(raw.replace(',', '.')):g}, but the column rises only if it is "
                      f"{raw.replace('.', '').replace(',', '')} with a thousands separator; save the "
                      "table without thousands separators (in Excel: a number format without "
                      "'Use 1000 Separator')")


def _odd_characters(field: str) -> str:
    """Names of the non-ASCII characters of a field (a minus sign U+2212 looks like '-')."""
    odd = sorted({c for c in field if not c.isascii()})
    if not odd:
        return ""
    names = ", ".join(f"U+{ord(c):04X} {unicodedata.name(c, '')}".rstrip() for c in odd[:3])
    return f" (contains {names})"


# -- the law --------------------------------------------------------------------------------------

def _check_law(path: Path, d: np.ndarray, f: np.ndarray, lines: np.ndarray, header_line: int,
               mirror: bool) -> tuple[np.ndarray, np.ndarray]:
    if len(d) == 0:
        raise _refuse(path, f"line {header_line}",
                      f"no data rows after the header; need at least {MIN_ROWS}")
    span = f"lines {lines[0]}-{lines[-1]}"
    if len(d) < MIN_ROWS:
        raise _refuse(path, span, f"{len(d)} data rows; need at least {MIN_ROWS}")
    not_rising = np.flatnonzero(np.diff(d) <= 0)
    if not_rising.size:
        row = not_rising[0] + 1
        raise _refuse(path, f"line {lines[row]}", "deflection must be strictly increasing; this "
                      f"row is not above the row before (line {lines[row - 1]})")
    if np.max(np.abs(d)) < MIN_DEFLECTION_RANGE:
        raise _refuse(path, span, f"largest |deflection| is {np.max(np.abs(d)):.3g} m, below "
                      f"{MIN_DEFLECTION_RANGE:g} m: a preloaded ball contact deflects micrometres (is the "
                      "unit in the header right? mm values under a um header read 1000x too small)")
    if not np.any(f != 0):
        raise _refuse(path, span, "the force is 0 on every row")
    if mirror:
        d, f, lines = _mirror(path, d, f, lines, span)
    elif d[0] >= 0:
        raise _refuse(path, span, "deflection must span both sides of 0, but every deflection is "
                      ">= 0; a one-sided (compression) catalogue curve can be mirrored to the "
                      "symmetric pair of ball rows with mirror=True (config: joint.mirror=true)")
    elif d[-1] <= 0:
        raise _refuse(path, span, "deflection must span both sides of 0, but every deflection is <= 0")
    _check_equilibrium(path, d, f, lines)
    return d.astype(np.float64), f.astype(np.float64)


def _mirror(path: Path, d: np.ndarray, f: np.ndarray, lines: np.ndarray, span: str):
    """F(-d) = -F(d) from rows with d >= 0, the first at d = 0; the line numbers go along."""
    if d[0] < 0:
        where = "spans both sides of 0" if d[-1] > 0 else "has negative deflections"
        raise _refuse(path, span, f"mirror=True (config: joint.mirror=true) needs a one-sided curve "
                      f"with deflection >= 0, but this table {where}; a two-sided table is read "
                      "without mirror")
    if d[0] > 0:
        raise _refuse(path, f"line {lines[0]}", "mirror=True needs the curve to start at "
                      "deflection 0 with force 0, but the first row is above 0 (add a row with "
                      "deflection 0 and force 0 if the curve passes through the origin)")
    if abs(f[0]) > F0_TOLERANCE * np.max(np.abs(f)):
        raise _refuse(path, f"line {lines[0]}", f"force at zero deflection is {f[0]:.4g} N; the "
                      "table is measured from the preloaded equilibrium, so F(0) must be 0")
    f = np.concatenate([[0.0], f[1:]])
    return (np.concatenate([-d[:0:-1], d]), np.concatenate([-f[:0:-1], f]),
            np.concatenate([lines[:0:-1], lines]))


def _check_equilibrium(path: Path, d: np.ndarray, f: np.ndarray, lines: np.ndarray) -> None:
    """F(0) = 0, and the force not falling on the pieces of the table that touch d = 0."""
    from scipy.interpolate import PchipInterpolator  # the interpolant of TabulatedJoint

    f0 = float(PchipInterpolator(d, f)(0.0))
    k = int(np.searchsorted(d, 0.0))  # first row with d >= 0 (0 < k < len(d): d spans 0)
    at_zero = d[k] == 0.0
    where = f"line {lines[k]}" if at_zero else f"lines {lines[k - 1]}-{lines[k]}"
    if abs(f0) > F0_TOLERANCE * np.max(np.abs(f)):
        interpolated = "" if at_zero else " (interpolated)"
        raise _refuse(path, where, f"force at zero deflection is {f0:.4g} N{interpolated}; the table "
                      "is measured from the preloaded equilibrium, so F(0) must be 0")
    # the piece across d = 0, or the pieces on either side of a row at d = 0
    for i in ([k, k - 1] if at_zero else [k - 1]):
        if f[i + 1] < f[i]:
            rows = sorted(lines[i:i + 2])
            raise _refuse(path, f"lines {rows[0]}-{rows[1]}", "falling table: the force decreases "
                          "with deflection at the equilibrium (d = 0), so the unloaded slide would "
                          "be statically unstable; the table must give the restoring force, which "
                          "grows with deflection there (is the sign of the force flipped?)")
