"""``python -m ilqg_rs arm`` against the fake KST server on loopback (a subprocess client)."""

import subprocess
import sys

import numpy as np
import pytest

from ilqg_rs.arm import FakeKstServer
from ilqg_rs.envs import IiwaPositioning
from ilqg_rs.runlog import RunLog

pytestmark = pytest.mark.timeout(120)

X0 = np.array([140.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
TARGET = ["-600", "400", "750"]


def fake_arm():
    return IiwaPositioning(np.array([-600.0, 400.0, 750.0]), x0=X0, mode="physics", n_threads=1)


def run_cli(port, log, *extra, answer=None):
    command = [
        sys.executable,
        "-m",
        "ilqg_rs",
        "arm",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--target",
        *TARGET,
        "--log",
        str(log),
        "--reply-timeout",
        "2",
        "--move-timeout",
        "10",
        *extra,
    ]
    return subprocess.run(command, input=answer, capture_output=True, text=True, timeout=110)


def test_dry_run_prints_the_envelope_and_first_commands_and_moves_nothing(tmp_path):
    with FakeKstServer(fake_arm()) as server:
        done = run_cli(server.port, tmp_path / "run.jsonl", "--dry-run")
    assert done.returncode == 0, done.stderr
    assert "safety envelope" in done.stdout and "first commands" in done.stdout
    assert done.stdout.count("jp_") == 3 and "dry run: nothing was moved" in done.stdout
    assert server.moves == []
    assert not any(c.startswith("jp_") for c in server.commands)


def test_no_confirmation_moves_nothing(tmp_path):
    with FakeKstServer(fake_arm()) as server:
        done = run_cli(server.port, tmp_path / "run.jsonl", answer="no\n")
    assert done.returncode == 1
    assert "not started" in done.stdout and server.moves == []


def test_confirmed_run_learns_inside_the_envelope(tmp_path):
    log = tmp_path / "run.jsonl"
    with FakeKstServer(fake_arm()) as server:
        done = run_cli(
            server.port, log, "--tolerance", "1.0", "--max-step", "100", "--max-distance", "120", answer="yes\n"
        )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "reached 1.0 mm" in done.stdout
    start = RunLog(log).records[0]["learner"]["config"]
    np.testing.assert_allclose(start["x0"], X0, atol=1e-9)
    limits = fake_arm().joint_limits
    for before, commanded in server.moves:
        assert np.all(commanded >= limits[:, 0] + 5 - 1e-9) and np.all(commanded <= limits[:, 1] - 5 + 1e-9)
        assert np.all(np.abs(commanded - before) <= 100 + 1e-9)
        assert np.all(np.abs(commanded - X0) <= 120 + 1e-9)


def test_a_dropped_link_stops_cleanly_and_the_same_command_resumes(tmp_path):
    log = tmp_path / "run.jsonl"
    options = ("--tolerance", "1.0", "--max-step", "100", "--max-distance", "120", "--yes")
    with FakeKstServer(fake_arm(), drop_after=60) as server:
        stopped = run_cli(server.port, log, *options)
        assert stopped.returncode == 3, stopped.stdout + stopped.stderr
        assert "rerun the same command to resume" in stopped.stderr and "Traceback" not in stopped.stderr
        resumed = run_cli(server.port, log, *options)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "resuming the run" in resumed.stdout and "reached 1.0 mm" in resumed.stdout
