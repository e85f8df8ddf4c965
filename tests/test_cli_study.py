"""``ilqg-rs --version`` (one version, Cargo.toml's) and ``ilqg-rs study GRID.json``."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import ilqg_rs
from ilqg_rs import study

ROOT = Path(__file__).resolve().parent.parent


def run_cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-W", "error", "-m", "ilqg_rs", *args], cwd=cwd, capture_output=True, text=True, timeout=240
    )


def test_the_version_is_written_in_one_place():
    # (No tomllib: Python 3.10 is supported.) The [package] table comes first in Cargo.toml.
    cargo = re.search(r'^version = "([^"]+)"$', (ROOT / "Cargo.toml").read_text(encoding="utf-8"), re.M)
    pyproject = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    assert 'dynamic = ["version"]' in pyproject and not re.search(r"^version\s*=", pyproject, re.M)
    assert cargo is not None
    assert ilqg_rs.__version__ == metadata.version("ilqg_rs") == cargo.group(1)


def test_version_flag(tmp_path):
    done = run_cli("--version", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"ilqg_rs {ilqg_rs.__version__}"


def test_study_command_runs_a_grid_and_prints_table_i_beside_the_paper(tmp_path):
    grid = {"grid": {"cov_ini": [1.0], "v": [0.1], "epsilon": [1e4], "alpha": [1e-7]}, "seeds": 1}
    (tmp_path / "grid.json").write_text(json.dumps(grid), encoding="utf-8")
    done = run_cli(
        "study", "grid.json", "--situations", "S", "--output", "rows.jsonl", "--workers", "1", "--quiet",
        "--compare-paper", cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    rows = study.load(tmp_path / "rows.jsonl")
    assert len(rows) == 1 and rows[0]["situation"] == "S" and rows[0]["converged"]
    assert "1 runs, 1 converged, 0 errors; rows in rows.jsonl" in done.stdout
    # The paper's chosen setting: our iterations, then the paper's 8.
    cell = re.search(r"\| 1 \| 0\.1 \| 10000 \| \*\*(\d+) ✓ / 8 ✓\*\* \|", done.stdout)
    assert cell is not None, done.stdout
    assert int(cell.group(1)) == rows[0]["iterations"]


def test_study_command_with_a_plain_grid_summarises_by_its_parameters(tmp_path):
    (tmp_path / "grid.json").write_text(json.dumps({"cov_ini": [1.0, 4.0]}), encoding="utf-8")
    done = run_cli("study", "grid.json", "--seeds", "1", "--situations", "R", "--workers", "1", "--quiet", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "2 runs" in done.stdout and re.search(r"situation R: \d/2 settings converge", done.stdout)
    assert len(study.load(tmp_path / "study.jsonl")) == 2


def test_study_command_refuses_bad_files(tmp_path):
    (tmp_path / "list.json").write_text("[1, 2]", encoding="utf-8")
    (tmp_path / "broken.json").write_text("{", encoding="utf-8")
    (tmp_path / "extra.json").write_text(json.dumps({"grid": {"cov_ini": [1]}, "sed": 1}), encoding="utf-8")
    (tmp_path / "unknown.json").write_text(json.dumps({"colour": ["red"]}), encoding="utf-8")
    for name, message in [
        ("missing.json", "GRID: cannot read 'missing.json'"),
        ("list.json", "GRID: expected a JSON object"),
        ("broken.json", "GRID: 'broken.json' is not JSON"),
        ("extra.json", "GRID: unknown keys ['sed']"),
        ("unknown.json", "study: grid: unknown parameter 'colour'"),
    ]:
        done = run_cli("study", name, "--quiet", cwd=tmp_path)
        assert done.returncode == 2 and message in done.stderr, (name, done.stderr)
