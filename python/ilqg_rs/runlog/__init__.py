"""An append-only run log: a learning run that loses nothing when the process or the link dies.

Every completed rollout is appended as it ends, and the learner's whole state after each
update, as one JSON document per line, flushed and synced to disk. ``ilqg_rs.learn(env,
learner, log=path)`` writes it and, when ``path`` already holds a run, resumes from it: the
learner takes its last logged state, the completed iterations become the history's rows, and
the rollouts of the iteration in progress are reused, not repeated (the noise of a batch comes
from the learner's seeded stream, so the remaining rollouts get the same noise as before).

A log resumes only the run that wrote it. Its first record holds the environment's identity
(:func:`environment_identity`: target, target points, mode, model file digest, ``x0``, tool
offsets, ...), the run's settings (``v``, ``alpha``, horizon, batch size, seed, ...) and the
learner's configuration; a call whose environment, settings or learner differ in anything is
refused before any rollout or move, with a ``ValueError`` naming what differs.

Records (``kind``):

* ``start``: the format version, the environment's identity, the run's settings, the learner's
  initial state, the start distance;
* ``rollout``: ``phase`` (``"batch"``, ``"candidate"``, ``"secant"``, ``"evaluation"`` or
  ``"confirmation"``), ``iteration``, ``index``, and the rollout's ``states (T+1, n)``,
  ``actions (T, m)``, ``distances (T+1,)``, ``tool_points (T+1, P, 3)`` or null,
  ``motion_time`` (its seconds of motion, counted again when a resumed run reuses it) or null;
* ``told``: the learner's state after ``tell`` (line search candidates pending);
* ``update``: the learner's state after the iteration and the history row;
* ``arm``: a note from an arm's client (where the arm stopped when its link failed); resuming
  skips it.

Every record is checked when the log is read (its fields, their shapes, the order of the
iterations, no rollout twice): anything else is a ``ValueError`` naming the line. A torn last
line (the process died, or the disk filled, while writing it) is ignored when reading and
removed when a run opens the log to write (with a :class:`RunLogRepaired` warning). A run holds
an advisory lock on the log while it writes (``flock``, on POSIX systems): a second run on the
same log fails at once with :class:`RunLogLocked`.

Its rooms: :mod:`~ilqg_rs.runlog.records` (the records, their checksums and checks, the
environment's identity) and :mod:`~ilqg_rs.runlog.file` (:class:`RunLog`: the file, its lock,
what it holds). The side of ``learn`` that writes and replays the log is
:class:`ilqg_rs.loop.Recorder`.
"""

from ilqg_rs.runlog.file import RunLog, RunLogLocked, RunLogRepaired, check_log
from ilqg_rs.runlog.records import FORMAT_VERSION, environment_identity

__all__ = [
    "FORMAT_VERSION",
    "RunLog",
    "RunLogLocked",
    "RunLogRepaired",
    "check_log",
    "environment_identity",
]
