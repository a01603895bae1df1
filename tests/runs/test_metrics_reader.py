"""The one reader of metrics.csv as results (physmbrl.runs.metrics.read_metrics_table), and what
`physmbrl curves` and `physmbrl report --no-compute` make of damaged files.

A run killed while it appends a row leaves the row cut short; a diverged run logs NaN; a file
can be garbage.  None of it may be read as a value: the reader keeps the intact rows, counts
the others, and the commands say so (one warning line per run) or, with nothing usable, end
with one line and exit code 2.  The property tests write runs with RunDir.log (the writer's
own format), damage them, and check the reader against what was written.
"""

import csv
import io
import math
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from physmbrl.experiments import table1 as report
from physmbrl.cli import main
from physmbrl.runs.directory import RunDir
from physmbrl.runs.metrics import MetricsError, read_metrics_table

FIELDS = ["episode", "env_steps", "eval_return", "episode_return", "wall_time"]


def _write_run(root: Path, returns, system="pendulum", method="mbrl-lnn", seed=0) -> Path:
    """A run at the sweep layout's place, logged by RunDir (the writer every command uses)."""
    d = root / system / method / f"seed{seed}"
    rd = RunDir(d, tensorboard=False)
    rd.write_config({"method": method, "system": system, "seed": seed})
    for k, r in enumerate(returns, 1):
        rd.log({"episode": k, "env_steps": 1000 * k, "eval_return": r, "episode_return": r, "wall_time": 10.0 * k})
    rd.close()
    return d


def _cli(capsys, *argv):
    capsys.readouterr()
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# -- the reader ------------------------------------------------------------------------------

def test_a_row_cut_short_is_left_out_and_counted(tmp_path):
    d = _write_run(tmp_path, [1.0, 2.0, 3.5988])
    f = d / "metrics.csv"
    text = f.read_text()
    f.write_text(text[: text.rindex("3.5988") + 1])  # the last row cut to "3,3000,3": 3 of its 5 fields
    t = read_metrics_table(d)
    assert [r["eval_return"] for r in t.rows] == [1.0, 2.0]
    assert (t.bad, t.total) == (1, 3)
    assert t.warning == (f"{f}: 1 of 3 evaluations unreadable (truncated or non-finite rows), left out")


def test_a_last_row_cut_inside_its_last_field_is_left_out(tmp_path):
    """All fields there, but the last one short (wall time 30.0 cut to 3): the writer's line end
    is missing, so the row is not taken for a value."""
    d = _write_run(tmp_path, [1.0, 2.0, 3.0])
    f = d / "metrics.csv"
    f.write_text(f.read_text().rstrip("\r\n")[:-3])
    t = read_metrics_table(d)
    assert len(t.rows) == 2 and t.bad == 1 and all(r["wall_time"] in (10.0, 20.0) for r in t.rows)


def test_non_finite_rows_are_counted_not_dropped_silently(tmp_path):
    d = _write_run(tmp_path, [1.0, math.nan, 2.0, math.inf, 3.0, -math.inf])
    t = read_metrics_table(d)
    assert [r["eval_return"] for r in t.rows] == [1.0, 2.0, 3.0]
    assert t.warning.endswith("metrics.csv: 3 of 6 evaluations unreadable (truncated or non-finite rows), left out")


def test_nan_outside_the_required_columns_is_a_value_not_damage(tmp_path):
    """A SAC run logs NaN losses before its first update: those rows are evaluations."""
    rd = RunDir(tmp_path, tensorboard=False)
    rd.log({"episode": 1, "env_steps": 1000, "eval_return": 5.0, "actor_loss": math.nan})
    rd.log({"episode": 2, "env_steps": 2000, "eval_return": 6.0, "actor_loss": 0.5})
    t = read_metrics_table(tmp_path)
    assert t.bad == 0 and t.warning is None and len(t.rows) == 2 and math.isnan(t.rows[0]["actor_loss"])


@pytest.mark.parametrize("content, needle", [
    ("episode,env_steps,eval_retrun\n1,1000,5.0\n", "its header has no eval_return column"),
    ("a,b\n1,2\n", "its header has no env_steps or eval_return column"),
    (b"\xff\xfe\x00garbage\x81", "not UTF-8 text"),
])
def test_a_file_without_the_required_columns_is_an_error_naming_it(tmp_path, content, needle):
    f = tmp_path / "metrics.csv"
    (f.write_bytes if isinstance(content, bytes) else f.write_text)(content)
    with pytest.raises(MetricsError) as err:
        read_metrics_table(tmp_path)
    assert str(err.value) == f"{f}: not a metrics file ({needle})"


def test_missing_or_empty_file_has_no_rows(tmp_path):
    assert read_metrics_table(tmp_path).rows == []
    (tmp_path / "metrics.csv").write_text("")
    t = read_metrics_table(tmp_path)
    assert (t.rows, t.bad, t.warning) == ([], 0, None)


# -- the commands ----------------------------------------------------------------------------

def test_curves_and_report_leave_a_truncated_last_row_out_and_say_so(tmp_path, capsys):
    """The issue's case: the last row cut to '6,6000,3' read as an evaluation of 3.0."""
    d = _write_run(tmp_path, [1.0, 2.0, 3.0, 4.0, 5.0, 3.5988])
    f = d / "metrics.csv"
    text = f.read_text()
    f.write_text(text[: text.rindex("3.5988") + 1])
    code, out, err = _cli(capsys, "curves", tmp_path, "--out", tmp_path / "c.png", "--window", "1")
    assert code == 0
    assert err == f"physmbrl curves: warning: {f}: 1 of 6 evaluations unreadable (truncated or non-finite rows), left out\n"
    row = out.splitlines()[1].split()
    assert row[:5] == ["pendulum", "mbrl-lnn", "1", "1", "5000"] and row[5] == "5.0"  # last mean: episode 5's
    code, out, err = _cli(capsys, "report", tmp_path, "--no-compute", "--out", tmp_path / "r")
    assert code == 0 and f"warning: {f}: 1 of 6 evaluations unreadable" in err
    table = list(csv.DictReader(open(tmp_path / "r" / "table1.csv")))
    assert float(table[0]["steps"]) == 5000 and float(table[0]["average_return"]) == pytest.approx(3.0)


def test_report_names_non_finite_rows_and_unusable_runs(tmp_path, capsys):
    nan_run = _write_run(tmp_path, [2.0, math.nan, 2.0, math.nan, 2.0, math.nan], seed=0)
    renamed = _write_run(tmp_path, [9.0, 9.0], seed=1)
    f = renamed / "metrics.csv"
    f.write_text(f.read_text().replace("eval_return", "eval_ret"))
    garbage = tmp_path / "pendulum" / "mbrl-lnn" / "seed2"
    garbage.mkdir()
    (garbage / "metrics.csv").write_bytes(bytes(range(256)) * 3)
    code, out, err = _cli(capsys, "report", tmp_path, "--no-compute", "--out", tmp_path / "r")
    assert code == 0
    lines = [ln for ln in err.splitlines() if ln.startswith("warning:")]  # not the progress bar's
    assert lines == [
        f"warning: {nan_run / 'metrics.csv'}: 3 of 6 evaluations unreadable (truncated or non-finite rows), left out",
        f"warning: {f}: not a metrics file (its header has no eval_return column); the run is left out",
        f"warning: {garbage / 'metrics.csv'}: not a metrics file (not UTF-8 text); the run is left out"]
    table = list(csv.DictReader(open(tmp_path / "r" / "table1.csv")))
    assert [(r["seeds"], float(r["average_return"])) for r in table] == [("1", 2.0)]  # seed 0 alone


def test_report_and_curves_with_no_usable_run_end_with_one_line(tmp_path, capsys):
    d = tmp_path / "pendulum" / "mbrl-lnn" / "seed0"
    d.mkdir(parents=True)
    (d / "metrics.csv").write_text("x,y,z\n1,2,3\n")
    code, out, err = _cli(capsys, "report", tmp_path, "--no-compute")
    assert code == 2 and err.count("\n") == 1
    assert err == (f"physmbrl report: error: no run directories (with metrics.csv rows) under {tmp_path}: "
                   f"{d / 'metrics.csv'}: not a metrics file (its header has no env_steps or eval_return column); "
                   "the run is left out\n")
    assert not (tmp_path / "table1.md").exists()
    code, out, err = _cli(capsys, "curves", tmp_path, "--out", tmp_path / "c.png")
    assert code == 2 and err.count("\n") == 1 and "its header has no env_steps or eval_return column" in err
    assert not (tmp_path / "c.png").exists()


def test_report_unfinished_warns_on_damaged_runs(tmp_path, capsys):
    d = _write_run(tmp_path, [1.0, math.nan, 3.0])
    code, out, err = _cli(capsys, "report", tmp_path, "--unfinished", "--out", tmp_path / "r")
    assert code == 0 and "1 of 3 evaluations unreadable" in err
    assert "| pendulum/mbrl-lnn/seed0 | 2 | 3000 | 3.0 | 2.0 |" in out


# -- property-based: damaged files never give a traceback or a wrong number --------------------

finite = st.floats(-1e3, 1e3, allow_nan=False).map(lambda x: round(x, 3))
JUNK = st.text(alphabet="abcxyz#!? ", min_size=1, max_size=6)


@st.composite
def damaged_runs(draw):
    """(text of a damaged metrics.csv, the rows written, the index of the rows left intact)."""
    returns = draw(st.lists(finite, min_size=1, max_size=12))
    rows = [{"episode": k, "env_steps": 1000 * k, "eval_return": r, "episode_return": r, "wall_time": 1.5 * k}
            for k, r in enumerate(returns, 1)]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=FIELDS)  # what RunDir.log writes
    w.writeheader()
    header = buf.getvalue()
    lines = []
    for r in rows:
        b = io.StringIO()
        csv.DictWriter(b, fieldnames=FIELDS).writerow(r)
        lines.append(b.getvalue())
    damaged = draw(st.sets(st.sampled_from(range(len(rows))), max_size=len(rows)))
    for i in damaged:
        fields = lines[i].rstrip("\r\n").split(",")
        how = draw(st.sampled_from(["nan", "inf", "-inf", "empty", "junk", "drop", "extra", "merge"]))
        j = draw(st.sampled_from([1, 2]))  # env_steps or eval_return
        if how in ("nan", "inf", "-inf"):
            fields[j] = how
        elif how == "empty":
            fields[j] = ""
        elif how == "junk":
            k = draw(st.sampled_from(range(len(fields))))
            fields[k] = fields[k] + draw(JUNK)
        elif how == "drop":
            del fields[draw(st.sampled_from(range(len(fields))))]
        elif how == "extra":
            fields.insert(draw(st.sampled_from(range(len(fields) + 1))), draw(finite).__repr__())
        else:  # two fields run together (a lost comma)
            k = draw(st.sampled_from(range(len(fields) - 1)))
            fields[k:k + 2] = [fields[k] + fields[k + 1]]
        lines[i] = ",".join(fields) + "\r\n"
    text = header + "".join(lines)
    # cut short anywhere after the header (a kill while appending), or not at all
    cut = draw(st.one_of(st.none(), st.integers(len(header), len(text))))
    intact = []
    pos = len(header)
    for i, line in enumerate(lines):
        end_of_content = pos + len(line.rstrip("\r\n"))
        if i not in damaged and (cut is None or cut > end_of_content):  # the line end began
            intact.append(i)
        pos += len(line)
    return (text if cut is None else text[:cut]), rows, intact


def _data_lines(text: str) -> int:
    """Non-blank lines after the header (no field of these files spans lines)."""
    return len([ln for ln in text.replace("\r\n", "\n").split("\n")[1:] if ln])


@settings(max_examples=60, deadline=None)
@given(damaged_runs())
def test_the_reader_returns_exactly_the_intact_rows(case):
    text, rows, intact = case
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "metrics.csv").write_text(text, newline="")
        t = read_metrics_table(d)
    assert t.rows == [rows[i] for i in intact]
    assert t.total == _data_lines(text) and t.bad == _data_lines(text) - len(intact)
    assert (t.warning is None) == (t.bad == 0)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(damaged_runs())
def test_curves_and_report_print_only_values_of_intact_rows(capsys, case):
    text, rows, intact = case
    kept = [rows[i]["eval_return"] for i in intact]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "sweep"
        d = _write_run(root, [0.0])
        (d / "metrics.csv").write_text(text, newline="")
        for argv in (["curves", root, "--out", Path(tmp) / "c.png", "--window", "1"],
                     ["report", root, "--no-compute", "--out", Path(tmp) / "r"]):
            code, out, err = _cli(capsys, *argv)
            if not kept:
                assert code == 2 and err.count("\n") == 1 and "error: no run" in err, err
                continue
            assert code == 0, err
            assert ("unreadable" in err) == (_data_lines(text) > len(intact)), err
            if argv[0] == "curves":
                last_mean = float(out.splitlines()[1].split()[5])  # the last intact row's, to .1f
                assert last_mean == pytest.approx(kept[-1], abs=0.051)
            else:
                table = list(csv.DictReader(open(Path(tmp) / "r" / "table1.csv")))
                assert float(table[0]["average_return"]) == pytest.approx(
                    float(report.smoothed(kept).max()), rel=1e-5, abs=1e-3)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.one_of(st.binary(max_size=300), st.text(max_size=300),
                 st.lists(st.sampled_from(["episode", "env_steps", "eval_return", "1", "2.5", "nan", "inf", "x",
                                           ",", "\n", "\r\n", '"', " ", "-"]), max_size=60).map("".join)))
def test_random_contents_never_give_a_traceback_or_a_non_finite_value(capsys, content):
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "sweep"
        d = _write_run(root, [0.0])
        f = d / "metrics.csv"
        (f.write_bytes if isinstance(content, bytes) else lambda c: f.write_text(c, newline=""))(content)
        try:
            t = read_metrics_table(d)
        except MetricsError as err:
            assert str(err).startswith(f"{f}: not a metrics file (") and "\n" not in str(err)
            t = None
        if t is not None:
            assert all(math.isfinite(r["eval_return"]) and math.isfinite(r["env_steps"]) for r in t.rows)
        for argv in (["curves", root, "--out", Path(tmp) / "c.png"],
                     ["report", root, "--no-compute", "--out", Path(tmp) / "r"]):
            code, out, err = _cli(capsys, *argv)
            assert "Traceback" not in err
            if t is None or not t.rows:
                assert code == 2 and err.count("\n") == 1, err
            else:
                assert code == 0, err
                assert all(ln.startswith(("physmbrl curves: warning: ", "warning: ", "report:", "\r"))
                           for ln in err.splitlines() if ln.strip()), err
                if argv[0] == "report":
                    table = list(csv.DictReader(open(Path(tmp) / "r" / "table1.csv")))
                    got = float(table[0]["average_return"])
                    assert got == pytest.approx(float(report.smoothed([r["eval_return"] for r in t.rows]).max()),
                                                rel=1e-5, abs=1e-3)


def test_a_padded_number_is_damage_not_a_number(tmp_path):
    """float() accepts "1 " and " 0.5"; the writer never pads a field, so a padded one marks a
    damaged row (found by the property above: a junk space appended to a field)."""
    f = tmp_path / "metrics.csv"
    f.write_text("episode,env_steps,eval_return,episode_return,wall_time\r\n"
                 "1 ,1000,0.0,0.0,1.5\r\n2,2000, 3.5,0.0,2.5\r\n3,3000,4.0,0.0,3.5\r\n")
    table = read_metrics_table(f)
    assert [r["episode"] for r in table.rows] == [3]
