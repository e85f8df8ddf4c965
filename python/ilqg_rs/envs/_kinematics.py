"""Forward kinematics of a serial hinge chain of a MuJoCo model, in NumPy (vectorised over poses),
and the geometry of the tool in the flange frame."""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from ilqg_rs.envs._checks import _finite_array


def _cross_matrices(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cross-product matrix ``W`` of the unit ``axis`` (3,) and ``W @ W``: a turn by
    ``angle`` about the axis is Rodrigues' ``I + sin W + (1 - cos) W^2`` (computed once per
    joint)."""
    wx = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return wx, wx @ wx


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


class _Chain:
    """Serial hinge chain from the base frame to a site, evaluated in NumPy (SI units).

    Reproduces MuJoCo's ``mj_kinematics`` for the chain: each body is placed by its fixed
    offset from its parent, then turned about its hinge's anchor by ``q - qpos0``.
    """

    def __init__(self, model: mujoco.MjModel, joint_ids: Sequence[int], site_id: int):
        index_of = {int(j): i for i, j in enumerate(joint_ids)}
        path = []
        body = int(model.site_bodyid[site_id])
        while body != 0:
            path.append(body)
            body = int(model.body_parentid[body])
        path.reverse()
        first = next((i for i, b in enumerate(path) if any(int(model.jnt_bodyid[j]) == b for j in joint_ids)), None)
        if first is None:
            raise ValueError("joint_names: none of the joints is on the path to the site")
        # One step per hinge: move by ``rot @ offset``, then turn by ``A + sin B + (1 - cos) C``
        # (Rodrigues' formula with the fixed rotation before the hinge multiplied in); each
        # body's fixed offset and the hinges' anchors are folded into the offsets, so a pose
        # costs a third of the NumPy calls of walking the bodies one by one.
        t, r = np.zeros(3), np.eye(3)  # the fixed transform pending since the last hinge
        offsets, turn_parts, joint_index, joint_zero = [], [], [], []
        found = set()
        for b in path[first:]:
            t, r = t + r @ model.body_pos[b], r @ _quat_to_mat(model.body_quat[b])
            for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
                if j not in index_of:
                    raise ValueError(f"joint_names: joint {name!r} moves the site but is not listed")
                if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                    raise ValueError(f"joint_names: joint {name!r} is not a hinge")
                anchor = model.jnt_pos[j].copy()
                wx, wx2 = _cross_matrices(model.jnt_axis[j].copy())
                offsets.append(t + r @ anchor)
                turn_parts.append((r, r @ wx, r @ wx2))
                joint_index.append(index_of[j])
                joint_zero.append(float(model.qpos0[model.jnt_qposadr[j]]))
                t, r = -anchor, np.eye(3)
                found.add(j)
        missing = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joint_ids if j not in found]
        if missing:
            raise ValueError(f"joint_names: {missing} do not move the site")
        # The body at `first` has a listed hinge, so there is at least one step.
        self._offsets = offsets
        self._turn_parts = tuple(np.array([parts[k] for parts in turn_parts]) for k in range(3))
        self._joint_index = np.array(joint_index, dtype=np.intp)
        self._joint_zero = np.array(joint_zero)
        self._last = (t + r @ model.site_pos[site_id], r @ _quat_to_mat(model.site_quat[site_id]))

    def pose(self, q: np.ndarray):
        """Site pose in the base frame for joint angles ``q`` (..., n) radians.

        Returns ``(position (..., 3) metres, rotation (..., 3, 3))``.
        """
        angles = q[..., self._joint_index] - self._joint_zero
        a, b, c = self._turn_parts
        # Every hinge's turn at once, (..., hinges, 3, 3).
        turns = a + np.sin(angles)[..., None, None] * b + (1.0 - np.cos(angles))[..., None, None] * c
        pos, rot = self._offsets[0] + np.zeros((*q.shape[:-1], 3)), turns[..., 0, :, :]
        for k in range(1, len(self._offsets)):
            pos = pos + rot @ self._offsets[k]
            rot = rot @ turns[..., k, :, :]
        offset, last = self._last
        return pos + rot @ offset, rot @ last


def tool_geometry(
    target: np.ndarray, tcp_offset, tool_points, target_points
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The checked tool: ``(tcp (3,), tool points (P, 3), target points (P, 3))`` mm.

    ``tcp_offset`` is the TCP in the flange frame (a float along the flange z axis, or (3,));
    ``tool_points`` (P, 3) in the flange frame default to the TCP alone; ``target_points``
    (P, 3) in the base frame default to ``target`` (3,) for one tool point and are required
    for several. A bad one is a ``ValueError`` naming it.
    """
    if np.ndim(tcp_offset) == 0:
        tcp = np.array([0.0, 0.0, 1.0]) * _finite_array("tcp_offset", tcp_offset, ())
    else:
        tcp = _finite_array("tcp_offset", tcp_offset, (3,))
    offsets = tcp[None].copy() if tool_points is None else _finite_array("tool_points", tool_points, (None, 3))
    n_points = offsets.shape[0]
    if n_points == 0:
        raise ValueError("tool_points: expected shape (P, 3) with P >= 1, got (0, 3)")
    if target_points is None:
        if n_points > 1:
            raise ValueError(f"target_points: required with {n_points} tool_points (expected shape ({n_points}, 3))")
        return tcp, offsets, target[None].copy()
    return tcp, offsets, _finite_array("target_points", target_points, (n_points, 3))
