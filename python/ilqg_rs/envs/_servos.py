"""The physics mode's simulation: the arm's position servos on MuJoCo, batches in MuJoCo's C
threads (``mujoco.rollout``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

# Simulated values (steps x state size) stored per call of mujoco.rollout: 8 bytes each.
_VALUES_PER_CALL = 2**21


def joint_actuators(model: mujoco.MjModel, joint_ids: np.ndarray, joint_names: Sequence[str]) -> np.ndarray:
    """The actuator of each joint (ids in ``model``): exactly one, a position servo (ctrl =
    joint angle, gear 1).

    Raises:
        ValueError: a joint has not exactly one actuator, or it is not a position servo
            (naming ``model_path`` and the joint).
    """
    actuators = []
    for j, name in zip(joint_ids, joint_names, strict=True):
        found = [
            a
            for a in range(model.nu)
            if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT and model.actuator_trnid[a, 0] == j
        ]
        if len(found) != 1:
            found_count = len(found)
            raise ValueError(
                f"model_path: joint {name!r} needs exactly one actuator for physics mode, found {found_count}"
            )
        a = found[0]
        kp = model.actuator_gainprm[a, 0]
        servo = (
            model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_AFFINE
            and kp > 0
            and np.isclose(model.actuator_biasprm[a, 1], -kp)
            and model.actuator_gear[a, 0] == 1.0
        )
        if not servo:
            raise ValueError(f"model_path: the actuator of joint {name!r} is not a position servo (ctrl = joint angle)")
        actuators.append(a)
    return np.array(actuators)


class ServoPhysics:
    """The joints of ``model`` driven by their position servos (one per joint, ctrl = joint
    angle): the full physics state of an arm at rest and a batch of simulated moves.

    Args:
        model: the MuJoCo model.
        joint_ids, joint_names: the arm's hinge joints (ids in ``model``) and their names.
        settle_time: seconds simulated after the end of each command ramp.
        n_threads: simulation threads (1: the calling thread).

    Raises:
        ValueError: a joint has not exactly one actuator, or its actuator is not a position
            servo (the message names ``model_path``).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        joint_ids: np.ndarray,
        joint_names: Sequence[str],
        settle_time: float,
        n_threads: int,
    ):
        self.model = model
        self._actuator_ids = joint_actuators(model, joint_ids, joint_names)
        self._qpos_adr = model.jnt_qposadr[joint_ids]
        self._state_spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        # mj_getState lays the state out in the order of the mjtState bits: time, qpos, ...
        self._qpos_offset = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)
        self._settle_steps = max(1, round(settle_time / model.opt.timestep))
        threads = n_threads if n_threads > 1 else 0  # 0: run on the calling thread
        self._pool: Any = mj_rollout.Rollout(nthread=threads)
        self._datas = [mujoco.MjData(model) for _ in range(max(1, threads))]
        self._ctrl0 = mujoco.MjData(model).ctrl.copy()

    def close(self) -> None:
        """Stop the simulation threads; :meth:`move` is unusable after."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def rest_state(self, x_deg: np.ndarray) -> np.ndarray:
        """Full physics state of the arm at rest at ``x_deg`` (servos holding it)."""
        data = mujoco.MjData(self.model)
        data.qpos[self._qpos_adr] = np.radians(x_deg)
        state = np.empty(mujoco.mj_stateSize(self.model, self._state_spec))
        mujoco.mj_getState(self.model, data, state, self._state_spec)
        return state

    def move(self, sim: np.ndarray, start: np.ndarray, command: np.ndarray, speed: np.ndarray):
        """Simulate one move for a batch of arms.

        Args:
            sim: (B, nstate) full physics states.
            start: (B, n) current joint angles, degrees (the ramp's start).
            command: (B, n) commanded joint angles, degrees.
            speed: (n,) degrees per second of each joint's ramp at full speed.

        The servo targets go from ``start`` to ``command`` in a straight line in joint space,
        all joints arriving together at the speed of the slowest, then stay at ``command``
        for the settling time. Each arm is read after its own ramp plus settle time, so an
        arm's result does not depend on the rest of the batch.

        Returns ``(sim (B, nstate), joints (B, n) degrees)`` after the move.
        """
        dt = self.model.opt.timestep
        delta = command - start
        duration = np.max(np.abs(delta) / speed, axis=1)
        # rounded first so that a ramp of exactly k steps is not made k + 1 by float error
        ramp_steps = np.ceil(np.round(duration / dt, 9)).astype(int)
        total_steps = ramp_steps + self._settle_steps
        # the rollout stores every step of every arm: bound that memory by batching the arms
        per_call = max(8 * len(self._datas), _VALUES_PER_CALL // (total_steps.max() * sim.shape[1]))
        final = np.empty_like(sim)
        for lo in range(0, len(sim), per_call):
            rows = slice(lo, lo + per_call)
            steps = np.arange(1, total_steps[rows].max() + 1)
            fraction = np.minimum(1.0, steps / np.maximum(ramp_steps[rows], 1)[:, None])
            targets = start[rows, None, :] + fraction[..., None] * delta[rows, None, :]
            ctrl = np.tile(self._ctrl0, (*targets.shape[:2], 1))
            ctrl[..., self._actuator_ids] = np.radians(targets)
            out, _ = self._pool.rollout(
                self.model, self._datas, sim[rows], ctrl, initial_warmstart=np.zeros((len(ctrl), self.model.nv))
            )
            final[rows] = out[np.arange(len(ctrl)), total_steps[rows] - 1]
        joints = np.degrees(final[:, self._qpos_offset + self._qpos_adr])
        return final, joints
