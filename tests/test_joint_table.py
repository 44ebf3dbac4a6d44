"""Reading tabulated joint laws from CSV files (pipeline.joint_table)."""
import re
import warnings

import numpy as np
import pytest

from pipeline.joint_table import JointTableError, read_joint_table
from pipeline.physics.joints import TabulatedJoint

#: a small symmetric curve, deflection in um and force in N
D_UM = [-2.0, -1.0, 0.0, 1.0, 2.0]
F_N = [-110.0, -60.0, 0.0, 60.0, 110.0]


def write(tmp_path, text, name="joint.csv", encoding="utf-8"):
    path = tmp_path / name
    path.write_text(text, encoding=encoding)
    return path


def table(header="deflection_um,force_N", rows=None, sep=","):
    rows = rows if rows is not None else [(f"{d:g}", f"{f:g}") for d, f in zip(D_UM, F_N)]
    return "\n".join([header] + [sep.join(row) for row in rows]) + "\n"


def refused(path, match, **kw):
    with pytest.raises(JointTableError, match=match) as info:
        read_joint_table(path, **kw)
    message = str(info.value)
    assert str(path) in message  # every refusal names the file
    return message


def expected():
    return np.array(D_UM) * 1e-6, np.array(F_N)


def test_reads_si_float64_arrays(tmp_path):
    d, f = read_joint_table(write(tmp_path, table()))
    assert d.dtype == f.dtype == np.float64
    np.testing.assert_array_equal(d, expected()[0])
    np.testing.assert_array_equal(f, expected()[1])
    TabulatedJoint(d, f)  # the physics accepts what the reader returns


def test_swapped_columns_read_by_name(tmp_path):
    normal = read_joint_table(write(tmp_path, table(), "normal.csv"))
    rows = [(f"{f:g}", f"{d:g}") for d, f in zip(D_UM, F_N)]
    swapped = read_joint_table(write(tmp_path, table("force_N,deflection_um", rows), "swapped.csv"))
    for a, b in zip(normal, swapped):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("header,message", [
    ("force_N,force_kN", r"2 force columns: 'force_N' \(column 1\), 'force_kN' \(column 2\)"),
    ("deflection_m,deflection_um", r"2 deflection columns: 'deflection_m' \(column 1\), 'deflection_um'"),
    ("deflection_um,deflection_um", "2 deflection columns"),
])
def test_two_columns_of_one_kind_refused(tmp_path, header, message):
    refused(write(tmp_path, table(header)), "line 1: header: " + message)


def test_missing_force_column_refused(tmp_path):
    text = "deflection_um\n-1\n0\n1\n"
    refused(write(tmp_path, text), "line 1: header: no force column")


def test_extra_column_refused_by_name(tmp_path):
    rows = [(f"{d:g}", f"{f:g}", "20") for d, f in zip(D_UM, F_N)]
    refused(write(tmp_path, table("deflection_um,force_N,temperature_C", rows)),
            r"header column 3 'temperature_C' is neither a deflection nor a force column.*"
            "extra columns are not allowed")


def test_byte_order_mark(tmp_path):
    d, f = read_joint_table(write(tmp_path, table("deflection_um,force_kN"), encoding="utf-8-sig"))
    np.testing.assert_array_equal(d, expected()[0])
    np.testing.assert_array_equal(f, expected()[1] * 1e3)


def test_stray_byte_order_mark_is_shown_escaped(tmp_path):
    message = refused(write(tmp_path, "# exported\n\ufeff" + table()), "line 2: header column 1")
    assert r"'\ufeffdeflection_um'" in message


def test_semicolon_and_decimal_commas(tmp_path):
    rows = [(f"{d:g}".replace(".", ","), f"{f / 1e3:g}".replace(".", ",")) for d, f in zip(D_UM, F_N)]
    path = write(tmp_path, table("Deflection [um];Force [kN]", rows, sep=";"))
    np.testing.assert_allclose(read_joint_table(path), expected(), rtol=1e-15)


def test_tab_separator_and_short_names(tmp_path):
    path = write(tmp_path, table("d_um\tF_N", sep="\t", rows=[(f"{d:g}", f"{f:g}") for d, f in zip(D_UM, F_N)]))
    np.testing.assert_array_equal(read_joint_table(path)[1], expected()[1])


@pytest.mark.parametrize("header,scale_d,scale_f", [
    ("Deflection [um],Force [kN]", 1e-6, 1e3),
    ("deflection (µm),force (kN)", 1e-6, 1e3),   # micro sign U+00B5
    ("Deflection [μm],Force [N]", 1e-6, 1.0),    # Greek mu U+03BC
    ("  DEFLECTION_MM , force_n  ", 1e-3, 1.0),
    ("Deflection / nm,Force / kN", 1e-9, 1e3),
    ("deflection (micron),force_N", 1e-6, 1.0),
    ("deflection_m,force_N", 1.0, 1.0),
])
def test_header_forms(tmp_path, header, scale_d, scale_f):
    values = [(0.5e-3 / scale_d * x, 100.0 / scale_f * x) for x in (-1.0, -0.5, 0.0, 0.5, 1.0)]
    path = write(tmp_path, table(header, [(repr(d), repr(f)) for d, f in values]))
    d, f = read_joint_table(path)
    np.testing.assert_allclose(d, 0.5e-3 * np.array([-1, -0.5, 0, 0.5, 1]), rtol=1e-12)
    np.testing.assert_allclose(f, 100.0 * np.array([-1, -0.5, 0, 0.5, 1]), rtol=1e-12)


def test_comment_lines_and_blank_rows(tmp_path):
    text = ("# catalogue curve, rail size 25; preload class Z1\n"
            + table().replace("\n0,0\n", "\n# the equilibrium\n\n0,0 # F(0)\n")
            + ",\n")  # an empty row as spreadsheets export it
    d, f = read_joint_table(write(tmp_path, text))
    np.testing.assert_array_equal(d, expected()[0])
    np.testing.assert_array_equal(f, expected()[1])


def test_row_numbers_count_comment_and_blank_lines(tmp_path):
    rows = [("-2", "-110"), ("-1", "-60"), ("0", "0"), ("1", "sixty"), ("2", "110")]
    text = "# comment\n\n" + table(rows=rows).replace("\n0,0\n", "\n# note\n0,0\n")
    # line 1 comment, 2 blank, 3 header, 4-5 rows, 6 comment, 7 row, 8 the bad row
    refused(write(tmp_path, text), "line 8: column 'force_N': 'sixty' is not a number")


def test_trailing_separator_column_ignored(tmp_path):
    text = table().replace("\n", ",\n")
    np.testing.assert_array_equal(read_joint_table(write(tmp_path, text))[1], expected()[1])


def test_header_only(tmp_path):
    refused(write(tmp_path, "deflection_um,force_N\n"), "line 1: no data rows after the header")


def test_fewer_than_three_rows(tmp_path):
    refused(write(tmp_path, table(rows=[("-1", "-60"), ("1", "60")])), "lines 2-3: 2 data rows; need at least 3")


def test_empty_file(tmp_path):
    refused(write(tmp_path, "# nothing here\n\n"), "empty file")


def test_falling_force_refused(tmp_path):
    rows = [(f"{d:g}", f"{-f:g}") for d, f in zip(D_UM, F_N)]
    refused(write(tmp_path, table(rows=rows)), "falling table.*statically unstable")


def test_snap_through_away_from_equilibrium_allowed(tmp_path):
    rows = [("-3", "-150"), ("-1", "-60"), ("0", "0"), ("1", "60"), ("2", "50"), ("3", "120")]
    d, f = read_joint_table(write(tmp_path, table(rows=rows)))
    assert np.any(np.diff(f) < 0)


def test_huge_forces_refused_without_overflow(tmp_path):
    rows = [(f"{d:g}", f"{f * 1e200:g}") for d, f in zip(D_UM, F_N)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow RuntimeWarning on the way
        message = refused(write(tmp_path, table("deflection_um,force_kN", rows)),
                          "line 2: column 'force_kN': '-1.1e\\+202' is an implausible magnitude")
    assert "|force| <= 1e+07 N" in message


def test_huge_deflection_refused(tmp_path):
    # micrometre values under a metre header
    refused(write(tmp_path, table("deflection_m,force_N")), "line 2: column 'deflection_m'.*implausible")


def test_tiny_deflection_refused(tmp_path):
    rows = [(f"{d * 1e-6:g}", f"{f:g}") for d, f in zip(D_UM, F_N)]  # metre values under a um header
    refused(write(tmp_path, table(rows=rows)), "largest \\|deflection\\| is 2e-12 m")


def test_millimetres_under_a_micrometre_header_refused(tmp_path):
    """+-0.02 mm typed under a um header spans 40 nm: far below a ball contact's micrometres
    (a table that small is a spring its linear ends extend, and the map comes out stable)."""
    rows = [(f"{d * 1e-2:g}", f"{f:g}") for d, f in zip(D_UM, F_N)]  # -0.02..0.02
    refused(write(tmp_path, table(rows=rows)), "largest \\|deflection\\| is 2e-08 m, below 1e-07 m: a preloaded")


def test_non_numeric_cell_names_row_and_column(tmp_path):
    rows = [("-2", "-110"), ("-1", "-60"), ("0", "zero"), ("1", "60"), ("2", "110")]
    refused(write(tmp_path, table(rows=rows)), "line 4: column 'force_N': 'zero' is not a number")


def test_unicode_minus_is_named(tmp_path):
    rows = [("\u22122", "-110"), ("-1", "-60"), ("0", "0"), ("1", "60"), ("2", "110")]
    refused(write(tmp_path, table(rows=rows)), "line 2: .*U\\+2212 MINUS SIGN")


@pytest.mark.parametrize("cell", ["", "#N/A"])
def test_empty_cell(tmp_path, cell):
    rows = [("-2", "-110"), ("-1", cell), ("0", "0"), ("1", "60"), ("2", "110")]
    refused(write(tmp_path, table(rows=rows)), "line 3: column 'force_N': empty or missing cell")


def test_missing_and_extra_cells(tmp_path):
    rows = [("-2", "-110"), ("-1",), ("0", "0"), ("1", "60"), ("2", "110")]
    refused(write(tmp_path, table(rows=rows), "short.csv"), "line 3: column 'force_N': empty or missing")
    rows = [("-2", "-110"), ("-1", "-60"), ("0", "0", "7"), ("1", "60"), ("2", "110")]
    refused(write(tmp_path, table(rows=rows), "long.csv"), "line 4: 3 cells, the header has 2")


@pytest.mark.parametrize("cell", ["inf", "-Infinity", "nan", "1e999"])
def test_non_finite_value(tmp_path, cell):
    rows = [("-2", "-110"), ("-1", "-60"), ("0", "0"), ("1", cell), ("2", "110")]
    refused(write(tmp_path, table(rows=rows)), f"line 5: column 'force_N': {re.escape(repr(cell))} is not a finite")


def test_deflection_not_strictly_increasing_names_the_row(tmp_path):
    rows = [("-2", "-110"), ("-1", "-60"), ("0", "0"), ("0", "1"), ("2", "110")]
    refused(write(tmp_path, table(rows=rows)), "line 5: deflection must be strictly increasing.*line 4")


def test_force_at_zero_deflection_must_be_zero(tmp_path):
    rows = [("-2", "-110"), ("-1", "-60"), ("0", "5"), ("1", "60"), ("2", "110")]
    refused(write(tmp_path, table(rows=rows)), "line 4: force at zero deflection is 5 N.*F\\(0\\) must be 0")
    rows = [("-2", "-110"), ("1", "70"), ("2", "110")]  # interpolated between the rows around 0
    refused(write(tmp_path, table(rows=rows), "between.csv"), "lines 2-3: force at zero deflection is .* N \\(interpolated\\)")


def test_one_sided_without_mirror_hints_at_mirror(tmp_path):
    rows = [(f"{d:g}", f"{f:g}") for d, f in zip(D_UM, F_N) if d >= 0]
    message = refused(write(tmp_path, table(rows=rows)), "every deflection is >= 0")
    assert "mirror=True" in message and "joint.mirror=true" in message


def test_mirror_of_one_sided_curve(tmp_path):
    rows = [("0", "0"), ("1", "60"), ("2.5", "130"), ("4", "180")]
    d, f = read_joint_table(write(tmp_path, table(rows=rows)), mirror=True)
    assert len(d) == len(f) == 2 * len(rows) - 1
    assert np.all(np.diff(d) > 0)
    np.testing.assert_array_equal(d, -d[::-1])
    np.testing.assert_array_equal(f, -f[::-1])  # F(-d) = -F(d)
    np.testing.assert_allclose(d[3:], [0.0, 1e-6, 2.5e-6, 4e-6], rtol=1e-15)
    np.testing.assert_array_equal(f[3:], [0.0, 60.0, 130.0, 180.0])
    TabulatedJoint(d, f)


def test_mirror_of_two_sided_table_refused(tmp_path):
    refused(write(tmp_path, table()), "mirror=True .*already|spans both sides", mirror=True)


def test_mirror_needs_the_origin(tmp_path):
    rows = [("1", "60"), ("2", "110"), ("3", "150")]
    refused(write(tmp_path, table(rows=rows)), "line 2: mirror=True needs the curve to start at deflection 0",
            mirror=True)
    rows = [("0", "3"), ("2", "110"), ("3", "150")]
    refused(write(tmp_path, table(rows=rows), "offset.csv"), "line 2: force at zero deflection is 3 N",
            mirror=True)


@pytest.mark.parametrize("header,quantity,unit", [
    ("deflection_in,force_N", "deflection", "unknown unit 'in'"),
    ("deflection_um,Force [lbf]", "force", "unknown unit 'lbf'"),
    ("deflection,force_N", "deflection", "no unit"),
])
def test_unknown_or_missing_unit_lists_the_allowed_ones(tmp_path, header, quantity, unit):
    message = refused(write(tmp_path, table(header)), f"line 1: header column .*: {unit}")
    allowed = "m, mm, um (also µm, μm, micron), nm" if quantity == "deflection" else "N, kN"
    assert f"allowed {quantity} units: {allowed}" in message


def test_missing_header_hinted(tmp_path):
    text = table().split("\n", 1)[1]
    refused(write(tmp_path, text), "line 1: header column 1 '-2' .*is the header missing")


def test_not_utf8(tmp_path):
    path = tmp_path / "latin.csv"
    path.write_bytes("# export\ndeflection (\u00b5m),force_N\n-1,-60\n0,0\n1,60\n".encode("cp1252"))
    refused(path, "line 2: the file is not UTF-8")


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        read_joint_table(tmp_path / "nope.csv")



def test_missing_relative_path_names_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(FileNotFoundError, match="not found: nope.csv .*relative to the working directory, "
                       + re.escape(str(tmp_path))):
        read_joint_table("nope.csv")


SECRET = "987654.321"  # a distinctive value in rows that are not at fault


@pytest.mark.parametrize("bad_row,message", [
    (("0", "not-a-number"), "'not-a-number' is not a number"),
    (("0", ""), "empty or missing cell"),
    (("-5", "0"), "deflection must be strictly increasing"),
    (("0", "1e300"), "implausible magnitude"),
])
def test_messages_do_not_echo_other_rows(tmp_path, bad_row, message):
    rows = [("-4", "-" + SECRET), ("-3", "-1000"), bad_row, ("3", "1000"), ("4", SECRET)]
    text = "# " + SECRET + " in a comment\n" + table(rows=rows)
    found = refused(write(tmp_path, text), "line 5: .*" + message)
    assert SECRET not in found
    assert "1000" not in found


def test_long_field_is_truncated(tmp_path):
    rows = [("-2", "-110"), ("-1", "x" * 500), ("0", "0"), ("1", "60"), ("2", "110")]
    message = refused(write(tmp_path, table(rows=rows)), "line 3: column 'force_N'")
    assert "x" * 41 not in message and "(500 characters)" in message


def hertz_rows(thousands):
    """The Hertz law over +-40 um (forces up to 2433 N), forces as integers with a thousands separator."""
    from pipeline.physics.joints import HertzJoint

    d = np.arange(-40, 41, 4.0)
    f = HertzJoint(k=7.55e9, preload=140.0).force(d * 1e-6)
    return d, f, [(f"{x:g}", f"{round(y):,d}".replace(",", thousands)) for x, y in zip(d, f)]


@pytest.mark.parametrize("sep,thousands", [(";", "."), ("\t", ",")])
def test_integers_with_thousands_separators_refused(tmp_path, sep, thousands):
    """German Excel writes 1014 with a 1000 separator as '1.014' (English as '1,014'): read as
    1.014 N beside 944 N, the force fell 1000x beyond 20 um, passed as a snap-through, and the
    run computed a law that is not in the file."""
    d, f, rows = hertz_rows(thousands)
    assert any(thousands in row[1] for row in rows) and not any(
        mark in row[0] for row in rows for mark in ",.")
    path = write(tmp_path, table("deflection_um" + sep + "force_N", rows, sep=sep))
    first = next(i for i, row in enumerate(rows) if thousands in row[1])
    message = refused(path, f"line {first + 2}: column 'force_N': {re.escape(repr(rows[first][1]))} reads as "
                      ".*rises only if it is .* with a thousands separator")
    assert "Use 1000 Separator" in message


def test_numbers_that_rise_keep_their_decimals(tmp_path):
    """'1.125' beside '150' is 1.125 when the column rises so (no thousands separator to suspect)."""
    rows = [("-3", "-150"), ("-1", "-1.125"), ("0", "0"), ("1", "1.125"), ("3", "150")]
    d, f = read_joint_table(write(tmp_path, table("deflection_um;force_N", rows, sep=";")))
    np.testing.assert_array_equal(f, [-150, -1.125, 0, 1.125, 150])


def test_decimal_commas_beside_points_refused(tmp_path):
    """A ';' file with decimal commas and a '1.014': the '.' groups thousands (or the marks are mixed)."""
    rows = [("-2", "-1.014"), ("-1", "-60,5"), ("0", "0"), ("1", "60,5"), ("2", "1.014")]
    message = refused(write(tmp_path, table("deflection_um;force_N", rows, sep=";")),
                      "line 3: column 'force_N': '-60,5' has a ',', but line 2 \\(column 'force_N'\\) a '.'")
    assert "-1.014" not in message  # the other row's value is not shown
    rows = [("-2", "-110"), ("-1", "-60"), ("0", "0"), ("1", "60"), ("2", "1.014,5")]
    refused(write(tmp_path, table("deflection_um;force_N", rows, sep=";"), "both.csv"),
            "line 6: column 'force_N': '1.014,5' has both ',' and '.'")


def hertz_table(tmp_path, half_span_um, step_um=1.0, name="hertz.csv"):
    """The paper's Hertz law tabulated over +-half_span_um, as a CSV."""
    from pipeline.physics.joints import HertzJoint

    d = np.arange(-half_span_um, half_span_um + step_um / 2, step_um)
    f = HertzJoint(k=7.55e9, preload=140.0).force(d * 1e-6)
    return write(tmp_path, table(rows=[(f"{x:g}", repr(float(y))) for x, y in zip(d, f)]), name)


def test_static_equilibrium_beyond_the_table_refused(tmp_path, slide):
    """The default loads (0..350 N) deflect guideway 2 by 9.3 um; a Hertz table over +-5 um
    was continued linearly beyond 5 um and moved the SLOP boundary by up to 1.3 mm, silently."""
    from pipeline.physics import SolverError
    from pipeline.physics.static import solve_static

    law = TabulatedJoint.from_csv(hertz_table(tmp_path, 5.0))
    np.testing.assert_allclose(law.defined_span(), (-5e-6, 5e-6), rtol=1e-12)
    with pytest.raises(SolverError, match=r"deflects joint 2 \(guideway 2 at \+l2\) by 5.\d+ um, beyond the "
                       r"tabulated joint law \(hertz.csv, 11 points\), which is given from -5 to 5 um.*"
                       r"extend the table up to 9.3\d um"):
        solve_static(slide, law, np.arange(0.0, 351.0, 10.0))
    solve_static(slide, law, np.arange(0.0, 151.0, 10.0))  # within the table: fine
    solve_static(slide, TabulatedJoint.from_csv(hertz_table(tmp_path, 40.0, name="wide.csv")),
                 np.arange(0.0, 351.0, 10.0))


def test_run_beyond_the_table_refused_naming_the_table(tmp_path, cfg_factory):
    """Through the runner, before any work: the run's feed (slop, and the time-domain sweep run
    alone, which has no linearization to refuse first), or the figures' feeds (the default run
    draws 0.02-0.16 mm/rev: it was refused at the figures, after the linearization, lobes and map
    were computed, and told to extend the table to the first feed's top only) set the largest
    load; the refusal names the key and the table, never a map."""
    from pipeline.config import ConfigError
    from pipeline.run import prepare, run

    csv = hertz_table(tmp_path, 5.0, name="short.csv")
    for stage in ("slop", "timedomain"):
        cfg = cfg_factory("joint=tabulated", f"joint.table={csv}", f"stage={stage}",
                          "timedomain.spindle_speed.step=300", "timedomain.chip_width.step=0.5")
        with pytest.raises(ConfigError, match=r"joint.table=.*short.csv: the largest load of this run, 350 N \(set by feed=0.04 "
                           r"mm/rev at the chip width 5 mm\), is refused: .*short.csv, 11 points\), which is "
                           r"given from -5 to 5 um"):
            run(cfg, echo=lambda *_: None)
    wide = hertz_table(tmp_path, 20.0, name="twenty.csv")  # holds feed 0.04 (9.3 um), not 0.16
    prepare(cfg_factory("joint=tabulated", f"joint.table={wide}", "stage=slop"), echo=lambda *_: None)
    with pytest.raises(ConfigError, match=r"largest load of this run, 1400 N \(set by figures.feeds \(its 0.16 "
                       r"mm/rev\) at the chip width 5 mm\).*extend the table up to 3\d.\d+ um"):
        run(cfg_factory("joint=tabulated", f"joint.table={wide}", "stage=all"), echo=lambda *_: None)
    assert not list((tmp_path / "data").rglob("*.zarr"))  # nothing computed, not even the linearization


def test_a_study_point_beyond_the_table_is_refused_before_any_work(tmp_path, cfg_factory):
    """The base configuration (Ks 1500 MPa: 150 N, 4.4 um) lies within a +-8 um table, the study's
    Ks 3500 MPa (350 N, 9.3 um) does not: refused before any point, naming it (the study had
    stopped at that point after the others, and a rerun stopped there again)."""
    from omegaconf import OmegaConf

    from pipeline.config import ConfigError
    from pipeline.run import run

    csv = hertz_table(tmp_path, 8.0, name="eight.csv")
    cfg = cfg_factory("joint=tabulated", f"joint.table={csv}", "cutting.ks=1500", "stage=study", "study=preload")
    OmegaConf.set_struct(cfg, False)
    cfg.study.name, cfg.study.parameters = "ks", {"cutting": {"ks": {"values": [1500.0, 3500.0]}}}
    OmegaConf.set_struct(cfg, True)
    with pytest.raises(ConfigError, match=r"study point cutting.ks=3500: joint.table=.*eight.csv: the largest load "
                       r"of this run, 350 N .*given from -8 to 8 um"):
        run(cfg, echo=lambda *_: None)
    assert not list((tmp_path / "data").rglob("*.zarr"))


def test_hertz_table_gives_the_hertz_map(tmp_path, cfg_factory):
    """A table sampled from the Hertz law at 0.5 um over +-40 um gives the Hertz SLOP map but at
    a few boundary cells (the Hertz stiffness has a square-root cusp where a ball row unloads,
    d = x0 = 7 um, which a cubic through the samples rounds off)."""
    from tests.conftest import open_store, run_stages

    hertz = cfg_factory("stage=slop")
    tab = cfg_factory("stage=slop", "joint=tabulated", f"joint.table={hertz_table(tmp_path, 40.0, 0.5)}")
    run_stages(hertz, "linearize", "lobes", "slop")
    run_stages(tab, "linearize", "lobes", "slop")
    a, b = open_store(hertz, "slop"), open_store(tab, "slop")
    assert int((a.stable != b.stable).sum()) <= 0.005 * a.stable.size
    np.testing.assert_allclose(b.b_crit, a.b_crit, atol=0.11e-3 if float(a.b_crit.max()) < 1 else 0.11)
    la, lb = open_store(hertz, "linearization"), open_store(tab, "linearization")
    np.testing.assert_allclose(lb.natural_frequency, la.natural_frequency, rtol=0.02)  # 1.7 % at the cusp


def test_a_table_in_the_wrong_force_unit_is_refused_with_a_hint_at_its_units(tmp_path):
    """Hertz forces in kN under an N header: every mode 31.6x lower, refused by
    the lobe band, whose message named lobes.f_min only; it now points at the
    table's units (N under a kN header is refused by its magnitude already)."""
    from pipeline.physics.joints import HertzJoint

    d = np.linspace(-40e-6, 40e-6, 81)
    f = HertzJoint(k=7.55e9, preload=140.0).force(d)
    table = tmp_path / "wrong_unit.csv"
    table.write_text("deflection_um,force_N\n" + "".join(f"{a * 1e6:.6g},{b * 1e-3:.9g}\n" for a, b in zip(d, f)))
    from pipeline.config import ConfigError
    from pipeline.run import run

    from .conftest import make_cfg

    cfg = make_cfg(f"store.root={tmp_path / 'data'}", "stage=slop", "joint=tabulated", f"joint.table={table}")
    with pytest.raises(ConfigError, match=r"lobes\.f_m.*" + re.escape(f"the joint table {table}: check its units first")):
        run(cfg, echo=lambda *_: None)
    assert not (tmp_path / "data").exists()
