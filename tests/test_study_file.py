"""ilqg_rs.study's results file read back line by line (a bad line is reported, its run run
again, never counted as done), parameter values it cannot hold refused up front, and the
default pool from a script read from standard input."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import types
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ilqg_rs
from ilqg_rs import study
from ilqg_rs._json import plain
from test_study import FIXED, CountingExecutor, assert_same_rows

GRID = {"cov_ini": [1.0, 100.0]}


def run(path: Path, grid=GRID, **kw):
    """The study on ``path`` through a counting thread pool: (frame, runs submitted)."""
    with CountingExecutor(2) as pool:
        frame = study.run(grid, seeds=1, situations=("S",), executor=pool, path=path, fixed=FIXED, progress=False, **kw)
    return frame, pool.calls


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished study of two runs: its file's lines and its frame. The lines are in the
    order of the grid, not of whichever run finished first: the first one converges."""
    path = tmp_path_factory.mktemp("study") / "study.jsonl"
    frame, calls = run(path)
    assert calls == 2
    lines = sorted(path.read_text().splitlines(), key=lambda line: json.loads(line)["cov_ini"])
    assert json.loads(lines[0])["converged"]
    return lines, frame


def edit(line: str, **changes) -> str:
    return json.dumps({**json.loads(line), **changes})


def drop(line: str, *names: str) -> str:
    return json.dumps({k: v for k, v in json.loads(line).items() if k not in names})


BAD_LINES = [
    (lambda line: json.dumps({"key": json.loads(line)["key"]}), "missing ['situation', 'seed', 'converged'"),
    (lambda line: edit(line, converged="no"), "'converged' is 'no'"),
    (lambda line: json.dumps([json.loads(line)]), "expected a JSON object, got a list"),
    (lambda line: "17", "expected a JSON object, got int"),
    (lambda line: b"\xff\xfe" + line.encode(), "not UTF-8 text (byte 0)"),
    (lambda line: line[:-1] + "x", "not JSON"),
    (lambda line: "[" * 100_000, "nested too deeply"),
    (lambda line: edit(line, final_distance=math.nan), "holds NaN"),
    (lambda line: edit(line, wall_time=math.inf), "holds Infinity"),
    (lambda line: edit(line, iterations="5"), "'iterations' is '5'"),
    (lambda line: edit(line, rollouts=-1), "'rollouts' is -1"),
    (lambda line: edit(line, rollouts=True), "'rollouts' is True"),
    (lambda line: edit(line, final_distance=-1.0), "'final_distance' is -1.0"),
    (lambda line: edit(line, curve=[1.0]), "'curve' has 1 distances for"),
    (lambda line: edit(line, curve=None), "a finished run without ['curve']"),
    (lambda line: edit(line, curve="1, 2"), "'curve' is '1, 2'"),
    (lambda line: edit(line, error="ValueError: boom"), "an error row that says converged"),
    (lambda line: edit(line, error=5), "'error' is 5"),
    (lambda line: edit(line, iterations=None), "'iterations' disagrees with 'converged'"),
    (lambda line: edit(line, cov_ini=2.0), "its parameters do not give its key"),
    (lambda line: edit(line, key=7), "'key' is not a string"),
    (lambda line: drop(line, "wall_time"), "missing ['wall_time']"),
    (lambda line: edit(line, extra_parameter=1), "its parameters do not give its key"),
]


@pytest.mark.parametrize("make, fragment", BAD_LINES, ids=[fragment for _, fragment in BAD_LINES])
def test_a_bad_line_is_reported_and_its_run_run_again(tmp_path, finished, make, fragment):
    lines, frame = finished
    bad = make(lines[0])
    path = tmp_path / "study.jsonl"
    path.write_bytes((bad if isinstance(bad, bytes) else bad.encode()) + b"\n" + lines[1].encode() + b"\n")
    pattern = rf"study file '{re.escape(str(path))}' line 1: {re.escape(fragment)}.*its run counts as not done"
    with pytest.warns(study.ResultsFileWarning, match=pattern):
        assert [row["key"] for row in study.load(path)] == [json.loads(lines[1])["key"]]
    with pytest.warns(study.ResultsFileWarning, match=pattern):
        again, calls = run(path)
    assert calls == 1  # the bad line's run, never counted as done
    assert_same_rows(again, frame)
    assert again["converged"].tolist() == frame["converged"].tolist()


def test_rows_the_study_writes_are_valid(tmp_path, finished):
    lines, _ = finished
    assert [study.check_row(json.loads(line)) for line in lines] == [None, None]
    path = tmp_path / "study.jsonl"
    path.write_text("\n".join(lines) + "\n\n")  # a blank line is no row and no fault
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert [row["key"] for row in study.load(path)] == [json.loads(line)["key"] for line in lines]


def test_an_error_row_is_valid_and_not_retried_unless_asked(tmp_path):
    path = tmp_path / "study.jsonl"
    frame, calls = run(path, grid={"cov_ini": [-1.0]})
    assert calls == 1 and frame.loc[0, "error"].startswith("ValueError")
    (line,) = path.read_text().splitlines()
    assert study.check_row(json.loads(line)) is None
    assert run(path, grid={"cov_ini": [-1.0]})[1] == 0
    assert run(path, grid={"cov_ini": [-1.0]}, retry_errors=True)[1] == 1


def test_a_valid_last_line_without_its_newline_is_kept(tmp_path, finished):
    lines, frame = finished
    path = tmp_path / "study.jsonl"
    path.write_text(lines[0])  # no newline at the end
    again, calls = run(path)
    assert calls == 1
    assert_same_rows(again, frame)
    assert path.read_text().splitlines()[0] == lines[0] and len(path.read_text().splitlines()) == 2


# ---------------------------------------------------------------------------------------------
# Truncation at any byte (a power cut, a full disk)
# ---------------------------------------------------------------------------------------------

TRUNCATION_GRID = {"cov_ini": [1.0, 10.0], "epsilon": [1e3, 1e4]}


def fake_run(spec):
    """A finished run's row without the learning (the file handling is under test)."""
    final = 0.01 * spec["cov_ini"] + 1e-6 * spec["epsilon"]
    return {
        **plain(dict(spec)),
        "converged": True,
        "iterations": 2,
        "iterations_run": 2,
        "initial_distance": 100.0,
        "final_distance": final,
        "best_distance": final,
        "rollouts": 80,
        "wall_time": 0.5,
        "curve": [100.0, 1.0, final],
        "error": None,
    }


def fake_study(path: Path):
    with CountingExecutor(2) as pool:
        frame = study.run(TRUNCATION_GRID, seeds=1, situations=("S",), executor=pool, path=path, progress=False)
    return frame, pool.calls


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    patch = pytest.MonkeyPatch()
    patch.setattr(study, "run_one", fake_run)
    path = tmp_path_factory.mktemp("whole") / "study.jsonl"
    frame, calls = fake_study(path)
    patch.undo()
    assert calls == 4
    return path.read_bytes(), frame


@settings(max_examples=60, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_a_study_cut_at_any_byte_resumes_to_the_same_rows(whole, data, tmp_path_factory, monkeypatch):
    """Cut the file anywhere: the runs of the complete lines are not run again, a torn last
    line is reported once and cut off, and the study ends with exactly its rows."""
    content, frame = whole
    cut = data.draw(st.integers(0, len(content)), label="cut")
    monkeypatch.setattr(study, "run_one", fake_run)
    path = tmp_path_factory.mktemp("cut") / "study.jsonl"
    path.write_bytes(content[:cut])
    *lines, tail = content[:cut].split(b"\n")
    whole_tail = tail in content.split(b"\n")[:-1]  # a complete row without its newline
    complete, torn = len(lines) + whole_tail, bool(tail) and not whole_tail
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        resumed, calls = fake_study(path)
    reported = [w for w in caught if issubclass(w.category, study.ResultsFileWarning)]
    assert calls == 4 - complete
    assert len(reported) == torn and len(caught) == len(reported)
    assert_same_rows(resumed, frame)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing left to report
        rows = study.load(path)
    expected = study.expand(TRUNCATION_GRID, seeds=1, situations=("S",))
    assert sorted(row["key"] for row in rows) == sorted(study.run_key(spec) for spec in expected)


# ---------------------------------------------------------------------------------------------
# Parameter values the file cannot hold
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "grid, fixed, error, fragment",
    [
        ({"cov_ini": [1.0]}, {"envelope": ilqg_rs.SafetyEnvelope([-1.0] * 7, [1.0] * 7)}, TypeError, "'envelope'"),
        ({"envelope": [ilqg_rs.SafetyEnvelope([-1.0] * 7, [1.0] * 7)]}, None, TypeError, "SafetyEnvelope"),
        ({"cov_ini": [math.nan]}, None, ValueError, "no NaN or infinity"),
        ({"cov_ini": [1.0, math.inf]}, None, ValueError, "'cov_ini' = inf"),
        ({"cov_ini": [np.float64(math.nan)]}, None, ValueError, "no NaN"),
        ({"tcp_offset": [(0.0, 0.0, math.nan)]}, None, ValueError, "'tcp_offset'"),
        ({"cov_ini": [1 + 2j]}, None, TypeError, "a complex cannot be written"),
        ({"step_rule": [b"paper"]}, None, TypeError, "a bytes cannot be written"),
        ({"cov_ini": [{1.0, 2.0}]}, None, TypeError, "a set cannot be written"),
        ({"cov_ini": [{1: 2.0}]}, None, TypeError, "dict keys are strings"),
        ({"targets": [np.array([[1 + 1j, 0, 0]])]}, None, TypeError, "dtype complex128"),
        ({"targets": [np.array([[object(), 0, 0]])]}, None, TypeError, "dtype object"),
        ({"cov_ini": [1.0]}, {"max_iterations": object()}, TypeError, "fixed: 'max_iterations'"),
    ],
)
def test_values_the_file_cannot_hold_are_refused_before_any_run(tmp_path, grid, fixed, error, fragment):
    path = tmp_path / "study.jsonl"
    with CountingExecutor(1) as pool, pytest.raises(error, match=re.escape(fragment)):
        study.run(grid, seeds=1, situations=("S",), executor=pool, path=path, fixed=fixed, progress=False)
    assert pool.calls == 0 and not path.exists()
    with pytest.raises(error, match=re.escape(fragment)):
        study.expand(grid, fixed=fixed)


def test_numpy_values_are_plain_values_that_resume(tmp_path):
    path = tmp_path / "study.jsonl"
    grid = {"cov_ini": [np.float64(1.0), np.int64(100)], "psd": [np.bool_(True)]}
    frame, calls = run(path, grid=grid)
    assert calls == 2 and frame["error"].isna().all()
    assert run(path, grid={"cov_ini": [1, 100.0], "psd": [True]})[1] == 0  # the same runs
    specs = study.expand({"tcp_offset": [np.array([0.0, 0.0, 25.9])]}, fixed={"mode": "kinematic"})
    assert study.run_key(specs[0]) == study.run_key({**specs[0], "tcp_offset": [0.0, 0.0, 25.9]})


# ---------------------------------------------------------------------------------------------
# The default pool from a script read from standard input
# ---------------------------------------------------------------------------------------------

SCRIPT = """
from ilqg_rs import study
frame = study.run({"cov_ini": [1.0]}, seeds=1, situations=("S",), fixed={"mode": "kinematic", "max_iterations": 6},
                  progress=False, max_workers=2)
print("converged", bool(frame.loc[0, "converged"]), "error", frame.loc[0, "error"])
"""


def test_a_script_read_from_standard_input_runs_in_threads_with_a_warning(tmp_path):
    """Worker processes cannot run ``<stdin>`` as the main module: every run used to be a
    BrokenProcessPool row. The runs go to threads of the process instead, with one warning."""
    result = subprocess.run(
        [sys.executable, "-"], input=SCRIPT, capture_output=True, text=True, cwd=tmp_path, timeout=240, check=False
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "converged True error None"
    assert result.stderr.count("RuntimeWarning: study.run: worker processes cannot import the main module") == 1


@pytest.mark.parametrize(
    "attributes, importable",
    [
        ({"__file__": "<stdin>"}, False),
        ({"__file__": "/no/such/script.py"}, False),
        ({"__file__": __file__}, True),
        ({}, True),  # an interactive session, a notebook, python -c
        ({"__file__": "<stdin>", "__spec__": types.SimpleNamespace(name="package.script")}, True),  # python -m
    ],
)
def test_whether_worker_processes_can_import_the_main_module(monkeypatch, attributes, importable):
    main = types.ModuleType("__main__")
    main.__spec__ = None
    for name, value in attributes.items():
        setattr(main, name, value)
    monkeypatch.setitem(sys.modules, "__main__", main)
    assert study._main_is_importable() is importable
