"""Tests of the real-arm layer: the KST framing and encoding, ``KstArm`` against the
``FakeKstServer`` on loopback (physics-mode MuJoCo iiwa), fault injection and the envelope.

Units: degrees, mm. Every test uses short timeouts so a fault can never hang the suite.
"""

import socket
import threading
import time

import numpy as np
import pytest

import ilqg_rs
from ilqg_rs.arm import (
    ArmConnectionError,
    ArmError,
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
FAST = dict(connect_timeout=2.0, reply_timeout=1.0, move_timeout=2.0)


def physics_env(x0=X0):
    return IiwaPositioning(TARGET, x0=x0, mode="physics", tcp_offset=R_TCP_OFFSET, n_threads=1)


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


def make_arm(server, env_=None, **options):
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
    with pytest.raises(ValueError):
        kst.encode_relative_velocity(1.5)
    np.testing.assert_array_equal(kst.parse_fields("1.0_-2.5E-5_3_", 3), [1.0, -2.5e-5, 3.0])
    np.testing.assert_array_equal(kst.parse_fields("1.0_2.0", 2), [1.0, 2.0])
    for bad in ("1.0_2.0_", "done", "1.0_nan_3.0_", ""):
        with pytest.raises(ArmProtocolError):
            kst.parse_fields(bad, 3)
    values = np.array([0.3, -1.2, 2.0, 0.0, 0.7, -2.9, 1e-7])
    assert kst.parse_fields(kst.format_fields(values), 7).tolist() == values.tolist()  # exact


def test_abc_round_trip():
    rng = np.random.default_rng(0)
    for a, b, c in rng.uniform(-1.5, 1.5, size=(20, 3)):
        rot = kst.abc_to_matrix(a, b, c)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(kst.matrix_to_abc(rot), (a, b, c), atol=1e-12)


# ------------------------------------------------------------------ the client on the fake


def test_readings_match_the_model(sim):
    for frame in ("flange", "tcp"):
        with FakeKstServer(sim, eef_frame=frame) as server, make_arm(server, eef_frame=frame) as arm:
            x = arm.reset()
            np.testing.assert_array_equal(x, X0)
            assert server.relative_velocity == 0.1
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


def test_learning_over_loopback_reaches_0_1_mm(sim):
    env_ = envelope()
    with FakeKstServer(sim) as server, make_arm(server, envelope=env_) as arm:
        learner = ilqg_rs.Learner(arm.x0, cost_model="task", targets=arm.target_points, seed=1, envelope=env_)
        history = ilqg_rs.learn(arm, learner, tolerance=0.1, max_iterations=20, progress=False)
    assert history.converged, history
    assert history.final_distance < 0.1
    assert_moves_inside(server, env_)
    # the physics model agrees that the last commanded pose is there
    assert sim.distance(server.joints) < 0.1


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4))
def test_learning_over_loopback_seeds(sim, seed):
    env_ = envelope()
    with FakeKstServer(sim, split=7, split_pause=0.0) as server, make_arm(server, envelope=env_) as arm:
        learner = ilqg_rs.Learner(arm.x0, cost_model="task", targets=arm.target_points, seed=seed, envelope=env_)
        history = ilqg_rs.learn(arm, learner, tolerance=1.0, max_iterations=20, progress=False)
    assert history.converged, history
    assert_moves_inside(server, env_)


def test_start_mismatch_refuses_to_move():
    other = physics_env(x0=X0 + np.array([0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0]))
    with FakeKstServer(other) as server, pytest.raises(ArmStartMismatch, match="joint 4"):
        make_arm(server)
    assert not any(c.startswith(("jp_", "doPTP")) for c in server.commands)
    assert server.commands[-1] == "end"
    other.close()


def test_within_start_tolerance_is_accepted():
    near = physics_env(x0=X0 + 0.05)
    with FakeKstServer(near) as server, make_arm(server, start_tolerance=0.1) as arm:
        np.testing.assert_array_equal(arm.reset(), X0)  # exact_start: the learner's x0
        np.testing.assert_allclose(arm.measured_start, X0, atol=1e-3)
    near.close()


def test_clipping_before_sending(sim):
    env_ = envelope(max_step=5.0, max_distance=8.0)
    with FakeKstServer(sim) as server, make_arm(server, envelope=env_) as arm:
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
    with FakeKstServer(sim) as server, make_arm(server, envelope=env_) as arm:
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
    with FakeKstServer(sim) as server, make_arm(server, envelope=env_) as arm:
        arm.reset()
        for _ in range(3):
            arm.step(arm.read_joints() + 5.0)
    assert_moves_inside(server, env_)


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
    "faults",
    [dict(split=3), dict(split=1, split_pause=0.0), dict(coalesce=True), dict(delay=0.05), dict(move_time=0.2)],
)
def test_survivable_faults(faults):
    reference_env, faulty_env = physics_env(), physics_env()
    with FakeKstServer(reference_env) as server:
        reference = run_steps(server)
    with FakeKstServer(faulty_env, **faults) as server:
        observed = run_steps(server)
    for a, b in zip(reference, observed, strict=True):
        np.testing.assert_array_equal(a, b)
    reference_env.close()
    faulty_env.close()


def test_delay_longer_than_the_reply_timeout_is_a_timeout(sim):
    with FakeKstServer(sim) as server:
        arm = make_arm(server, reply_timeout=0.2)
        server.faults.delay = 0.5
        with pytest.raises(ArmTimeout):
            arm.read_joints()
        assert not arm.connected


def test_dropped_link_is_a_clean_error(sim):
    with FakeKstServer(sim) as server:
        arm = make_arm(server)
        arm.reset()
        server.faults.drop_after = len(server.commands) + 1  # answers jp_, then hangs up
        with pytest.raises(ArmConnectionError):
            arm.step(X0 + 1.0)
        assert not arm.connected
        with pytest.raises(ArmConnectionError, match="not connected"):
            arm.step(X0 + 1.0)
        arm.close()  # idempotent


def test_dropped_link_then_reconnect(sim):
    with FakeKstServer(sim) as server:
        arm = make_arm(server, reconnect=1)
        arm.reset()
        arm.step(X0 + 1.0)
        server.faults.drop_after = len(server.commands) + 2  # during the next move
        with pytest.raises(ArmConnectionError):
            arm.step(X0 + 2.0)
        x = arm.reset()  # reconnects: the arm is where it was last commanded
        np.testing.assert_array_equal(x, X0)
        assert arm.reconnections == 1 and server.connections == 2
        arm.step(X0 + 1.0)
        server.drop()
        with pytest.raises(ArmConnectionError):
            arm.step(X0 + 2.0)
        with pytest.raises(ArmConnectionError):
            arm.reset()  # no reconnection left
        arm.close()


def test_silent_controller_is_a_timeout(sim):
    with FakeKstServer(sim) as server:
        arm = make_arm(server, reply_timeout=0.3)
        arm.reset()
        server.faults.silent_after = len(server.commands)
        with pytest.raises(ArmTimeout):
            arm.step(X0 + 1.0)
        assert not arm.connected
        assert server.commands[-1].startswith("jp_")  # nothing after the unanswered command


def test_move_that_never_ends_is_a_timeout(sim):
    with FakeKstServer(sim) as server:
        arm = make_arm(server, move_timeout=0.3)
        arm.reset()
        server.faults.hang_moves = True
        with pytest.raises(ArmTimeout, match="end of the move"):
            arm.step(X0 + 1.0)
        assert not arm.connected


def test_no_server_is_a_connection_error():
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with pytest.raises(ArmConnectionError):
        KstArm("127.0.0.1", port, target=TARGET, x0=X0, envelope=envelope(), connect_timeout=0.3)


def test_garbage_reply_is_a_protocol_error(sim):
    a, b = socket.socketpair()
    arm = KstArm("127.0.0.1", 1, target=TARGET, x0=X0, envelope=envelope(), connect=False, **FAST)
    arm._sock, arm._reader = a, LineReader(a)  # a hand-made controller on the other end
    b.sendall(b"1.0_2.0_oops_\n")
    with pytest.raises(ArmProtocolError):
        arm.read_joints()
    assert not arm.connected
    b.close()


def test_errors_are_typed():
    for kind in (ArmConnectionError, ArmTimeout, ArmProtocolError, ArmStartMismatch):
        assert issubclass(kind, ArmError)
    assert issubclass(ArmTimeout, TimeoutError) and issubclass(ArmConnectionError, ConnectionError)


def test_dry_run_helpers(sim):
    with FakeKstServer(sim) as server:
        arm = make_arm(server)
        sent = len(server.commands)
        command, lines = arm.wire_command(X0 + 100.0)  # clipped at max_step 75
        assert lines[0].startswith("jp_") and lines[1] == "doPTPinJS"
        assert np.all(command <= X0 + 75.0 + 1e-9)
        assert len(server.commands) == sent
        arm.close()
