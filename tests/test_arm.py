"""Tests of the real-arm layer: the KST framing and encoding, the fake server's rules (those of
the real KST application), ``KstArm`` against the ``FakeKstServer`` on loopback (physics-mode
MuJoCo iiwa), fault injection, the envelope, and a client written like the public ones.

Units: degrees, mm. The fake's motion runs 500 times faster than real time (``time_scale``) and
the client is told so; every test uses short timeouts so a fault can never hang the suite.
"""

import itertools
import math
import socket
import threading
import time

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.arm import (
    ArmConnectionError,
    ArmError,
    ArmNak,
    ArmProtocolError,
    ArmStartMismatch,
    ArmTimeout,
    FakeKstServer,
    KstArm,
    LineReader,
)
from ilqg_rs.arm import protocol as kst
from ilqg_rs.envs import R_TCP_OFFSET, IiwaPositioning

pytestmark = pytest.mark.timeout(60)

X0 = np.array([140.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
TARGET = np.array([-600.0, 400.0, 750.0])
SCALE = 0.002  # the fake's seconds per second of motion
FAST = dict(connect_timeout=2.0, reply_timeout=1.0, time_scale=SCALE)


def physics_env(x0=X0):
    return IiwaPositioning(TARGET, x0=x0, mode="physics", tcp_offset=R_TCP_OFFSET, n_threads=1)


def fake(env, **options):
    return FakeKstServer(env, **{"time_scale": SCALE, **options})


def envelope(max_step=75.0, max_distance=100.0, mode="clip", margin=2.0):
    limits = physics_env().joint_limits
    return ilqg_rs.SafetyEnvelope(
        limits[:, 0] + margin,
        limits[:, 1] - margin,
        max_step=np.full(7, max_step),
        center=X0,
        max_distance=np.full(7, max_distance),
        mode=mode,
    )


def make_arm(server, **options):
    options = {**FAST, **options}
    options.setdefault("envelope", envelope())
    return KstArm("127.0.0.1", server.port, target=TARGET, x0=X0, tcp_offset=R_TCP_OFFSET, **options)


def assert_moves_inside(server, env_):
    """Every move the fake executed was inside the envelope at the joints it started from."""
    assert server.moves
    for before, target in server.moves:
        assert env_.contains(target, before), (before, target)
    targets = server.joint_targets()
    assert len(targets) == len(server.moves)
    np.testing.assert_array_equal(targets, np.array([t for _, t in server.moves]))


def wait_for(condition, what, timeout=10.0):
    """Polls ``condition`` (the fake's threads act asynchronously); fails after ``timeout``."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"not reached: {what}")
        time.sleep(0.01)


class Raw:
    """A bare line client for the server's own rules: one line out, one line back."""

    def __init__(self, port, timeout=1.0):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        self.reader = LineReader(self.sock)
        self.timeout = timeout

    def send(self, line):
        self.sock.sendall(line.encode("ascii") + b"\n")

    def ask(self, line, replies=1):
        self.send(line)
        return [self.reader.read_line(self.timeout) for _ in range(replies)]

    def close(self):
        self.sock.close()


@pytest.fixture
def sim():
    env_ = physics_env()
    yield env_
    env_.close()


# ------------------------------------------------------------------ framing and encoding


def test_line_reader_partial_and_coalesced_packets():
    a, b = socket.socketpair()
    with a, b:
        reader = LineReader(a)
        b.sendall(b"do")

        def rest():
            time.sleep(0.05)
            b.sendall(b"ne\n1.5_2.0E-5_\r\nend")

        threading.Thread(target=rest).start()
        assert reader.read_line(1.0) == "done"  # one reply over two packets
        assert reader.read_line(0.01) == "1.5_2.0E-5_"  # second reply already buffered, CR dropped
        with pytest.raises(ArmTimeout):
            reader.read_line(0.05)  # "end" has no newline yet
        assert reader.pending == b"end"  # and is kept for later
        b.sendall(b"\n")
        assert reader.read_line(1.0) == "end"
        b.close()
        with pytest.raises(ArmConnectionError):
            reader.read_line(1.0)


def test_line_reader_rejects_overlong_lines():
    a, b = socket.socketpair()
    with a, b:
        reader = LineReader(a, max_line=16)
        b.sendall(b"x" * 40)
        with pytest.raises(ArmProtocolError):
            reader.read_line(1.0)


def test_encoding_and_parsing():
    assert kst.encode_joint_target([0.0, 1.0, -0.5, 0.123456789, 0, 0, 0]) == (
        "jp_0.00000_1.00000_-0.50000_0.12346_0.00000_0.00000_0.00000_"
    )
    assert kst.encode_joint_target([0.123456] * 7, decimals=4).startswith("jp_0.1235_")
    assert kst.encode_relative_velocity(0.1) == "jRelVel_0.1_"
    for bad in (1.5, 0.0, True, float("nan")):
        with pytest.raises(ValueError, match="relative_velocity"):
            kst.encode_relative_velocity(bad)
    assert kst.encode_tool_frame([0.0, 0.0, 25.893]) == "TFtrans_0.000000_0.000000_25.893000_0.000000_0.000000_0.000000"
    np.testing.assert_array_equal(kst.parse_fields("1.0_-2.5E-5_3_", 3), [1.0, -2.5e-5, 3.0])
    np.testing.assert_array_equal(kst.parse_fields("1.0_2.0", 2), [1.0, 2.0])
    for bad in ("1.0_2.0_", "done", "1.0_nan_3.0_", ""):
        with pytest.raises(ArmProtocolError):
            kst.parse_fields(bad, 3)
    with pytest.raises(ArmProtocolError, match="within"):
        kst.parse_fields("1.0_1E308_0.5_", 3, bound=2 * math.pi)
    values = np.array([0.3, -1.2, 2.0, 0.0, 0.7, -2.9, 1e-7])
    assert kst.parse_fields(kst.format_fields(values), 7).tolist() == values.tolist()  # exact


@pytest.mark.parametrize(
    "value,java",
    [
        (1e-5, "1.0E-5"),
        (-2.5e-4, "-2.5E-4"),
        (0.001, "0.001"),
        (1.0, "1.0"),
        (123.456, "123.456"),
        (9999999.0, "9999999.0"),
        (1e7, "1.0E7"),
        (1.2345e13, "1.2345E13"),
        (0.0, "0.0"),
        (-0.0, "-0.0"),
        (math.pi, "3.141592653589793"),
    ],
)
def test_java_number_format(value, java):
    """Java's ``Double.toString``: plain from 1e-3 to 1e7, else computerized scientific."""
    assert kst.java_double(value) == java
    assert float(java) == value


def test_move_duration_follows_the_data_sheet_speeds():
    a4 = np.zeros(7)
    a4[3] = 75.0
    assert kst.move_duration(np.zeros(7), a4, 0.1) == pytest.approx(10.0)  # 75 / (75 x 0.1)
    assert kst.move_duration(np.zeros(7), a4, 0.1, override=0.1) == pytest.approx(100.0)
    both = a4.copy()
    both[6] = 100.0  # A7 at 135 deg/s is faster: A4 still decides
    assert kst.move_duration(np.zeros(7), both, 0.1) == pytest.approx(10.0)
    both[6] = 200.0
    assert kst.move_duration(np.zeros(7), both, 0.5) == pytest.approx(200.0 / (135.0 * 0.5))


def test_abc_round_trip():
    rng = np.random.default_rng(0)
    for a, b, c in rng.uniform(-1.5, 1.5, size=(20, 3)):
        rot = kst.abc_to_matrix(a, b, c)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(kst.matrix_to_abc(rot), (a, b, c), atol=1e-12)


# ------------------------------------------------------------------ the arguments


@pytest.mark.parametrize(
    "name,options",
    [
        ("port", dict(port=70000)),
        ("port", dict(port=1.5)),
        ("port", dict(port=True)),
        ("port", dict(port=0)),
        ("host", dict(host=None)),
        ("host", dict(host="")),
        ("envelope", dict(envelope=ilqg_rs.SafetyEnvelope(np.full(3, -10.0), np.full(3, 10.0)))),
        ("envelope", dict(envelope=object())),
        ("override", dict(override=0.0)),
        ("override", dict(override=1.5)),
        ("relative_velocity", dict(relative_velocity=0.0)),
        ("relative_velocity", dict(relative_velocity=True)),
        ("reply_timeout", dict(reply_timeout=-1.0)),
        ("connect_timeout", dict(connect_timeout=float("inf"))),
        ("move_margin", dict(move_margin=0.5)),
        ("move_slack", dict(move_slack=-1.0)),
        ("arrival_tolerance", dict(arrival_tolerance=0.0)),
        ("time_scale", dict(time_scale=0.0)),
        ("start_tolerance", dict(start_tolerance=float("nan"))),
        ("eef_frame", dict(eef_frame="tool")),
        ("decimals", dict(decimals=2)),
        ("cache_size", dict(cache_size=0)),
        ("joint_margin", dict(joint_margin=-1.0)),
        ("target", dict(target=[1.0, 2.0])),
        ("x0", dict(x0=[0.0] * 6)),
        ("x0", dict(x0=[float("nan")] * 7)),
        ("tcp_offset", dict(tcp_offset=[1.0, 2.0])),
    ],
)
def test_every_argument_is_checked_before_connecting(name, options):
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    listener.settimeout(0.1)
    arguments = {"host": "127.0.0.1", "port": listener.getsockname()[1], "target": TARGET, "x0": X0, **options}
    host, port = arguments.pop("host"), arguments.pop("port")
    with listener:
        with pytest.raises(ValueError, match=f"^{name}"):
            KstArm(host, port, **arguments)
        with pytest.raises(TimeoutError):
            listener.accept()  # nobody connected


def test_there_is_no_reconnect_option():
    with pytest.raises(TypeError):
        KstArm("127.0.0.1", target=TARGET, reconnect=1, connect=False)


# ------------------------------------------------------------------ the server's rules


def test_one_session_per_start_refused_after_end(sim):
    with fake(sim) as server:
        with make_arm(server) as arm:
            arm.reset()
        wait_for(lambda: server.state == "ended", "the application ends after 'end'")
        with pytest.raises(ArmConnectionError, match="Is the server application running"):
            make_arm(server, connect_timeout=0.3)
        server.restart()  # the operator restarts the application on the pendant
        with make_arm(server) as arm:
            np.testing.assert_allclose(arm.reset(), X0, atol=1e-3)
    assert server.connections == 2 and server.applications == 2


def test_after_a_client_drops_connections_succeed_and_nothing_answers(sim):
    with fake(sim) as server:
        raw = Raw(server.port)
        assert raw.ask("getJointsPositions")[0].count("_") == 7
        raw.close()  # gone without 'end'
        wait_for(lambda: server.state == "dead", "the session is used up")
        late = Raw(server.port, timeout=0.3)  # the TCP connection succeeds ...
        with pytest.raises(ArmTimeout):
            late.ask("getJointsPositions")  # ... and nothing ever answers
        late.close()
        with pytest.raises(ArmTimeout, match=r"does not answer.*Restart the server application"):
            make_arm(server, reply_timeout=0.3)
        assert server.connections == 1


def test_a_second_client_is_never_answered(sim):
    with fake(sim) as server, make_arm(server) as arm:
        with pytest.raises(ArmTimeout, match="one connection per start"):
            make_arm(server, reply_timeout=0.3)
        arm.reset()  # the first session is unharmed
        assert server.connections == 1


def test_the_accept_window_ends_the_application(sim):
    with fake(sim, accept_window=0.2) as server:
        wait_for(lambda: server.state == "ended", "the accept window expires")
        assert "no client within" in server.events[-1]
        with pytest.raises(ArmConnectionError):
            make_arm(server, connect_timeout=0.3)


def test_a_target_beyond_the_controllers_limits_is_a_nak(sim):
    limits = sim.joint_limits.copy()
    limits[1] = [-30.0, 30.0]  # the controller's own limit for A2 is narrower than the envelope
    with fake(sim, joint_limits=limits) as server:
        arm = make_arm(server)
        arm.reset()
        with pytest.raises(ArmNak, match=r"answered .nak.*restart the server application") as failed:
            arm.step(X0 + np.array([0.0, 40.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
        assert "beyond the controller's own joint limits" in str(failed.value)
        assert not arm.connected
        assert "joint 2 target" in server.naks[0] and "beyond the limits [-30, 30]" in server.naks[0]
        assert len(server.moves) == 1  # only the reset's move: the refused one did not happen


def test_after_a_nak_the_default_tool_is_attached_again(sim):
    with fake(sim) as server:
        raw = Raw(server.port)
        assert raw.ask("jRelVel_0.1_") == ["done"]
        assert raw.ask(kst.encode_tool_frame([0.0, 0.0, 100.0])) == ["done"]
        tool = kst.parse_fields(raw.ask("Eef_pos")[0], 6)
        flange_position, flange_rotation = sim.flange_pose(X0)
        np.testing.assert_allclose(tool[:3], flange_position + flange_rotation @ [0.0, 0.0, 100.0], atol=1e-9)
        assert raw.ask(kst.encode_joint_target(np.radians(X0 + np.array([0, 200.0, 0, 0, 0, 0, 0])))) == ["done"]
        assert raw.ask("doPTPinJS", replies=2) == ["done", "nak"]  # acknowledged, then refused
        flange = kst.parse_fields(raw.ask("Eef_pos")[0], 6)
        np.testing.assert_allclose(flange[:3], sim.flange_position(X0), atol=1e-9)
        raw.close()


def test_a_move_without_relative_velocity_or_with_a_bad_one_is_a_nak(sim):
    with fake(sim) as server:
        raw = Raw(server.port)
        assert raw.ask(kst.encode_joint_target(np.radians(X0))) == ["done"]
        assert raw.ask("doPTPinJS", replies=2) == ["done", "nak"]  # no jRelVel yet: 0
        assert raw.ask("jRelVel_1.5_") == ["done"]  # the server takes any number ...
        assert raw.ask("doPTPinJS", replies=2) == ["done", "nak"]  # ... and the move fails
        assert raw.ask("jRelVel_0.1_") == ["done"]
        assert raw.ask("doPTPinJS", replies=2) == ["done", "done"]
        raw.close()
    assert [why.split(":")[0] for why in server.naks] == ["doPTPinJS", "doPTPinJS"]
    assert len(server.moves) == 1


def test_a_move_without_a_stored_target_goes_to_all_zero_joints(sim):
    with fake(sim) as server:
        raw = Raw(server.port)
        raw.ask("jRelVel_1.0_")
        assert raw.ask("doPTPinJS", replies=2) == ["done", "done"]
        raw.close()
    np.testing.assert_array_equal(server.moves[0][1], np.zeros(7))
    np.testing.assert_allclose(server.joints, np.zeros(7), atol=1e-3)


def test_empty_lines_are_ignored_and_numbers_are_written_the_java_way():
    tiny = physics_env(x0=X0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1e-5]))
    with fake(tiny) as server:
        raw = Raw(server.port)
        raw.send("")
        reply = raw.ask("getJointsPositions")[0]
        raw.close()
    assert server.errors == [] and server.commands == ["getJointsPositions"]
    fields = reply.split("_")
    assert fields[-1] == "" and "E-" in fields[6]  # 1.7453292519943295E-7 radians
    np.testing.assert_array_equal(np.degrees(kst.parse_fields(reply, 7)), tiny.reset())
    tiny.close()


def test_a_bad_number_in_jp_kills_the_reading_thread(sim):
    with fake(sim) as server:
        raw = Raw(server.port, timeout=0.3)
        with pytest.raises(ArmTimeout):
            raw.ask("jp_0.1_abc_0_0_0_0_0_")
        with pytest.raises(ArmTimeout):
            raw.ask("getJointsPositions")  # nothing answers any more
        raw.close()
        assert server.state == "dead" and "not a number" in server.errors[0]


def test_tftrans_without_six_numbers_is_a_nak_and_ends_the_application(sim):
    with fake(sim) as server:
        raw = Raw(server.port)
        assert raw.ask("TFtrans_0_0_10_0_0") == ["nak"]
        wait_for(lambda: server.state == "ended", "the application ends")
        raw.close()


def test_moves_take_the_predicted_time(sim):
    with fake(sim, override=0.5) as server, make_arm(server, override=0.5) as arm:
        arm.reset()
        u = X0 + np.array([10.0, -5.0, 3.0, 20.0, 0.0, 0.0, 1.0])
        predicted = arm.predicted_move_time(u)
        arm.step(u)
        before, target = server.moves[-1]
        assert predicted == pytest.approx(20.0 / (75.0 * 0.1 * 0.5), rel=1e-3)  # A4 decides
        assert server.move_durations[-1] == pytest.approx(
            kst.move_duration(before, target, 0.1, 0.5) + server.settle_time
        )
        assert arm.move_timeout(u, before) == pytest.approx(
            SCALE * arm.move_margin * kst.move_duration(before, target, 0.1, 0.5) + arm.move_slack, rel=1e-3
        )


def test_a_slower_override_than_the_client_was_told_times_out_and_the_arm_keeps_moving(sim):
    with fake(sim, override=0.05) as server:
        arm = make_arm(server, override=1.0, move_margin=1.0)
        arm.reset()
        arm.move_slack = 0.0  # the wait is the predicted time alone
        u = X0 + np.array([0.0, 0.0, 0.0, 30.0, 0.0, 0.0, 0.0])
        with pytest.raises(ArmTimeout, match=r"override 100 %.*may still be moving"):
            arm.step(u)
        assert not arm.connected
        # the controller finishes the move it started: KST has no stop word
        wait_for(lambda: len(server.moves) == 2, "the move ends on the controller")
        np.testing.assert_allclose(server.moves[-1][1], u, atol=1e-3)


def test_the_same_move_at_the_right_override_ends_in_time(sim):
    with fake(sim, override=0.05) as server, make_arm(server, override=0.05, move_slack=0.5) as arm:
        arm.reset()
        x = arm.step(X0 + np.array([0.0, 0.0, 0.0, 30.0, 0.0, 0.0, 0.0]))
        np.testing.assert_allclose(x[3], 30.0, atol=0.05)


def test_no_two_main_thread_commands_follow_each_other(sim):
    # The server loses a main-thread command that arrives before it cleared the previous one:
    # a joint reading (answered by the reading thread) always goes between two of them.
    with fake(sim) as server, make_arm(server, eef_frame="tcp") as arm:
        arm.reset()
        arm.step(X0 + 0.5)
        arm.read_pose()
        arm.read_pose()
    words = [c for c in server.commands if c != "end"]
    for first, second in itertools.pairwise(words):
        assert not (first.startswith(kst.MAIN_THREAD_WORDS) and second.startswith(kst.MAIN_THREAD_WORDS)), words
    assert server.lost == [] and server.errors == []


def test_a_command_the_server_lost_is_not_sent_again_and_the_arm_is_located(sim):
    with fake(sim, race=0.5) as server:
        arm = make_arm(server, reply_timeout=0.3)
        with pytest.raises(ArmTimeout, match="loses a command") as caught:
            for i in range(5):
                arm.step(X0 + 0.5 * (i + 1))
        assert not arm.connected
    # The race lost the move's word, the first main-thread command after jRelVel's reply (the
    # client's end took its place in the slot): sent once, never again, and nothing moved.
    assert "the reply to 'doPTPinJS'" in str(caught.value)
    assert server.commands.count("doPTPinJS") == 1 and server.moves == [] and arm.moves == 0
    assert "it stands still at" in str(caught.value) and "that move did not run" in str(caught.value)
    np.testing.assert_allclose(arm.last_measured, X0, atol=1e-3)


# ------------------------------------------------------------------ the client on the fake


@pytest.mark.parametrize("frame", ["flange", "tcp"])
def test_readings_match_the_model_in_both_frames(sim, frame):
    with fake(sim) as server, make_arm(server, eef_frame=frame) as arm:
        x = arm.reset()
        np.testing.assert_allclose(x, X0, atol=1e-3)  # measured (settled, read back in radians)
        assert server.relative_velocity == 0.1
        attached = [c for c in server.commands if c.startswith("TFtrans")]
        assert attached == ([kst.encode_tool_frame([0.0, 0.0, R_TCP_OFFSET])] if frame == "tcp" else [])
        x1 = arm.step(X0 + np.array([2.0, 5.0, -1.0, -8.0, 1.0, 4.0, 0.5]))
        # the measured state is the simulation's; the pose the controller reported gives the
        # same tool point as the bundled model's forward kinematics
        np.testing.assert_allclose(arm.tool_points(x1), sim.tool_points(x1), atol=1e-6)
        np.testing.assert_allclose(arm.distance(x1), sim.distance(x1), atol=1e-6)
        np.testing.assert_allclose(
            arm.read_position(),
            sim.flange_position(x1) if frame == "flange" else sim.forward_kinematics(x1),
            atol=1e-6,
        )
        # an arbitrary state: the model
        np.testing.assert_allclose(arm.distance(X0 + 1.0), sim.distance(X0 + 1.0), atol=1e-9)
    assert server.commands[-1] == "end"


def test_the_tcp_frame_with_a_sideways_tool_and_several_tool_points(sim):
    tcp = np.array([10.0, -20.0, 30.0])
    points = np.array([[10.0, -20.0, 30.0], [0.0, 0.0, 80.0]])
    goals = np.array([[-600.0, 400.0, 750.0], [-620.0, 400.0, 760.0]])
    model = IiwaPositioning(TARGET, x0=X0, tcp_offset=tcp, tool_points=points, target_points=goals)
    with fake(sim) as server:
        arm = KstArm(
            "127.0.0.1",
            server.port,
            target=TARGET,
            x0=X0,
            tcp_offset=tcp,
            tool_points=points,
            target_points=goals,
            eef_frame="tcp",
            envelope=envelope(),
            **FAST,
        )
        x1 = arm.step(X0 + np.array([3.0, 4.0, 0.0, -6.0, 2.0, 1.0, 5.0]))
        np.testing.assert_allclose(arm.read_position(), model.forward_kinematics(x1), atol=1e-6)
        np.testing.assert_allclose(arm.tool_points(x1), model.tool_points(x1), atol=1e-6)
        arm.close()


def test_learning_over_loopback_reaches_0_1_mm(sim):
    env_ = envelope()
    with fake(sim) as server, make_arm(server, envelope=env_) as arm:
        learner = ilqg_rs.Learner(arm.x0, cost_model="task", targets=arm.target_points, seed=1, envelope=env_)
        history = ilqg_rs.learn(arm, learner, tolerance=0.1, max_iterations=20, progress=False)
    assert history.converged, history
    assert history.final_distance < 0.1
    assert_moves_inside(server, env_)
    # the physics model agrees that the last commanded pose is there
    assert sim.distance(server.joints) < 0.1
    assert server.errors == [] and server.naks == []


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4))
def test_learning_over_loopback_seeds(sim, seed):
    env_ = envelope()
    with fake(sim, split=7, split_pause=0.0, race=0.01) as server, make_arm(server, envelope=env_) as arm:
        learner = ilqg_rs.Learner(arm.x0, cost_model="task", targets=arm.target_points, seed=seed, envelope=env_)
        history = ilqg_rs.learn(arm, learner, tolerance=1.0, max_iterations=20, progress=False)
    assert history.converged, history
    assert_moves_inside(server, env_)


def test_start_mismatch_refuses_to_move():
    other = physics_env(x0=X0 + np.array([0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0]))
    with fake(other) as server, pytest.raises(ArmStartMismatch, match="joint 4"):
        make_arm(server)
    assert not any(c.startswith(("jp_", "doPTP")) for c in server.commands)
    assert server.commands[-1] == "end"
    other.close()


def test_within_start_tolerance_is_accepted():
    near = physics_env(x0=X0 + 0.05)
    with fake(near) as server, make_arm(server, start_tolerance=0.1) as arm:
        x = arm.reset()  # the measured joints, near x0
        np.testing.assert_allclose(x, X0, atol=1e-3)
        np.testing.assert_array_equal(arm.measured_start, x)
    with fake(near) as server, make_arm(server, start_tolerance=0.1, exact_start=True) as arm:
        np.testing.assert_allclose(arm.reset(), X0, atol=1e-3)  # exact_start: the learner's x0 itself
        np.testing.assert_allclose(arm.measured_start, X0, atol=1e-3)
    near.close()


def test_clipping_before_sending(sim):
    env_ = envelope(max_step=5.0, max_distance=8.0)
    with fake(sim) as server, make_arm(server, envelope=env_, between_rollouts="return") as arm:
        arm.reset()
        x = arm.step(X0 + np.array([30.0, -30.0, 3.0, 0.0, 0.0, 0.0, 0.0]))
        np.testing.assert_allclose(arm.last_command[:3], X0[:3] + np.array([5.0, -5.0, 3.0]), atol=1e-3)
        x = arm.step(x + 30.0)  # max_distance 8 from the center
        assert np.all(arm.last_command <= X0 + 8.0)
        arm.reset()  # 8 degrees back with max_step 5: two moves
        assert np.max(np.abs(server.moves[-2][1] - server.moves[-2][0])) <= 5.0 + 1e-9
        np.testing.assert_allclose(server.moves[-1][1], X0, atol=1e-3)
    assert_moves_inside(server, env_)


def test_refusing_envelope_sends_nothing(sim):
    env_ = envelope(max_step=5.0, mode="refuse")
    with fake(sim) as server, make_arm(server, envelope=env_) as arm:
        arm.reset()
        sent = len(server.commands)
        with pytest.raises(ilqg_rs.EnvelopeViolation):
            arm.step(X0 + np.array([0.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
        assert len(server.commands) == sent
        arm.step(X0 + 4.0)  # still usable
    assert_moves_inside(server, env_)


def test_wire_rounding_stays_inside_the_envelope(sim):
    # the allowed box ends between two 5-decimal radian values: rounding must go inward
    env_ = envelope(max_step=1.0000003)
    with fake(sim) as server, make_arm(server, envelope=env_) as arm:
        arm.reset()
        for _ in range(3):
            arm.step(arm.read_joints() + 5.0)
    assert_moves_inside(server, env_)


def test_identity_names_what_makes_the_run(sim):
    with fake(sim) as server, make_arm(server) as arm:
        identity = arm.identity()
    assert identity["environment"] == "KstArm"
    assert identity["target"] == TARGET.tolist() and identity["x0"] == X0.tolist()
    assert identity["tcp_offset"] == [0.0, 0.0, R_TCP_OFFSET] and identity["eef_frame"] == "flange"
    assert identity["model_sha256"] == sim.identity()["model_sha256"]
    assert identity["envelope"]["max_step"] == [75.0] * 7


# ------------------------------------------------------------------ faults


def run_steps(server, n=3, **options):
    with make_arm(server, **options) as arm:
        x = arm.reset()
        out = [x]
        for i in range(n):
            out.append(arm.step(X0 + 0.5 * (i + 1)))
            out.append(arm.distance(out[-1]))
    return out


@pytest.mark.parametrize(
    "faults, options",
    [
        (dict(split=3), {}),
        (dict(split=1, split_pause=0.0), {}),
        (dict(coalesce=True), {}),
        (dict(delay=0.05), {}),
        # every reply late, within the reply timeout: waited for, never asked for again
        (dict(delay=0.7), dict(reply_timeout=3.0)),
        (dict(move_time=0.2), {}),
    ],
)
def test_survivable_faults(faults, options):
    reference_env, faulty_env = physics_env(), physics_env()
    with fake(reference_env) as server:
        reference = run_steps(server, **options)
    expected = list(server.commands)
    with fake(faulty_env, **faults) as server:
        observed = run_steps(server, **options)
    for a, b in zip(reference, observed, strict=True):
        np.testing.assert_array_equal(a, b)
    assert server.commands == expected  # the same commands, each once
    assert server.errors == [] and server.lost == []
    reference_env.close()
    faulty_env.close()


def _set_fault(server, name):
    """Turns on the fault ``name`` at the next command."""
    now = len(server.commands)
    if name == "late":  # every reply (the reading thread's too) later than the client waits
        server.faults.delay = 3.0
    elif name == "silent":  # nothing answers from the next command on
        server.faults.silent_after = now
    elif name == "silent at the move":  # the target is stored, the move's word is never answered
        server.faults.silent_after = now + 1
    elif name == "race":  # the server loses main-thread commands
        server.faults.race = 0.5
    elif name == "hang":  # the move is acknowledged, its end never reported
        server.faults.hang_moves = True
    elif name == "slow":  # the move outlasts the client's wait many times
        server.faults.move_time = 5.0
    else:
        raise AssertionError(name)


@pytest.mark.parametrize("name", ["late", "silent", "silent at the move", "race", "hang", "slow"])
def test_after_a_fault_no_move_runs_and_no_command_is_sent_again(sim, name):
    with fake(sim) as server:
        arm = make_arm(server, reply_timeout=0.5, move_slack=0.3)
        arm.reset()
        arm.step(X0 + 0.5)
        _set_fault(server, name)
        begun = len(server.commands)
        with pytest.raises(ArmError, match="asked where the arm is") as caught:
            for i in range(5):
                arm.step(X0 + 0.5 * (i + 2))
        assert not arm.connected
        completed = arm.moves
    # server.stop() joined the fake's threads: every move it will ever run is in server.moves
    commands = server.commands[begun:]
    sent = [c for c in commands if c not in ("getJointsPositions", "end")]
    ptp = sent.count("doPTPinJS")
    assert len(server.moves) <= completed + 1 and ptp <= 1 + (completed - 2)  # at most the move in progress
    assert len(server.moves) - 2 <= ptp  # each move the fake ran was sent, once
    targets = [c for c in sent if c.startswith("jp_")]
    assert len(targets) == len(set(targets)) and ptp <= len(targets)  # no command twice
    # after the command that got no answer: only joint readings and the client's end
    last = max(i for i, c in enumerate(commands) if c not in ("getJointsPositions", "end"))
    assert set(commands[last + 1 :]) <= {"getJointsPositions", "end"} and commands[-1] == "end"
    message = str(caught.value)
    if name in ("hang", "race"):
        assert "stands still at" in message and "the move ran" in message
        np.testing.assert_allclose(arm.last_measured, server.moves[-1][1], atol=0.05)
    elif name == "slow":
        assert "still moving at" in message and "watch it" in message
        before, target = server.moves[-1]
        assert np.all(np.abs(arm.last_measured - target) < np.abs(target - before))  # on its way
    else:
        assert "no answer" in message and "watch it" in message


def test_a_reply_nobody_asked_for_is_an_error_not_data():
    a, b = socket.socketpair()
    arm = KstArm("127.0.0.1", 1, target=TARGET, x0=X0, envelope=envelope(), connect=False, **FAST)
    arm._sock, arm._reader = a, LineReader(a)  # a hand-made controller on the other end
    b.sendall(b"done\n")  # a duplicate acknowledgement, before the client asks anything
    with pytest.raises(ArmProtocolError, match="answers nothing the client asked"):
        arm.read_joints()
    assert not arm.connected
    b.settimeout(1.0)
    received = b""
    while chunk := b.recv(1024):
        received += chunk
    assert received == b"end\n"  # the question was never sent
    b.close()


def test_a_joint_reading_that_disagrees_with_the_completed_move_stops_the_run(sim):
    with fake(sim) as server:
        arm = make_arm(server)
        arm.reset()
        measured = server.joints_now
        server.joints_now = lambda: measured() + np.array([59.0, 0, 0, 0, 0, 0, 0])
        with pytest.raises(ArmProtocolError, match=r"joint A1 at 199 degrees, 59 degrees from the target 140"):
            arm.step(X0)
        assert not arm.connected
        assert "Check on the pendant" in str(arm._failed)
    assert server.commands.count("doPTPinJS") == len(server.moves) == 2  # nothing moved after it


def test_a_slow_server_at_connection_is_told_apart_from_a_used_up_one(sim):
    with fake(sim, delay=2.0) as server:
        with pytest.raises(ArmTimeout, match="later than the client waits") as caught:
            make_arm(server, reply_timeout=1.0)
        assert "used it up" not in str(caught.value)
    assert server.commands.count("jRelVel_0.1_") == 1


def test_delay_longer_than_the_reply_timeout_is_a_timeout(sim):
    with fake(sim) as server:
        arm = make_arm(server, reply_timeout=0.2)
        server.faults.delay = 0.5
        with pytest.raises(ArmTimeout, match="restart the server application"):
            arm.read_joints()
        assert not arm.connected


def test_a_dropped_link_is_a_clean_error_and_there_is_no_reconnection_until_a_restart(sim):
    with fake(sim) as server:
        arm = make_arm(server, between_rollouts="return")  # the way back is part of the test
        arm.reset()
        arm.step(X0 + 1.0)
        server.faults.drop_after = len(server.commands) + 2  # during the next move
        restart = r"restart the server application \(MatlabToolboxServer\) on the pendant"
        with pytest.raises(ArmConnectionError, match=restart):
            arm.step(X0 + 2.0)
        assert not arm.connected
        with pytest.raises(ArmConnectionError, match="not connected"):
            arm.step(X0 + 1.0)
        with pytest.raises(ArmTimeout, match="does not answer"):
            arm.connect()  # the session is used up
        server.restart()
        arm.connect()  # after the restart: the arm is where it was last commanded
        np.testing.assert_allclose(arm.reset(), X0, atol=1e-3)
        arm.close()
        arm.close()  # idempotent
    assert server.connections == 2


def test_silent_controller_is_a_timeout(sim):
    with fake(sim) as server:
        arm = make_arm(server, reply_timeout=0.3)
        arm.reset()
        server.faults.silent_after = len(server.commands)
        with pytest.raises(ArmTimeout):
            arm.step(X0 + 1.0)
        assert not arm.connected
        # nothing after the unanswered command but a question where the arm is, and the
        # client's 'end' as it closes the link
        wait_for(lambda: server.commands[-1] == "end", "the client's end")
        assert server.commands[-3:] == [server.commands[-3], "getJointsPositions", "end"]
        assert server.commands[-3].startswith("jp_")


def test_move_that_never_ends_is_a_timeout(sim):
    with fake(sim) as server:
        arm = make_arm(server, move_slack=0.2)
        arm.reset()
        server.faults.hang_moves = True
        with pytest.raises(ArmTimeout, match=r"end of the move.*may still be moving"):
            arm.step(X0 + 1.0)
        assert not arm.connected


def test_no_server_is_a_connection_error():
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with pytest.raises(ArmConnectionError, match="Is the server application running"):
        KstArm("127.0.0.1", port, target=TARGET, x0=X0, envelope=envelope(), connect_timeout=0.3)


@pytest.mark.parametrize(
    "reply",
    [b"1.0_2.0_oops_\n", b"1E308_0_0_0_0_0_0_\n", b"done\n", b"0.1_0.2_0.3_\n", b"\xff\xfe\n"],
)
def test_a_bad_joints_reply_is_a_protocol_error_and_closes_the_link(reply):
    a, b = socket.socketpair()
    arm = KstArm("127.0.0.1", 1, target=TARGET, x0=X0, envelope=envelope(), connect=False, **FAST)
    arm._sock, arm._reader = a, LineReader(a)  # a hand-made controller on the other end
    b.sendall(reply)
    with pytest.raises(ArmProtocolError, match="restart the server application"):
        arm.read_joints()
    assert not arm.connected
    b.settimeout(1.0)
    received = b""
    while chunk := b.recv(1024):
        received += chunk
    assert received.endswith(b"end\n")  # closed cleanly: the application is told to end
    b.close()


def test_errors_are_typed():
    for kind in (ArmConnectionError, ArmTimeout, ArmProtocolError, ArmStartMismatch, ArmNak):
        assert issubclass(kind, ArmError)
    assert issubclass(ArmTimeout, TimeoutError) and issubclass(ArmConnectionError, ConnectionError)


def test_dry_run_helpers(sim):
    with fake(sim) as server:
        arm = make_arm(server)
        sent = len(server.commands)
        command, lines = arm.wire_command(X0 + 100.0)  # clipped at max_step 75
        assert lines[0].startswith("jp_") and lines[1] == "doPTPinJS"
        assert np.all(command <= X0 + 75.0 + 1e-9)
        assert arm.predicted_move_time(command) == pytest.approx(75.0 / (75.0 * 0.1), rel=1e-3)
        assert len(server.commands) == sent
        arm.close()


# ------------------------------------------------------------------ a client like the public ones


class PublicStyleClient:
    """A client written the way the public KST clients are: one ``recv(1024)`` per reply, no
    framing of its own, joint targets with 4 decimals, an extra empty line after ``jp_``."""

    def __init__(self, port):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)

    def _reply(self):
        return self.sock.recv(1024).decode("ascii")

    def send(self, text):
        self.sock.send(text.encode("ascii"))

    def set_relative_velocity(self, value):
        self.send(f"jRelVel_{value}_\n")
        return self._reply()

    def joints(self):
        self.send("getJointsPositions\n")
        return [float(v) for v in self._reply().split("_")[:7]]

    def eef(self):
        self.send("Eef_pos\n")
        return [float(v) for v in self._reply().split("_")[:6]]

    def move(self, radians):
        self.send("jp_" + "".join(f"{v:.4f}_" for v in radians) + "\n")
        self.send("\n")
        first = self._reply()
        self.send("doPTPinJS\n")
        return first, self._reply(), self._reply()

    def end(self):
        self.send("end\n")
        self.sock.close()


def test_a_client_written_like_the_public_ones_works_against_the_fake(sim):
    # slow enough that the move's end never shares a recv with its acknowledgement, as on an arm
    with fake(sim, time_scale=0.05) as server:
        client = PublicStyleClient(server.port)
        assert client.set_relative_velocity(0.2) == "done\n"
        start = np.array(client.joints())
        np.testing.assert_allclose(np.degrees(start), X0, atol=1e-9)
        goal = np.radians(X0 + np.array([5.0, 10.0, 0.0, -15.0, 0.0, 10.0, 0.0]))
        assert client.move(goal) == ("done\n", "done\n", "done\n")
        reached = np.array(client.joints())
        pose = client.eef()
        client.end()
        wait_for(lambda: server.state == "ended", "'end' ends the application")
    wire = np.array([float(f"{v:.4f}") for v in goal])
    np.testing.assert_array_equal(server.moves[-1][1], np.degrees(wire))  # what the server parsed
    np.testing.assert_allclose(reached, wire, atol=1e-4)  # the physics settles there
    np.testing.assert_allclose(pose[:3], sim.flange_position(np.degrees(reached)), atol=1e-6)
    assert server.errors == [] and server.commands[-1] == "end"
