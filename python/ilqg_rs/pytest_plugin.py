"""pytest fixtures for your own tests with ilqg_rs and MuJoCo (a ``pytest11`` plugin).

Installing ilqg_rs registers this plugin: the fixtures are there in any pytest run, without an
import or a ``conftest.py`` (``-p no:ilqg_rs`` turns them off). Each fixture builds what it gives
when a test asks for it, and closes it after the test; nothing is imported before.

* ``ilqg_iiwa``: the bundled iiwa in kinematic mode, situation S (``IiwaPositioning``);
* ``ilqg_iiwa_physics``: the same arm in physics mode, situation R, one simulation thread;
* ``ilqg_kst_server``: a :class:`ilqg_rs.arm.FakeKstServer` on loopback (127.0.0.1, a free
  port), backed by a physics-mode iiwa at situation R's start (``server.env``);
* ``ilqg_kst_arm``: a connected :class:`ilqg_rs.arm.KstArm` on that server, situation R's
  target and tool, every command through a safety envelope 2° inside the joint limits, at most
  60° per move and 90° from the start;
* ``ilqg_learner``: a task-model :class:`ilqg_rs.Learner` for ``ilqg_iiwa``, seeded;
* ``ilqg_seed``: the seed, ``--ilqg-seed N`` on pytest's command line (default 0).

``examples/test_with_ilqg_rs.py`` is a test file to copy.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

__all__ = ["ilqg_iiwa", "ilqg_iiwa_physics", "ilqg_kst_arm", "ilqg_kst_server", "ilqg_learner", "ilqg_seed"]


def pytest_addoption(parser: Any) -> None:
    group = parser.getgroup("ilqg_rs")
    group.addoption(
        "--ilqg-seed",
        type=int,
        default=0,
        dest="ilqg_seed",
        help="seed of the ilqg_learner fixture (default 0)",
    )
    group.addoption(
        "--ilqg-time-scale",
        type=float,
        default=1.0,
        dest="ilqg_time_scale",
        help="wall-clock seconds per second of the fake KST server's motion (default 1: real time; 0.01 is "
        "a hundred times faster)",
    )


@pytest.fixture
def ilqg_seed(request: Any) -> int:
    """The seed given by ``--ilqg-seed`` (default 0)."""
    return int(request.config.getoption("ilqg_seed"))


@pytest.fixture
def ilqg_iiwa() -> Iterator[Any]:
    """The bundled kinematic iiwa, situation S (degrees, mm)."""
    from ilqg_rs.envs import IiwaPositioning

    with IiwaPositioning.situation("S") as env:
        yield env


@pytest.fixture
def ilqg_iiwa_physics() -> Iterator[Any]:
    """The bundled iiwa in physics mode, situation R, on one simulation thread."""
    from ilqg_rs.envs import IiwaPositioning

    with IiwaPositioning.situation("R", mode="physics", n_threads=1) as env:
        yield env


@pytest.fixture
def ilqg_kst_server(request: Any) -> Iterator[Any]:
    """A fake KUKA Sunrise Toolbox server on loopback, started; stopped after the test. Its moves
    take the real arm's time (a 60° move about 8 s) times ``--ilqg-time-scale`` (default 1)."""
    from ilqg_rs.arm import FakeKstServer
    from ilqg_rs.envs import IiwaPositioning

    scale = float(request.config.getoption("ilqg_time_scale"))
    with (
        IiwaPositioning.situation("R", mode="physics", n_threads=1) as sim,
        FakeKstServer(sim, time_scale=scale) as server,
    ):
        yield server


@pytest.fixture
def ilqg_kst_arm(ilqg_kst_server: Any) -> Iterator[Any]:
    """Our KST client connected to ``ilqg_kst_server``, with a safety envelope."""
    import numpy as np

    from ilqg_rs._core import SafetyEnvelope
    from ilqg_rs.arm import KstArm
    from ilqg_rs.envs import R_TCP_OFFSET

    sim = ilqg_kst_server.env
    limits = np.asarray(sim.joint_limits, dtype=np.float64)
    envelope = SafetyEnvelope(limits[:, 0] + 2.0, limits[:, 1] - 2.0, max_step=60.0, center=sim.x0, max_distance=90.0)
    arm = KstArm(
        "127.0.0.1",
        ilqg_kst_server.port,
        target=sim.target,
        x0=sim.x0,
        tcp_offset=R_TCP_OFFSET,
        envelope=envelope,
    )
    with arm:
        yield arm


@pytest.fixture
def ilqg_learner(ilqg_iiwa: Any, ilqg_seed: int) -> Any:
    """A task-model learner for ``ilqg_iiwa`` (its start and target), seeded by ``ilqg_seed``."""
    from ilqg_rs.learner import Learner

    return Learner(ilqg_iiwa.x0, cost_model="task", targets=ilqg_iiwa.target_points, seed=ilqg_seed)
