"""``python -m ilqg_rs arm`` against the fake KST server on loopback (a subprocess client): it
checks its arguments, the run log and the arm's pose before anything moves, says what to do
after a failure, and ends with a documented exit code, never a traceback."""

import json
import os
import re
import socket
import subprocess
import sys

import numpy as np
import pytest

import ilqg_rs
import ilqg_rs.arm.session
from ilqg_rs.arm import FakeKstServer, KstArm
from ilqg_rs.arm import protocol as kst
from ilqg_rs.envs import IiwaPositioning
from ilqg_rs.runlog import RunLog
from lock_holder import lock_held_by_another_process

pytestmark = pytest.mark.timeout(180)

X0 = np.array([140.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
TARGET = ["-600", "400", "750"]
SCALE = 0.002  # the fake's motion runs 500 times faster than real time
QUICK = ("--tolerance", "1.0", "--max-step", "100", "--max-distance", "120")


def fake_arm(x0=X0):
    return IiwaPositioning(np.array([-600.0, 400.0, 750.0]), x0=x0, mode="physics", n_threads=1)


def fake(env, **options):
    return FakeKstServer(env, time_scale=SCALE, **options)


def run_cli(port, log, *extra, answer=None, target=TARGET):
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
        *target,
        "--log",
        str(log),
        "--reply-timeout",
        "2",
        "--connect-timeout",
        "1",
        *extra,
    ]
    return subprocess.run(command, input=answer, capture_output=True, text=True, timeout=170)


def assert_clean(done):
    assert "Traceback" not in done.stderr and "Traceback" not in done.stdout, done.stderr


def free_port():
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    return port


@pytest.mark.parametrize("between", ["stay", "return"])
def test_dry_run_prints_the_envelope_first_commands_and_predicted_motion_time_and_moves_nothing(tmp_path, between):
    options = ("--dry-run", "--override", "25") + (() if between == "stay" else ("--between-rollouts", "return"))
    with fake(fake_arm()) as server:
        done = run_cli(server.port, tmp_path / "run.jsonl", *options)
    assert done.returncode == 0, done.stderr
    assert "safety envelope" in done.stdout and "first commands" in done.stdout
    assert done.stdout.count("jp_") == 3 and "dry run: nothing was moved" in done.stdout
    assert server.moves == [] and not any(c.startswith(("jp_", "doPTP")) for c in server.commands)
    found = re.search(
        rf"predicted motion time of the next batch \({between} between rollouts\): (\S+) s in (\d+) moves", done.stdout
    )
    assert found and "override 25 %" in done.stdout
    # the start pose's rollout, known without moving, is one sample of the first fit
    assert "N = 9 (next batch 8, sample reuse 1)" in done.stdout
    # the same prediction, computed here: 8 rollouts of T = 1 move out, each after a move back
    # to x0 or (staying, the default) from where the last one ended
    limits = fake_arm().joint_limits
    envelope = ilqg_rs.SafetyEnvelope(limits[:, 0] + 5, limits[:, 1] - 5, max_step=60.0, center=X0, max_distance=90.0)
    arm = KstArm("127.0.0.1", target=[-600.0, 400.0, 750.0], x0=X0, envelope=envelope, connect=False)
    learner = ilqg_rs.Learner(X0, cost_model="task", targets=arm.target_points, seed=0, envelope=envelope)
    learner.noisy_measurements = True
    noise = learner.sample_noise(8)
    x, seconds = X0, 0.0
    for i in range(len(noise)):
        start = x if between == "stay" else X0
        u = arm.wire_command(learner.controller.act(0, start, noise[i, 0]), start)[0]
        for goal in (u,) if between == "stay" else (X0, u):
            seconds += kst.move_duration(x, goal, 0.1, 0.25)
            x = goal
    assert int(found.group(2)) == (1 if between == "stay" else 2) * len(noise)
    assert float(found.group(1)) == pytest.approx(seconds, abs=0.05)


def test_no_confirmation_moves_nothing(tmp_path):
    with fake(fake_arm()) as server:
        done = run_cli(server.port, tmp_path / "run.jsonl", answer="no\n")
    assert done.returncode == 1
    assert "not started" in done.stderr and server.moves == []
    assert_clean(done)
    assert server.commands[-1] == "end" and any(event.endswith("ended (end)") for event in server.events)


def test_the_session_holds_the_log_locked_from_before_connecting(tmp_path):
    import selectors

    from ilqg_rs.runlog import RunLogLocked

    log = tmp_path / "run.jsonl"
    with fake(fake_arm()) as server:
        command = [sys.executable, "-m", "ilqg_rs", "arm", "--host", "127.0.0.1", "--port", str(server.port)]
        command += ["--target", *TARGET, "--log", str(log), "--reply-timeout", "2", "--connect-timeout", "1"]
        with subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE) as child:
            assert child.stdout is not None and child.stdin is not None
            selector = selectors.DefaultSelector()
            selector.register(child.stdout, selectors.EVENT_READ)
            shown = b""
            while b"Type 'yes'" not in shown:  # the prompt: connected, the plan printed
                assert selector.select(timeout=120), shown
                chunk = os.read(child.stdout.fileno(), 4096)
                assert chunk, shown
                shown += chunk
            with pytest.raises(RunLogLocked):  # a second run on the log stops before it moves
                RunLog(log, write=True)
            child.stdin.write(b"no\n")
            child.stdin.close()
            assert child.wait(timeout=60) == 1
    assert server.moves == []


def in_process(port, log, *extra):
    """``main`` in this process (for failures injected into ``learn``)."""
    from ilqg_rs.cli import main

    arguments = ["arm", "--host", "127.0.0.1", "--port", str(port), "--target", *TARGET, "--log", str(log)]
    return main([*arguments, "--reply-timeout", "2", "--connect-timeout", "1", *QUICK, "--yes", *extra])


@pytest.mark.parametrize(
    "failure, code",
    [
        (ValueError("learn: a bad start"), 2),
        (ilqg_rs.arm.ArmProtocolError("a garbled reply"), 3),
        (ilqg_rs.arm.ArmStartMismatch("the arm is elsewhere"), 5),
        (KeyboardInterrupt(), 130),
    ],
)
def test_every_exit_while_learning_ends_the_session(tmp_path, monkeypatch, capsys, failure, code):
    def failing_learn(env, learner, setup, **options):
        env.reset()  # the arm moves to the start, then learning fails
        raise failure

    monkeypatch.setattr(ilqg_rs.arm.session, "run_prepared", failing_learn)
    with fake(fake_arm()) as server:
        assert in_process(server.port, tmp_path / "run.jsonl") == code
    # the client sent 'end' before returning (stopping the fake reads what was sent)
    assert server.commands[-1] == "end" and any(event.endswith("ended (end)") for event in server.events)
    assert "Traceback" not in capsys.readouterr().err


def test_confirmed_run_learns_inside_the_envelope(tmp_path):
    log = tmp_path / "run.jsonl"
    with fake(fake_arm()) as server:
        done = run_cli(server.port, log, *QUICK, answer="yes\n")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "reached 1.0 mm" in done.stdout
    start = RunLog(log).start
    np.testing.assert_allclose(start["learner"]["config"]["x0"], X0, atol=1e-9)
    assert start["identity"]["environment"] == "KstArm" and start["identity"]["target"] == [-600.0, 400.0, 750.0]
    limits = fake_arm().joint_limits
    for before, commanded in server.moves:
        assert np.all(commanded >= limits[:, 0] + 5 - 1e-9) and np.all(commanded <= limits[:, 1] - 5 + 1e-9)
        assert np.all(np.abs(commanded - before) <= 100 + 1e-9)
        assert np.all(np.abs(commanded - X0) <= 120 + 1e-9)


def test_a_dropped_link_stops_cleanly_and_the_same_command_resumes_after_a_restart(tmp_path):
    log = tmp_path / "run.jsonl"
    options = (*QUICK, "--yes")
    with fake(fake_arm(), drop_after=60) as server:
        stopped = run_cli(server.port, log, *options)
        assert stopped.returncode == 3, stopped.stdout + stopped.stderr
        assert "restart the server application (MatlabToolboxServer) on the pendant" in stopped.stderr
        assert "rerun the same command" in stopped.stderr
        assert_clean(stopped)
        note = RunLog(log).records[-1]
        assert note["kind"] == "arm" and note["event"] == "stopped" and len(note["joints"]) == 7
        refused = run_cli(server.port, log, *options)  # before the restart: the session is used up
        assert refused.returncode == 3 and "does not answer" in refused.stderr
        assert_clean(refused)
        server.restart()
        resumed = run_cli(server.port, log, *options)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "resuming the run" in resumed.stdout and "reached 1.0 mm" in resumed.stdout


@pytest.mark.parametrize(
    "extra",
    [
        ("--tolerance", "-1"),
        ("--port", "70000"),
        ("--override", "0"),
        ("--override", "150"),
        ("--relative-velocity", "2"),
        ("--max-iterations", "0"),
        ("--seed", "-1"),
        ("--max-step", "nan"),
        ("--margin", "-5"),
        ("--reply-timeout", "0"),
        ("--host", ""),
        ("--target", "1", "2", "inf"),
    ],
)
def test_bad_arguments_are_exit_2_before_connecting(tmp_path, extra):
    with fake(fake_arm()) as server:
        done = run_cli(server.port, tmp_path / "run.jsonl", "--yes", *extra)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "usage" in done.stderr and "error: argument" in done.stderr
    assert_clean(done)
    assert server.connections == 0 and not (tmp_path / "run.jsonl").exists()


def test_an_unreachable_server_is_exit_3_and_says_nothing_of_resuming(tmp_path):
    done = run_cli(free_port(), tmp_path / "run.jsonl", "--yes")
    assert done.returncode == 3
    assert "Is the server application running" in done.stderr and "Nothing moved" in done.stderr
    assert "resume" not in done.stderr
    assert_clean(done)


def _partial_log(tmp_path, target=TARGET):
    """A run log of a run stopped by a dropped link (its note included)."""
    log = tmp_path / "run.jsonl"
    with fake(fake_arm(), drop_after=60) as server:
        assert run_cli(server.port, log, *QUICK, "--yes", target=target).returncode == 3
    return log


@pytest.mark.parametrize(
    "change,named",
    [
        (dict(target=["-590", "400", "750"]), "target: logged [-600.0, 400.0, 750.0], now [-590.0, 400.0, 750.0]"),
        (dict(extra=("--seed", "7")), "learner.seed: logged 0, now 7"),
        (dict(extra=("--tcp-offset", "25.9")), "tcp_offset"),
        (dict(extra=("--max-step", "50")), "max_step"),
    ],
)
def test_a_log_of_another_run_is_exit_2_before_connecting(tmp_path, change, named):
    log = _partial_log(tmp_path)
    before = log.read_bytes()
    with fake(fake_arm()) as server:  # a later option overrides the same one in QUICK
        done = run_cli(server.port, log, *QUICK, *change.get("extra", ()), "--yes", target=change.get("target", TARGET))
    assert done.returncode == 2, done.stdout + done.stderr
    assert "holds another run" in done.stderr and named in done.stderr
    assert_clean(done)
    assert server.connections == 0 and log.read_bytes() == before


def _one_iteration_then_the_arm_elsewhere(tmp_path):
    """A log of one iteration (the run did not reach the tolerance), and an arm that stands
    away from its start pose."""
    log = tmp_path / "run.jsonl"
    with fake(fake_arm()) as server:
        assert run_cli(server.port, log, *QUICK, "--yes", "--max-iterations", "1").returncode == 4
    return log, fake_arm(x0=X0 + np.array([10.0, 5.0, 0.0, -5.0, 0.0, 0.0, 0.0]))


def test_a_log_from_another_start_pose_is_exit_5_and_nothing_moves(tmp_path):
    log, elsewhere = _one_iteration_then_the_arm_elsewhere(tmp_path)
    with fake(elsewhere) as server:
        done = run_cli(server.port, log, *QUICK, "--yes")
    assert done.returncode == 5, done.stdout + done.stderr
    assert "from the logged run's start x0" in done.stderr and "Nothing moved" in done.stderr
    assert "--return-to-start" in done.stderr
    assert_clean(done)
    assert server.moves == [] and not any(c.startswith(("jp_", "doPTP")) for c in server.commands)
    assert server.commands[-1] == "end" and any(event.endswith("ended (end)") for event in server.events)


def test_a_finished_log_is_exit_5_before_connecting_and_suggests_no_move(tmp_path):
    log = tmp_path / "run.jsonl"
    with fake(fake_arm()) as server:
        assert run_cli(server.port, log, *QUICK, "--yes").returncode == 0
    for extra in ((), ("--return-to-start",)):
        with fake(fake_arm()) as server:
            done = run_cli(server.port, log, *QUICK, "--yes", *extra)
        assert done.returncode == 5, done.stdout + done.stderr
        assert "is finished: it reached 1 mm" in done.stderr and "nothing was connected or moved" in done.stderr
        assert "--return-to-start" not in done.stderr and "reached 1.0 mm:" not in done.stdout
        assert_clean(done)
        assert server.connections == 0 and server.moves == []


def test_return_to_start_brings_the_arm_back_through_the_envelope(tmp_path):
    log, elsewhere = _one_iteration_then_the_arm_elsewhere(tmp_path)
    with fake(elsewhere) as server:
        done = run_cli(server.port, log, *QUICK, "--yes", "--return-to-start")
    assert done.returncode == 0, done.stdout + done.stderr
    np.testing.assert_allclose(server.moves[0][1], X0, atol=1e-3)  # the first move goes back to x0


def test_a_file_that_is_not_a_run_log_is_exit_2(tmp_path):
    log = tmp_path / "notes.jsonl"
    log.write_text(json.dumps({"hello": 1}) + "\n")
    with fake(fake_arm()) as server:
        done = run_cli(server.port, log, "--yes")
    assert done.returncode == 2 and "line 1 is not an ilqg_rs run log record" in done.stderr
    assert_clean(done)
    assert server.connections == 0


def test_a_log_another_process_writes_is_exit_2(tmp_path):
    log = tmp_path / "run.jsonl"
    with lock_held_by_another_process(log), fake(fake_arm()) as server:
        done = run_cli(server.port, log, "--yes")
    assert done.returncode == 2 and "being written by another run" in done.stderr
    assert_clean(done)
    assert server.connections == 0


def test_help_lists_the_exit_codes():
    done = subprocess.run(
        [sys.executable, "-m", "ilqg_rs", "arm", "--help"], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0
    for line in ("0  the tolerance was reached", "2  bad arguments", "3  the link to the arm failed", "4  learning"):
        assert line in done.stdout
    assert "--override" in done.stdout and "--return-to-start" in done.stdout
