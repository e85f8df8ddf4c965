"""The command line's session on a real arm (``python -m ilqg_rs arm``): the run log, the
client, the checks before anything moves, the plan shown to the operator, and the run.

Before the first move the session locks the run log (a dry run only reads it) and checks that
it holds nothing but this run, connects and reads the arm's joints, and prints the safety
envelope, the first commands and the next batch's predicted motion time; then it asks for
confirmation and learns, logging every rollout. Whatever happens after connecting, the session
ends the link (``end`` is sent) and releases the log. A failure is a :class:`Stop` with the
command's exit code and a message for the operator.
"""

from __future__ import annotations

import copy
import os
import sys
import warnings
from typing import Any

import numpy as np

from ilqg_rs import _core, console
from ilqg_rs.arm.client import KstArm
from ilqg_rs.arm.protocol import ArmError, ArmStartMismatch
from ilqg_rs.console import EXIT_INTERRUPTED, EXIT_LINK, EXIT_NOT_STARTED, EXIT_START, EXIT_USAGE
from ilqg_rs.history import History
from ilqg_rs.learner import Learner
from ilqg_rs.loop import RunSetup, before_first_batch, prepare, run_prepared
from ilqg_rs.runlog import RunLog, RunLogLocked, environment_identity

__all__ = [
    "ArmSession",
    "Stop",
    "envelope_table",
    "predicted_batch",
]


class Stop(Exception):
    """Ends the command with an exit code and a message for the operator (no traceback)."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


class ArmSession:
    """One ``arm`` command: ``with ArmSession(args) as session: history = session.run()``.

    Args:
        args: the command's parsed arguments (``python -m ilqg_rs arm --help``).
    """

    def __init__(self, args: Any):
        self.args = args
        self.log: RunLog | None = None
        self.arm: KstArm | None = None

    def __enter__(self) -> ArmSession:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Ends the link (``end`` is sent, the socket closed) and releases the run log."""
        arm, log, self.arm, self.log = self.arm, self.log, None, None
        try:
            if arm is not None:
                arm.close()
        finally:
            if log is not None:
                log.close()

    def run(self) -> History | None:
        """The command up to its outcome: the history (None after a dry run), or :class:`Stop`."""
        args = self.args
        # 1. The run log, before anything is connected: locked for the whole session (a dry run
        # only reads it), so a second run on it stops here, before it moves anything.
        log = self.log = open_log(args.log, write=not args.dry_run)
        resuming = bool(log.records)
        finished = _finished(log, args) if resuming else None
        if finished is not None:
            raise Stop(
                EXIT_START,
                f"the run logged in {args.log} is finished: {finished}. There is nothing to resume, and nothing was "
                "connected or moved. Use another --log for a new run (or a larger --max-iterations to go on with "
                "this one)",
            )
        # 2. The client, not connected yet; when resuming, everything but the arm's pose is
        # checked now.
        arm = self.arm = self._client(log.x0, resuming)
        prepared = self._prepare(log.x0) if log.x0 is not None else None
        # 3. Connect and read the joints: nothing moves.
        try:
            joints = arm.connect()
        except ArmStartMismatch as exc:
            raise Stop(EXIT_START, f"{exc}. Nothing moved") from None
        except ArmError as exc:
            raise Stop(EXIT_LINK, f"{exc}. Nothing moved") from None
        if log.x0 is not None:
            _check_resumed_start(args, log, joints, log.x0, arm.start_tolerance)
            x0 = log.x0
        else:
            x0 = joints
            prepared = self._prepare(x0)
        assert prepared is not None
        learner, setup = prepared
        # 4. The plan, and the operator's word.
        self._show_plan(learner, x0, resuming)
        if args.dry_run:
            print("dry run: nothing was moved")
            return None
        if not args.yes:
            answer = input("Type 'yes' to start learning on the arm: ").strip().lower()
            if answer != "yes":
                raise Stop(EXIT_NOT_STARTED, "not started: nothing was moved")
        # 5. Learn, logging every rollout.
        return self._learn(learner, setup)

    def _client(self, logged_x0: np.ndarray | None, resuming: bool) -> KstArm:
        args = self.args
        try:
            return KstArm(
                args.host,
                args.port,
                target=args.target,
                x0=logged_x0,
                tcp_offset=args.tcp_offset,
                relative_velocity=args.relative_velocity,
                override=args.override / 100.0,
                reply_timeout=args.reply_timeout,
                connect_timeout=args.connect_timeout,
                return_to_start=resuming,
                between_rollouts=args.between_rollouts,
                connect=False,
            )
        except ValueError as exc:
            raise Stop(EXIT_USAGE, str(exc)) from None

    def _prepare(self, x0: np.ndarray) -> tuple[Learner, RunSetup]:
        """The run from ``x0``: the envelope around it on the client, the learner prepared as
        ``learn`` prepares it, its log checked."""
        args, arm, log = self.args, self.arm, self.log
        assert arm is not None and log is not None
        limits = arm.joint_limits
        arm.envelope = _core.SafetyEnvelope(
            limits[:, 0] + args.margin,
            limits[:, 1] - args.margin,
            max_step=args.max_step,
            center=x0,
            max_distance=args.max_distance,
        )
        options: dict[str, Any] = {"targets": arm.target_points} if args.cost_model == "task" else {}
        learner = Learner(x0, cost_model=args.cost_model, seed=args.seed, envelope=arm.envelope, **options)
        try:
            setup = prepare(arm, learner, tolerance=args.tolerance, max_iterations=args.max_iterations)
            log.check(environment_identity(arm), setup.settings, learner.__getstate__()["config"])
        except ValueError as exc:
            raise Stop(EXIT_USAGE, str(exc)) from None
        return learner, setup

    def _show_plan(self, learner: Learner, x0: np.ndarray, resuming: bool) -> None:
        """Prints where the arm is, the envelope, the learner, the first commands and the next
        batch's predicted motion time."""
        args, arm, log = self.args, self.arm, self.log
        assert arm is not None and log is not None and arm.envelope is not None
        try:
            distance = arm.distance(arm.measure())
        except ArmError as exc:
            raise Stop(EXIT_LINK, f"{exc}. Nothing moved") from None
        print(
            f"KUKA Sunrise Toolbox server {args.host}:{args.port}; start joints {np.round(x0, 3).tolist()} "
            f"degrees; target {list(args.target)} mm, distance now {distance:.2f} mm"
        )
        learner_now: _core.Learner
        if resuming:
            assert log.last_state is not None
            learner_now = copy.deepcopy(learner)
            learner_now.__setstate__(log.last_state)
            print(
                f"resuming the run logged in {args.log} ({log.completed_iterations} iterations done); the arm "
                "first returns to x0"
            )
        else:
            # What the first batch will be: with sample reuse the start's rollout is one sample.
            learner_now = before_first_batch(arm, learner, x0)
        print("safety envelope (every command is clipped into it before it is sent):")
        print(envelope_table(arm.envelope, x0))
        print(
            f"learner: cost model '{learner.cost_model}', T = {learner.horizon}, N = {learner.n_samples} "
            f"(next batch {learner_now.batch_size}, sample reuse {learner.reuse:g}), "
            f"cov_ini = {learner.cov_ini} deg^2, epsilon = {learner.epsilon_ini:g}, seed {learner.seed}"
        )
        noise = copy.deepcopy(learner_now).sample_noise()
        print("first commands (degrees, and the wire lines):")
        for i in range(min(3, len(noise))):
            degrees, lines = arm.wire_command(learner_now.controller.act(0, x0, noise[i, 0]), x0)
            print(f"  {np.round(degrees, 3).tolist()}  ->  {' '.join(lines)}")
        moves, seconds, longest, wait = predicted_batch(arm, learner_now, x0)
        print(
            f"predicted motion time of the next batch ({arm.between_rollouts} between rollouts): {seconds:.1f} s "
            f"in {moves} moves at relative velocity {args.relative_velocity:g} and override {args.override:g} % "
            f"(the longest move {longest:.1f} s; the client waits {wait:.1f} s for it). Set the pendant's "
            f"override to {args.override:g} %: a lower one makes the moves outlast their waits"
        )

    def _learn(self, learner: Learner, setup: RunSetup) -> History:
        args, arm, log = self.args, self.arm, self.log
        assert arm is not None and log is not None
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                print(console.header())
                history = run_prepared(arm, learner, setup, log=log, progress=False, callback=console.print_row)
            for warning in caught:
                print(f"note: {warning.message}")
        except ArmStartMismatch as exc:
            _note_stop(log, arm, exc)
            raise Stop(EXIT_START, str(exc)) from None
        except ArmError as exc:
            _note_stop(log, arm, exc)
            raise Stop(EXIT_LINK, f"stopped: {exc}\nevery completed rollout is in {args.log}") from None
        except (ValueError, RunLogLocked) as exc:
            raise Stop(EXIT_USAGE, str(exc)) from None
        except KeyboardInterrupt:
            _note_stop(log, arm, KeyboardInterrupt("interrupted"))
            raise Stop(
                EXIT_INTERRUPTED,
                "interrupted: a move in progress still ends on the controller; every completed rollout is in "
                f"{args.log}. Restart the server application on the pendant and rerun the same command to resume",
            ) from None
        return history


def envelope_table(envelope: Any, x0: np.ndarray) -> str:
    """The envelope joint by joint, and the range each joint is allowed from the start ``x0``."""
    low, high = np.array(envelope.low, dtype=float), np.array(envelope.high, dtype=float)
    if envelope.max_step is not None:
        low, high = np.maximum(low, x0 - envelope.max_step), np.minimum(high, x0 + envelope.max_step)
    if envelope.max_distance is not None:
        reach = np.asarray(envelope.max_distance)
        low, high = np.maximum(low, envelope.center - reach), np.minimum(high, envelope.center + reach)
    lines = ["joint   low (deg)  high (deg)  max step  max from start   allowed from the start"]
    for i in range(len(x0)):
        step = "-" if envelope.max_step is None else f"{envelope.max_step[i]:g}"
        away = "-" if envelope.max_distance is None else f"{envelope.max_distance[i]:g}"
        lines.append(
            f"{i + 1:>5}  {envelope.low[i]:>10.2f}  {envelope.high[i]:>10.2f}  {step:>8}  {away:>14}"
            f"   [{low[i]:.2f}, {high[i]:.2f}]"
        )
    return "\n".join(lines)


def _farthest(joints: Any, pose: Any) -> tuple[float, int]:
    """The largest joint difference (degrees) and its joint (from 1)."""
    error = np.abs(np.asarray(joints, dtype=float) - np.asarray(pose, dtype=float))
    return float(np.max(error)), int(np.argmax(error)) + 1


def open_log(path: str, write: bool) -> RunLog:
    """The run log at ``path`` (``write``: opened to write, its lock held until it is closed,
    a torn last line removed; else read only), or :class:`_Stop` with code 2."""
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise Stop(EXIT_USAGE, f"--log: the directory {directory!r} does not exist")
    if os.path.isdir(path):
        raise Stop(EXIT_USAGE, f"--log: {path!r} is a directory, not a run log file")
    busy = f"--log: {path!r} is being written by another run; wait for it, or use another log"
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            log = RunLog(path, write=write)
    except RunLogLocked:
        raise Stop(EXIT_USAGE, busy) from None
    except (ValueError, OSError) as exc:
        raise Stop(EXIT_USAGE, f"--log: {exc}") from None
    for warning in caught:
        print(f"note: {warning.message}")
    if log.torn:
        print(f"note: {path} ends in a torn line ({log.torn} bytes); a run removes it when it resumes")
    if not write and log.is_locked():
        raise Stop(EXIT_USAGE, busy)
    return log


def _finished(log: RunLog, args: Any) -> str | None:
    """What the logged run reached when it is finished (its last iteration confirmed the
    tolerance, or it ran ``--max-iterations``), else None: resuming it would move nothing but
    the way back to x0."""
    rows = log.rows
    if not rows:
        return None
    last = rows[-1]
    if last.converged(args.tolerance):
        return f"it reached {args.tolerance:g} mm (final distance {last.distance:.4g} mm) in {len(rows)} iterations"
    if len(rows) >= args.max_iterations:
        return f"it ran its {len(rows)} iterations (final distance {last.distance:.4g} mm)"
    return None


def _stopped_at(log: RunLog) -> dict[str, Any] | None:
    """The note of where the arm stopped, when it is the log's last record (the arm has not
    moved for this run since)."""
    last = log.records[-1] if log.records else None
    return last if last is not None and last["kind"] == "arm" and last.get("event") == "stopped" else None


def _note_stop(log: RunLog, arm: Any, error: BaseException) -> None:
    """Appends where the arm stopped to the run log the session holds, when it holds a run
    (for the resume's check)."""

    def joints(value: Any) -> list[float] | None:
        return None if value is None else [float(v) for v in value]

    try:
        if log.records:
            log.append(
                {
                    "kind": "arm",
                    "event": "stopped",
                    "joints": joints(arm.last_measured),
                    "command": joints(arm.last_command),
                    "error": str(error),
                }
            )
    except (OSError, ValueError, RuntimeError) as exc:
        print(f"note: could not record where the arm stopped in {log.path}: {exc}", file=sys.stderr)


def _check_resumed_start(args: Any, log: RunLog, joints: Any, x0: Any, tolerance: float) -> None:
    """The arm must be at the logged run's start, or where that run stopped (or the operator
    lets the client bring it back with ``--return-to-start``)."""
    stopped = _stopped_at(log)
    places = [("the logged run's start x0", x0)]
    if stopped is not None:
        for key, name in (("joints", "measured"), ("command", "commanded")):
            if stopped.get(key) is not None:
                places.append((f"where the run stopped ({name})", stopped[key]))
    if any(_farthest(joints, pose)[0] <= tolerance for _, pose in places) or args.return_to_start:
        return
    described = "; ".join(
        f"{_farthest(joints, pose)[0]:.3g} degrees from {what} at joint {_farthest(joints, pose)[1]}"
        for what, pose in places
    )
    raise Stop(
        EXIT_START,
        f"the arm is at {[round(float(v), 3) for v in joints]} degrees: {described} (tolerance {tolerance:g}). "
        f"Nothing moved. If {args.log} is this arm's run, bring the arm back to x0 with the pendant, or rerun with "
        "--return-to-start to let the client move it there through the envelope; otherwise use another --log",
    )


def predicted_batch(arm: Any, learner: Any, x0: Any) -> tuple[int, float, float, float]:
    """The next batch's moves as the client would send them, assuming each move ends at its
    command: ``(moves, seconds of motion, the longest move's seconds, its wait)``. Staying
    between rollouts, each starts where the last ended (the controller acts on that start)."""
    trial = copy.deepcopy(learner)  # draws the same noise without using up the learner's own
    noise = trial.sample_noise()
    controller = trial.controller
    x = np.asarray(x0, dtype=float)
    stay = arm.between_rollouts == "stay"
    moves, total, longest, wait = 0, 0.0, 0.0, 0.0
    for i in range(len(noise)):
        # Each rollout starts with the move back to x0, or where the last one ended.
        path = [x.copy() if stay else np.asarray(x0, dtype=float)]
        for t in range(noise.shape[1]):
            path.append(arm.wire_command(controller.act(t, path[-1], noise[i, t]), path[-1])[0])
        for u in path[1:] if stay else path:
            seconds = arm.predicted_move_time(u, x)
            moves, total = moves + 1, total + seconds
            if seconds >= longest:
                longest, wait = seconds, arm.move_timeout(u, x)
            x = u
    return moves, total, longest, wait
