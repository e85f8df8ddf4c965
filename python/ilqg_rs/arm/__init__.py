"""The real arm: a KUKA LBR iiwa behind the KUKA Sunrise Toolbox (KST) TCP server.

* :class:`KstArm`: our own KST client, an ``ilqg_rs`` environment (``ilqg_rs.learn(arm,
  learner)``), every command through a safety envelope; ``with KstArm(...) as arm:``.
* :class:`FakeKstServer`: a local KST server backed by the MuJoCo physics model, as strict as
  the real one (one session per start, ``nak``, move timing, the command-slot race), with
  fault injection, for tests and dry runs.
* :mod:`.protocol`: the command words, the server's rules, the framing and the errors
  (:class:`ArmError`, :class:`ArmConnectionError`, :class:`ArmTimeout`,
  :class:`ArmProtocolError`, :class:`ArmNak`, :class:`ArmStartMismatch`).

Units: joint angles in degrees (radians only on the wire), positions in mm, base frame.
"""

from ilqg_rs.arm.client import KstArm
from ilqg_rs.arm.fake import FakeKstServer, Faults
from ilqg_rs.arm.protocol import (
    DEFAULT_PORT,
    RESTART_ADVICE,
    ArmConnectionError,
    ArmError,
    ArmNak,
    ArmProtocolError,
    ArmStartMismatch,
    ArmTimeout,
    LineReader,
)

__all__ = [
    "DEFAULT_PORT",
    "RESTART_ADVICE",
    "ArmConnectionError",
    "ArmError",
    "ArmNak",
    "ArmProtocolError",
    "ArmStartMismatch",
    "ArmTimeout",
    "FakeKstServer",
    "Faults",
    "KstArm",
    "LineReader",
]
