"""End-to-end tests of the command line ``python -m ilqg_rs demo`` (run as a subprocess)."""

import re
import subprocess
import sys

import matplotlib

matplotlib.use("Agg")

import matplotlib.image
import pytest

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ROW = re.compile(
    r"^\s*(\d+)\s+(\d+)\s+\S+\s+\S+\s+\S+\s+(True|False)\s+(\S+)\s+(\S+)\s+(\S+)\s*$"
)  # it, rollouts, eps, eta, KL, accepted, cost, distance, spread
SUMMARY = re.compile(
    r"^(reached|did not reach) (\S+) mm: final distance (\S+) mm after (\d+) iterations and (\d+) rollouts"
)


def run_cli(*args, cwd, timeout=60):
    # -W error: the demo must run without warnings, as the test suite does
    return subprocess.run(
        [sys.executable, "-W", "error", "-m", "ilqg_rs", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def parse_demo(stdout):
    """(header line, iteration rows [(it, total rollouts, distance)], summary match)."""
    lines = stdout.splitlines()
    headers = [i for i, line in enumerate(lines) if line.split()[:2] == ["it", "rollouts"]]
    assert len(headers) == 1, stdout
    header = lines[headers[0]]
    for title in ("epsilon", "eta", "KL", "accepted", "mean cost", "distance mm", "spread mm"):
        assert title in header
    rows = []
    summary = None
    for line in lines[headers[0] + 1 :]:
        row = ROW.match(line)
        if row:
            assert summary is None, "an iteration line after the summary"
            rows.append((int(row.group(1)), int(row.group(2)), float(row.group(5))))
            continue
        found = SUMMARY.match(line)
        if found:
            summary = found
    assert summary is not None, stdout
    return header, rows, summary


def check_png(path):
    assert path.is_file()
    assert path.read_bytes()[:8] == PNG_MAGIC
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100


def check_converged_run(result, png, tolerance="0.1"):
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    _, rows, summary = parse_demo(result.stdout)
    assert summary.group(1) == "reached" and summary.group(2) == tolerance
    iterations = int(summary.group(4))
    assert 1 <= iterations <= 16
    assert [r[0] for r in rows] == list(range(1, iterations + 1))  # one line per iteration
    totals = [r[1] for r in rows]
    assert totals == sorted(totals) and totals[-1] == int(summary.group(5))
    assert rows[-1][2] < float(tolerance)
    assert float(summary.group(3)) < float(tolerance)
    assert f"reached {tolerance} mm" in result.stdout
    check_png(png)
    return rows


def test_demo_default(tmp_path):
    png = tmp_path / "curve.png"
    result = run_cli("demo", "--output", str(png), cwd=tmp_path)
    assert result.stdout.splitlines()[0].startswith("ilqg_rs ")
    assert "situation S (kinematic)" in result.stdout
    assert "cost model 'state'" in result.stdout
    check_converged_run(result, png)
    assert f"learning curve written to {png}" in result.stdout


def test_demo_situation_r_task_model(tmp_path):
    png = tmp_path / "curve.png"
    result = run_cli(
        "demo", "--situation", "R", "--cost-model", "task", "--seed", "1", "--output", str(png), cwd=tmp_path
    )
    assert "situation R (kinematic)" in result.stdout
    assert "cost model 'task'" in result.stdout and "seed 1" in result.stdout
    rows = check_converged_run(result, png)
    assert rows[-1][1] < 150  # the task model needs few rollouts (measured: 41)


def test_a_restart_is_announced_before_its_iteration(tmp_path):
    # Seed 31 of S drives joint 1 to its limit and stalls 60 mm from the target.
    png = tmp_path / "curve.png"
    result = run_cli("demo", "--cost-model", "task", "--seed", "31", "--output", str(png), cwd=tmp_path)
    rows = check_converged_run(result, png)
    lines = result.stdout.splitlines()
    notes = [i for i, line in enumerate(lines) if line.startswith("(the run had stalled")]
    assert len(notes) == 1
    restarted = ROW.match(lines[notes[0] + 1])
    assert restarted is not None and f"iteration {restarted.group(1)} began anew from x0" in lines[notes[0]]
    # The restarted learner's first step starts over from the start pose, far from the target.
    assert rows[int(restarted.group(1)) - 1][2] > 100


def test_demo_tighter_tolerance(tmp_path):
    png = tmp_path / "curve.png"
    result = run_cli(
        "demo", "--situation", "R", "--cost-model", "task", "--tolerance", "0.01", "--output", str(png), cwd=tmp_path
    )
    check_converged_run(result, png, tolerance="0.01")


def test_demo_physics_mode(tmp_path):
    png = tmp_path / "curve.png"
    result = run_cli(
        "demo", "--mode", "physics", "--cost-model", "task", "--situation", "R", "--output", str(png), cwd=tmp_path
    )
    assert "situation R (physics)" in result.stdout
    check_converged_run(result, png)


def test_demo_not_reached_exits_with_code_4(tmp_path):
    png = tmp_path / "curve.png"
    result = run_cli("demo", "--max-iterations", "1", "--output", str(png), cwd=tmp_path)
    assert result.returncode == 4
    assert "Traceback" not in result.stderr and "Traceback" not in result.stdout
    _, rows, summary = parse_demo(result.stdout)
    assert [r[0] for r in rows] == [1]
    assert summary.group(1) == "did not reach"
    assert int(summary.group(4)) == 1
    assert float(summary.group(3)) >= 0.1
    check_png(png)  # the curve is written all the same


def test_help(tmp_path):
    result = run_cli("--help", cwd=tmp_path)
    assert result.returncode == 0
    assert "demo" in result.stdout and "usage" in result.stdout
    result = run_cli("demo", "--help", cwd=tmp_path)
    assert result.returncode == 0
    for option in ("--situation", "--mode", "--cost-model", "--seed", "--tolerance", "--max-iterations", "--output"):
        assert option in result.stdout
    assert not list(tmp_path.iterdir())  # --help writes nothing


@pytest.mark.parametrize(
    "args",
    [
        [],
        ["demo", "--situation", "X"],
        ["demo", "--seed", "one"],
        ["demo", "--seed", "-1"],
        ["demo", "--tolerance", "-1"],
        ["demo", "--tolerance", "nan"],
        ["demo", "--max-iterations", "0"],
        ["arm", "--target", "1", "2", "3"],
    ],
)
def test_bad_arguments_are_usage_errors(tmp_path, args):
    result = run_cli(*args, cwd=tmp_path)
    assert result.returncode == 2
    assert "usage" in result.stderr
    assert "Traceback" not in result.stderr
    assert not list(tmp_path.iterdir())  # nothing was written


def test_help_lists_the_exit_codes(tmp_path):
    result = run_cli("--help", cwd=tmp_path)
    assert "exit codes" in result.stdout and "4  learning ended without reaching the tolerance" in result.stdout
    result = run_cli("demo", "--help", cwd=tmp_path)
    assert "exit codes: 0 reached the tolerance, 2 bad arguments, 4 did not reach it" in result.stdout


def test_each_subcommand_describes_itself_and_the_program_names_itself_as_called(capsys):
    from ilqg_rs.cli import main

    texts = {"demo": "writes the learning curve", "study": "parameter study", "arm": "Sunrise Toolbox server"}
    for command, phrase in texts.items():
        with pytest.raises(SystemExit) as done:
            main([command, "--help"], prog="ilqg-rs")
        assert done.value.code == 0
        shown = " ".join(capsys.readouterr().out.split())
        assert shown.startswith(f"usage: ilqg-rs {command}") and phrase in shown
        assert all(other not in shown for name, other in texts.items() if name != command)
    assert "usage: python -m ilqg_rs" in run_cli("--help", cwd=None).stdout
