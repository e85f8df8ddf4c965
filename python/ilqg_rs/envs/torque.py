"""The bundled iiwa driven by joint torques: a dynamic positioning task.

``IiwaPositioning(..., mode="torque")`` (or ``IiwaTorque(...)``) gives it. The state is the 7
joint angles (degrees) and their 7 velocities (degrees per second), ``n = 14``; the action is
the 7 joint torques (N·m) added to the model's gravity compensation, held for ``step_time``
seconds each; a rollout is ``T`` such steps from rest at ``x0``. The distance is the tool
point's at the state it is measured in; ``learn`` judges the one at the end of the horizon.

Safety as on the arm: the torques are KUKA's maximum torques at most (the actions' bounds, as
``joint_limits``, and the model's ``forcerange``: a torque beyond them is clipped, and the
clipped one is what the rollouts report), the joints stop at their limits (the model's joint
ranges), the simulation checks every state it reports, and a learner's ``SafetyEnvelope`` of
torques (a box, ``SafetyEnvelope(low, high)``) bounds every torque its controllers command.
"""

from __future__ import annotations

import numbers
import os
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from ilqg_rs.envs._checks import _finite_array
from ilqg_rs.envs._servos import joint_actuators
from ilqg_rs.envs.iiwa import _SITUATIONS, IiwaPositioning
from ilqg_rs.envs.rollouts import Rollouts, controller_horizon

__all__ = ["IIWA_MAX_TORQUE", "IiwaTorque"]

#: KUKA's maximum joint torques of the LBR iiwa 14 R820, N·m.
IIWA_MAX_TORQUE = np.array([320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0])
IIWA_MAX_TORQUE.setflags(write=False)


class IiwaTorque:
    """Cartesian positioning of the bundled iiwa through its joint torques.

    Args:
        target: (3,) mm, the tool point's target in the base frame.
        x0: (n,) degrees, the joints at rest at the start (default 0; n = 7 for the iiwa).
        tcp_offset: the tool point in the flange frame, mm (a length along the flange z
            axis, or (3,)).
        step_time: seconds each action is held (a multiple of the model's 2 ms time step).
        arrival_weight: seconds; 0 (default) judges the position only. Above 0, a second tool
            point ``p + arrival_weight * v`` (``v`` the tool point's velocity, mm/s) targets
            the same target, so that the task model's cost asks the arm to arrive and stay;
            the distance stays the position's.
        model_path: an MJCF of an arm with one position servo per joint and its torque limits
            as the servos' ``forcerange`` (the bundled ``iiwa14.xml`` by default): the servos
            are turned into torque motors.
        joint_names, site: the arm's joints and the site its tool hangs from, as for
            :class:`IiwaPositioning` (default the iiwa's seven joints and ``"flange"``).
        n_threads: simulation threads of a batch of rollouts (default: all cores).

    Raises:
        ValueError: a bad argument, named.
    """

    #: The action is a torque, not the next state: commanding ``x0`` does not hold the arm.
    action_is_next_state = False
    #: Noise-free simulation: a rollout measured twice gives the same numbers.
    exact_measurements = True
    mode = "torque"

    def __init__(
        self,
        target,
        x0=None,
        tcp_offset: float | Sequence[float] = 0.0,
        step_time: float = 0.05,
        arrival_weight: float = 0.0,
        model_path: str | os.PathLike | None = None,
        joint_names: Sequence[str] | None = None,
        site: str | None = None,
        n_threads: int | None = None,
    ):
        # The kinematics, the tool and the targets are the position-commanded task's.
        self.kinematics: IiwaPositioning = IiwaPositioning(
            target, x0=x0, tcp_offset=tcp_offset, model_path=model_path, joint_names=joint_names, site=site
        )
        self.model = mujoco.MjModel.from_xml_path(str(self.kinematics.model_path))
        names = self.kinematics.joint_names
        joint_ids = np.array([mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name) for name in names])
        self._actuators = joint_actuators(self.model, joint_ids, names)
        n = len(names)
        # The position servos become motors: ctrl is the torque, within the servo's forcerange.
        limits = self.model.actuator_forcerange[self._actuators].copy()
        if not np.all(self.model.actuator_forcelimited[self._actuators]):
            raise ValueError("model_path: torque mode needs a forcerange (the maximum torque) on every servo")
        self.model.actuator_gainprm[self._actuators, :] = 0.0
        self.model.actuator_gainprm[self._actuators, 0] = 1.0
        self.model.actuator_biasprm[self._actuators, :] = 0.0
        self.model.actuator_ctrlrange[self._actuators] = limits
        self.model.actuator_ctrllimited[self._actuators] = 1

        timestep = self.model.opt.timestep
        if not (isinstance(step_time, numbers.Real) and np.isfinite(step_time) and step_time > 0):
            raise ValueError(f"step_time: expected a positive number of seconds, got {step_time!r}")
        substeps = round(step_time / timestep)
        if substeps < 1 or not np.isclose(substeps * timestep, step_time):
            raise ValueError(f"step_time: expected a multiple of the model's time step {timestep} s, got {step_time}")
        if not (isinstance(arrival_weight, numbers.Real) and np.isfinite(arrival_weight) and arrival_weight >= 0):
            raise ValueError(f"arrival_weight: expected a number of seconds >= 0, got {arrival_weight!r}")
        if n_threads is not None and (not isinstance(n_threads, numbers.Integral) or n_threads < 1):
            raise ValueError(f"n_threads: expected a positive integer, got {n_threads!r}")
        self.step_time: float = float(step_time)
        self.arrival_weight: float = float(arrival_weight)
        self._substeps: int = substeps
        self.n_joints: int = n
        self.state_dim: int = 2 * n
        self.action_dim: int = n
        #: (n, 2) N·m, the torques' bounds (the environment protocol's name for the actions').
        self.joint_limits: np.ndarray = limits
        #: (n, 2) degrees, the joints' range (hard stops in the simulation).
        self.angle_limits: np.ndarray = self.kinematics.joint_limits.copy()
        self.target: np.ndarray = self.kinematics.target
        self.x0: np.ndarray = np.concatenate([self.kinematics.x0, np.zeros(n)])
        points = self.kinematics.target_points
        self.target_points: np.ndarray = np.concatenate([points, points]) if self.arrival_weight > 0 else points
        self._qpos: np.ndarray = self.model.jnt_qposadr[joint_ids]
        self._qvel: np.ndarray = self.model.jnt_dofadr[joint_ids]
        self._spec: Any = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._data: Any = mujoco.MjData(self.model)
        threads = int(n_threads) if n_threads is not None else (os.cpu_count() or 1)
        self._pool: Any = mj_rollout.Rollout(nthread=threads if threads > 1 else 0)  # 0: this thread
        self._datas: list[Any] = [mujoco.MjData(self.model) for _ in range(threads)]
        # Where the angles and velocities sit in a full physics state (time, qpos, qvel, ...).
        start = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_TIME)
        self._q_in_state: np.ndarray = start + self._qpos
        self._qdot_in_state: np.ndarray = start + self.model.nq + self._qvel
        self._state: np.ndarray = self._rest(self.x0)

    @classmethod
    def situation(cls, name: str, **options) -> IiwaTorque:
        """The paper's situation ``"S"`` or ``"R"`` (their start, target and tool), in torques."""
        if name not in _SITUATIONS:
            raise ValueError(f"name: expected one of {sorted(_SITUATIONS)}, got {name!r}")
        return cls(**{**_SITUATIONS[name], **options})

    # -------------------------------------------------------------- the environment protocol

    def reset(self) -> np.ndarray:
        """The arm at rest at ``x0``; returns ``x0`` (angles and zero velocities)."""
        self._state = self._rest(self.x0)
        return self.x0.copy()

    def step(self, u) -> np.ndarray:
        """Holds the torques ``u`` (n,) N·m (clipped to their bounds) for ``step_time``;
        returns the state reached."""
        u = _finite_array("u", u, (self.action_dim,))
        states = self._advance(self._state[None], np.clip(u, self.joint_limits[:, 0], self.joint_limits[:, 1])[None])
        self._state = states[0]
        return self._measure(self._state[None])[0]

    def distance(self, x) -> float:
        """Distance (mm) of the tool point to the target at the state ``x`` (2n,)."""
        x = _finite_array("x", x, (self.state_dim,))
        return float(self.kinematics.distances(x[: self.n_joints]))

    def distances(self, states) -> np.ndarray:
        """Distances (mm) of the tool point at ``states`` (..., 14)."""
        states = _finite_array("states", states, (..., self.state_dim))
        return self.kinematics.distances(states[..., : self.n_joints])

    def tool_points(self, x) -> np.ndarray:
        """The tool point (1, 3) mm at the state ``x``; with ``arrival_weight``, also the
        point it would reach in ``arrival_weight`` seconds at its velocity, (2, 3)."""
        return self.tool_points_batch(_finite_array("x", x, (self.state_dim,)))

    def tool_points_batch(self, states) -> np.ndarray:
        """:meth:`tool_points` of ``states`` (..., 14): (..., P, 3) mm."""
        states = _finite_array("states", states, (..., self.state_dim))
        q, qdot = states[..., : self.n_joints], states[..., self.n_joints :]
        here = self.kinematics.tool_points_batch(q)
        if self.arrival_weight == 0:
            return here
        # The tool point's velocity by a central difference along the joints' velocity.
        h = 1e-4  # seconds: within float64's reach for mm, degrees and degrees per second
        ahead = self.kinematics.tool_points_batch(q + h * qdot)
        behind = self.kinematics.tool_points_batch(q - h * qdot)
        velocity = (ahead - behind) / (2 * h)
        return np.concatenate([here, here + self.arrival_weight * velocity], axis=-2)

    def rollouts(self, controller, noise) -> Rollouts:
        """``N`` rollouts of ``controller`` from rest at ``x0`` with ``noise`` (N, T, 7),
        simulated together (MuJoCo's threads); the actions are the torques applied (clipped
        to their bounds)."""
        m = self.action_dim
        horizon, _ = controller_horizon(controller, self.state_dim, m)
        noise = _finite_array("noise", noise, (None, horizon, m))
        batch = noise.shape[0]
        if batch < 1:
            raise ValueError(f"noise: expected shape (N, {horizon}, {m}) with N >= 1, got {noise.shape}")
        sim = np.repeat(self._rest(self.x0)[None], batch, axis=0)
        states = np.empty((batch, horizon + 1, self.state_dim))
        actions = np.empty((batch, horizon, m))
        states[:, 0] = self.x0
        low, high = self.joint_limits[:, 0], self.joint_limits[:, 1]
        for t in range(horizon):
            actions[:, t] = np.clip(controller.act(t, states[:, t], noise[:, t]), low, high)
            sim = self._advance(sim, actions[:, t])
            states[:, t + 1] = self._measure(sim)
        distances, points = self.distances(states), self.tool_points_batch(states)
        # Exact measurements: the truth is what is reported; the motion is T steps each.
        return Rollouts(
            states=states,
            actions=actions,
            distances=distances,
            tool_points=points,
            true_states=states,
            true_tool_points=points,
            true_distances=distances,
            durations=np.full(batch, horizon * self.step_time),
        )

    def identity(self) -> dict[str, Any]:
        """What identifies this task in a run log: the kinematics', the mode and the timing."""
        return {
            **self.kinematics.identity(),
            "mode": "torque",
            "step_time": self.step_time,
            "arrival_weight": self.arrival_weight,
            "torque_limits": self.joint_limits.tolist(),
        }

    def close(self) -> None:
        """Stop the simulation threads; the environment is unusable after."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __enter__(self) -> IiwaTorque:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"IiwaTorque(target={self.target.tolist()}, x0={self.x0[: self.n_joints].tolist()}, "
            f"step_time={self.step_time}, arrival_weight={self.arrival_weight})"
        )

    # -------------------------------------------------------------- the simulation

    def _rest(self, x: np.ndarray) -> np.ndarray:
        """The full physics state of the arm at the angles and velocities of ``x``."""
        data = self._data
        mujoco.mj_resetData(self.model, data)
        data.qpos[self._qpos] = np.radians(x[: self.n_joints])
        data.qvel[self._qvel] = np.radians(x[self.n_joints :])
        state = np.empty(mujoco.mj_stateSize(self.model, self._spec))
        mujoco.mj_getState(self.model, data, state, self._spec)
        return state

    def _advance(self, sim: np.ndarray, torques: np.ndarray) -> np.ndarray:
        """The full physics states (B, nstate) after holding ``torques`` (B, 7) for a step."""
        ctrl = np.zeros((len(sim), self._substeps, self.model.nu))
        ctrl[:, :, self._actuators] = torques[:, None, :]
        out, _ = self._pool.rollout(self.model, self._datas, sim, ctrl)
        after = out[:, -1]
        if not np.all(np.isfinite(after)):
            raise RuntimeError("the simulation diverged (a state is not finite)")
        return after

    def _measure(self, sim: np.ndarray) -> np.ndarray:
        """The states (B, 2n) of full physics states (B, nstate): degrees and degrees/s."""
        return np.degrees(np.concatenate([sim[:, self._q_in_state], sim[:, self._qdot_in_state]], axis=1))
