"""Command line.

``python -m ilqg_rs demo [--situation S|R] [--mode kinematic|physics] [--cost-model state|task]
[--seed N] [--tolerance MM] [--max-iterations K] [--output PNG]`` learns the positioning task on
the bundled iiwa, prints one line per iteration, a summary, and writes the learning curve
(distance on a log scale) to a PNG.

``python -m ilqg_rs study GRID.json [--seeds N] [--situations S R] [--output FILE.jsonl]
[--workers N] [--compare-paper]`` runs a parameter study (``ilqg_rs.study.run``) on the bundled
iiwa and prints the converged settings per situation, the paper's Table I layout when the grid
has its four parameters. ``--version`` prints the version.

``python -m ilqg_rs arm --host H --target X Y Z [--dry-run] [...]`` learns it on a real KUKA
LBR iiwa behind the KUKA Sunrise Toolbox server. Before anything moves it checks its arguments,
the run log (that it is free, and holds nothing but this run: the same target, tool, settings
and start pose) and the arm's measured joints; it prints the safety envelope, the first
commands and their predicted motion time, asks for confirmation, then learns, logging every
rollout. After a failure: restart the server application on the pendant and rerun the same
command to resume.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any

#: Exit codes of ``python -m ilqg_rs``.
EXIT_REACHED = 0  # the tolerance was reached (or the dry run ended)
EXIT_NOT_STARTED = 1  # the operator did not confirm: nothing moved
EXIT_USAGE = 2  # bad arguments, or a run log that cannot take this run: nothing moved
EXIT_LINK = 3  # the link to the arm failed (refused, dropped, silent, nak, garbled)
EXIT_NOT_REACHED = 4  # learning ended without reaching the tolerance
EXIT_START = 5  # the arm is not where the run needs it: nothing moved
EXIT_INTERRUPTED = 130  # Ctrl-C

_EXIT_CODES = """exit codes:
  0  the tolerance was reached (or the dry run ended)
  1  not started: the operator did not confirm (nothing moved)
  2  bad arguments, or a run log that cannot take this run (nothing moved)
  3  the link to the arm failed: restart the server application on the pendant, then rerun
     the same command to resume from the log
  4  learning ended without reaching the tolerance
  5  the arm is not where the run needs it (nothing moved)
  130  interrupted (Ctrl-C)"""

_COLUMNS = (
    ("iteration", "it", "{:>3d}"),
    ("total_rollouts", "rollouts", "{:>8d}"),
    ("epsilon", "epsilon", "{:>9.3g}"),
    ("eta", "eta", "{:>9.3g}"),
    ("kl", "KL", "{:>9.3g}"),
    ("accepted", "accepted", "{!s:>8}"),
    ("mean_cost", "mean cost", "{:>11.5g}"),
    ("distance", "distance mm", "{:>11.4g}"),
    ("spread", "spread mm", "{:>9.3g}"),
)


def _header() -> str:
    widths = [len(fmt.format(0 if key != "accepted" else True)) for key, _, fmt in _COLUMNS]
    return "  ".join(title.rjust(max(w, len(title))) for (_, title, _), w in zip(_COLUMNS, widths, strict=True))


def _line(row: dict[str, Any]) -> str:
    """An iteration's line; after a restart, a note before it (the arm went back to x0)."""
    cells = []
    for key, title, fmt in _COLUMNS:
        cell = fmt.format(row[key])
        cells.append(cell.rjust(len(title)))
    line = "  ".join(cells)
    if row.get("restart"):
        return f"(the run had stalled: iteration {row['iteration']} began anew from x0 with another seed)\n{line}"
    return line


def _learn_printing_rows(env: Any, learner: Any, args: argparse.Namespace, **options: Any) -> Any:
    """``ilqg_rs.learn`` to ``args.tolerance`` in ``args.max_iterations``, printing the header
    and then one line per iteration."""
    import ilqg_rs

    print(_header())
    return ilqg_rs.learn(
        env,
        learner,
        tolerance=args.tolerance,
        max_iterations=args.max_iterations,
        progress=False,
        callback=lambda row: print(_line(row), flush=True),
        **options,
    )


def _outcome(history: Any, tolerance: float) -> str:
    reached = "reached" if history.converged else "did not reach"
    return (
        f"{reached} {tolerance} mm: final distance {history.final_distance:.4g} mm after "
        f"{history.iterations} iterations and {history.rollouts} rollouts"
    )


def _demo(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import ilqg_rs
    from ilqg_rs.envs import IiwaPositioning

    env = IiwaPositioning.situation(args.situation, mode=args.mode)
    options: dict[str, Any] = {"cost_model": args.cost_model, "seed": args.seed}
    if args.cost_model == "task":
        options["targets"] = env.target_points
    learner = ilqg_rs.Learner(env.x0, **options)
    print(
        f"ilqg_rs {ilqg_rs.__version__}: KUKA LBR iiwa 14, situation {args.situation} ({args.mode}), "
        f"target {tuple(round(float(v), 1) for v in env.target)} mm, start distance "
        f"{env.distance(env.x0):.1f} mm"
    )
    print(
        f"learner: cost model '{learner.cost_model}', T = {learner.horizon}, N = {learner.n_samples}, "
        f"cov_ini = {learner.cov_ini}, epsilon = {learner.epsilon_ini:g}, step rule "
        f"'{learner.step_rule}', seed {learner.seed}"
    )
    start = time.perf_counter()
    history = _learn_printing_rows(env, learner, args)
    elapsed = time.perf_counter() - start
    print(f"{_outcome(history, args.tolerance)} ({elapsed:.1f} s)")
    ax = history.plot(label=f"situation {args.situation}, {args.cost_model} model")
    ax.set_title(f"iiwa positioning, {args.mode} mode: {history.rollouts} rollouts")
    ax.figure.tight_layout()
    ax.figure.savefig(args.output, dpi=120)
    plt.close(ax.figure)
    print(f"learning curve written to {args.output}")
    return EXIT_REACHED if history.converged else EXIT_NOT_REACHED


def _envelope_table(envelope, x0) -> str:
    import numpy as np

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


class _Stop(Exception):
    """Ends the command with an exit code and a message for the operator (no traceback)."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def _farthest(joints: Any, pose: Any) -> tuple[float, int]:
    """The largest joint difference (degrees) and its joint (from 1)."""
    import numpy as np

    error = np.abs(np.asarray(joints, dtype=float) - np.asarray(pose, dtype=float))
    return float(np.max(error)), int(np.argmax(error)) + 1


def _open_log(path: str, write: bool) -> Any:
    """The run log at ``path`` (``write``: opened to write, its lock held until it is closed,
    a torn last line removed; else read only), or :class:`_Stop` with code 2."""
    from ilqg_rs.runlog import RunLog, RunLogLocked

    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise _Stop(EXIT_USAGE, f"--log: the directory {directory!r} does not exist")
    if os.path.isdir(path):
        raise _Stop(EXIT_USAGE, f"--log: {path!r} is a directory, not a run log file")
    busy = f"--log: {path!r} is being written by another run; wait for it, or use another log"
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            log = RunLog(path, write=write)
    except RunLogLocked:
        raise _Stop(EXIT_USAGE, busy) from None
    except (ValueError, OSError) as exc:
        raise _Stop(EXIT_USAGE, f"--log: {exc}") from None
    for warning in caught:
        print(f"note: {warning.message}")
    if log.torn:
        print(f"note: {path} ends in a torn line ({log.torn} bytes); a run removes it when it resumes")
    if not write and log.is_locked():
        raise _Stop(EXIT_USAGE, busy)
    return log


def _finished(log: Any, args: argparse.Namespace) -> str | None:
    """What the logged run reached when it is finished (its last iteration confirmed the
    tolerance, or it ran ``--max-iterations``), else None: resuming it would move nothing but
    the way back to x0."""
    from ilqg_rs.loop import _converged

    rows = [record["row"] for record in log.records if record["kind"] == "update"]
    if not rows:
        return None
    last = rows[-1]
    if _converged(last, args.tolerance):
        return f"it reached {args.tolerance:g} mm (final distance {last['distance']:.4g} mm) in {len(rows)} iterations"
    if len(rows) >= args.max_iterations:
        return f"it ran its {len(rows)} iterations (final distance {last['distance']:.4g} mm)"
    return None


def _stopped_at(log: Any) -> dict[str, Any] | None:
    """The note of where the arm stopped, when it is the log's last record (the arm has not
    moved for this run since)."""
    last = log.records[-1] if log.records else None
    return last if last is not None and last["kind"] == "arm" and last.get("event") == "stopped" else None


def _note_stop(log: Any, arm: Any, error: BaseException) -> None:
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


def _check_resumed_start(args: argparse.Namespace, log: Any, joints: Any, x0: Any, tolerance: float) -> None:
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
    raise _Stop(
        EXIT_START,
        f"the arm is at {[round(float(v), 3) for v in joints]} degrees: {described} (tolerance {tolerance:g}). "
        f"Nothing moved. If {args.log} is this arm's run, bring the arm back to x0 with the pendant, or rerun with "
        "--return-to-start to let the client move it there through the envelope; otherwise use another --log",
    )


def _predicted_batch(arm: Any, learner: Any, x0: Any) -> tuple[int, float, float, float]:
    """The next batch's moves as the client would send them, assuming each move ends at its
    command: ``(moves, seconds of motion, the longest move's seconds, its wait)``. Staying
    between rollouts, each starts where the last ended (the controller acts on that start)."""
    import numpy as np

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


def _arm(args: argparse.Namespace) -> int:
    from ilqg_rs.arm import ArmError

    session: dict[str, Any] = {}
    try:
        try:
            history = _arm_run(args, session)
        finally:
            # Every exit after connecting ends the session: 'end' is sent, the link closed.
            if session.get("arm") is not None:
                session["arm"].close()
            if session.get("log") is not None:
                session["log"].close()
    except _Stop as stop:
        print(f"error: {stop}" if stop.code in (EXIT_USAGE, EXIT_START, EXIT_LINK) else str(stop), file=sys.stderr)
        return stop.code
    except ArmError as error:  # a failure the steps below did not expect (kept typed, no traceback)
        print(f"error: {error}", file=sys.stderr)
        return EXIT_LINK
    if history is None:
        return EXIT_REACHED
    print(f"{_outcome(history, args.tolerance)}; log {args.log}")
    return EXIT_REACHED if history.converged else EXIT_NOT_REACHED


def _arm_run(args: argparse.Namespace, session: dict[str, Any]) -> Any:
    """The ``arm`` command up to its outcome: the history (None after a dry run), or
    :class:`_Stop`. The log it opens and the client it makes go into ``session`` as soon as
    they exist (``"log"``, ``"arm"``): the caller closes them, whatever happens."""
    import numpy as np

    import ilqg_rs
    from ilqg_rs.arm import ArmError, ArmStartMismatch, KstArm
    from ilqg_rs.environment import declares_exact_measurements
    from ilqg_rs.loop import before_first_batch, defaults_from_environment, run_settings
    from ilqg_rs.runlog import RunLogLocked, environment_identity

    # 1. The run log, before anything is connected: locked for the whole session (a dry run
    # only reads it), so a second run on it stops here, before it moves anything.
    log = session["log"] = _open_log(args.log, write=not args.dry_run)
    resuming = bool(log.records)
    finished = _finished(log, args) if resuming else None
    if finished is not None:
        raise _Stop(
            EXIT_START,
            f"the run logged in {args.log} is finished: {finished}. There is nothing to resume, and nothing was "
            "connected or moved. Use another --log for a new run (or a larger --max-iterations to go on with this "
            "one)",
        )
    logged_x0 = np.asarray(log.start["learner"]["config"]["x0"], dtype=float) if resuming else None

    def envelope_around(x0: Any) -> Any:
        limits = arm.joint_limits
        return ilqg_rs.SafetyEnvelope(
            limits[:, 0] + args.margin,
            limits[:, 1] - args.margin,
            max_step=args.max_step,
            center=x0,
            max_distance=args.max_distance,
        )

    def learner_for(x0: Any, envelope: Any) -> tuple[Any, dict[str, Any]]:
        options: dict[str, Any] = {"targets": arm.target_points} if args.cost_model == "task" else {}
        # The arm's measurements are noisy: the batch is the one learn will ask for.
        options["noisy_measurements"] = not declares_exact_measurements(arm)
        learner = ilqg_rs.Learner(x0, cost_model=args.cost_model, seed=args.seed, envelope=envelope, **options)
        defaults_from_environment(learner, arm)
        return learner, run_settings(learner)

    def check(learner: Any, settings: dict[str, Any]) -> None:
        try:
            log.check(environment_identity(arm), settings, learner.__getstate__()["config"])
        except ValueError as exc:
            raise _Stop(EXIT_USAGE, str(exc)) from None

    # 2. The client, not connected yet; when resuming, everything but the arm's pose is checked now.
    try:
        arm = KstArm(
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
        raise _Stop(EXIT_USAGE, str(exc)) from None
    session["arm"] = arm
    envelope = learner = settings = None
    if resuming:
        arm.envelope = envelope = envelope_around(logged_x0)
        learner, settings = learner_for(logged_x0, envelope)
        check(learner, settings)

    # 3. Connect and read the joints: nothing moves.
    try:
        joints = arm.connect()
    except ArmStartMismatch as exc:
        raise _Stop(EXIT_START, f"{exc}. Nothing moved") from None
    except ArmError as exc:
        raise _Stop(EXIT_LINK, f"{exc}. Nothing moved") from None
    if logged_x0 is not None:
        _check_resumed_start(args, log, joints, logged_x0, arm.start_tolerance)
        x0 = logged_x0
    else:
        x0 = joints
        arm.envelope = envelope = envelope_around(x0)
        learner, settings = learner_for(x0, envelope)
        check(learner, settings)
    assert learner is not None and envelope is not None

    # 4. The plan.
    try:
        distance = arm.distance(arm.measure())
    except ArmError as exc:
        raise _Stop(EXIT_LINK, f"{exc}. Nothing moved") from None
    print(
        f"KUKA Sunrise Toolbox server {args.host}:{args.port}; start joints {np.round(x0, 3).tolist()} degrees; "
        f"target {list(args.target)} mm, distance now {distance:.2f} mm"
    )
    if resuming:
        done = sum(r["kind"] == "update" for r in log.records)
        state = next((r["learner"] for r in reversed(log.records) if r["kind"] == "update"), log.start["learner"])
        learner_now = copy.deepcopy(learner)
        learner_now.__setstate__(state)
        print(f"resuming the run logged in {args.log} ({done} iterations done); the arm first returns to x0")
    else:
        # What the first batch will be: with sample reuse the start's rollout is one sample.
        learner_now = before_first_batch(arm, learner, x0)
    print("safety envelope (every command is clipped into it before it is sent):")
    print(_envelope_table(envelope, x0))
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
    moves, seconds, longest, wait = _predicted_batch(arm, learner_now, x0)
    print(
        f"predicted motion time of the next batch ({arm.between_rollouts} between rollouts): {seconds:.1f} s in "
        f"{moves} moves at relative velocity "
        f"{args.relative_velocity:g} and override {args.override:g} % (the longest move {longest:.1f} s; the "
        f"client waits {wait:.1f} s for it). Set the pendant's override to {args.override:g} %: a lower one "
        "makes the moves outlast their waits"
    )
    if args.dry_run:
        print("dry run: nothing was moved")
        return None
    if not args.yes:
        answer = input("Type 'yes' to start learning on the arm: ").strip().lower()
        if answer != "yes":
            raise _Stop(EXIT_NOT_STARTED, "not started: nothing was moved")

    # 5. Learn, logging every rollout.
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            history = _learn_printing_rows(arm, learner, args, log=log)
        for warning in caught:
            print(f"note: {warning.message}")
    except ArmStartMismatch as exc:
        _note_stop(log, arm, exc)
        raise _Stop(EXIT_START, str(exc)) from None
    except ArmError as exc:
        _note_stop(log, arm, exc)
        raise _Stop(EXIT_LINK, f"stopped: {exc}\nevery completed rollout is in {args.log}") from None
    except (ValueError, RunLogLocked) as exc:
        raise _Stop(EXIT_USAGE, str(exc)) from None
    except KeyboardInterrupt:
        _note_stop(log, arm, KeyboardInterrupt("interrupted"))
        raise _Stop(
            EXIT_INTERRUPTED,
            "interrupted: a move in progress still ends on the controller; every completed rollout is in "
            f"{args.log}. Restart the server application on the pendant and rerun the same command to resume",
        ) from None
    return history


# ------------------------------------------------------------------ arguments


def _number(kind: str, check: Callable[[float], bool], convert: Callable[[str], Any] = float) -> Callable[[str], Any]:
    """An argparse type: ``convert(text)`` that passes ``check``, else a usage error saying ``kind``."""

    def parse(text: str) -> Any:
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
        if not (math.isfinite(value) and check(value)):
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}")
        return value

    parse.__name__ = kind  # argparse names the type in its messages
    return parse


_POSITIVE = _number("a positive number", lambda v: v > 0)
_NON_NEGATIVE = _number("a number >= 0", lambda v: v >= 0)
_FINITE = _number("a finite number", lambda v: True)
_FRACTION = _number("a number in (0, 1]", lambda v: 0 < v <= 1)
_PERCENT = _number("a percentage in (0, 100]", lambda v: 0 < v <= 100)
_PORT = _number("a port number in [1, 65535]", lambda v: 1 <= v <= 65535, int)
_ITERATIONS = _number("an integer >= 1", lambda v: v >= 1, int)
_SEED = _number("an integer in [0, 2**64)", lambda v: 0 <= v < 2**64, int)


def _host(text: str) -> str:
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a host name or IP address")
    return text


def _read_study(path: str) -> dict[str, Any]:
    """A study file: ``{"grid": {...}, "seeds": ..., "situations": [...], "fixed": {...}}``, or
    the grid alone (parameter name -> list of values)."""
    import json

    try:
        with open(path, encoding="utf-8") as handle:
            document = json.load(handle)
    except OSError as exc:
        raise ValueError(f"GRID: cannot read {path!r}: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise ValueError(f"GRID: {path!r} is not JSON: {exc}") from exc
    if not isinstance(document, dict) or not document:
        raise ValueError(f"GRID: expected a JSON object in {path!r}, name -> list of values, or {{'grid': ...}}")
    if "grid" not in document:
        document = {"grid": document}
    unknown = sorted(set(document) - {"grid", "seeds", "situations", "fixed"})
    if unknown:
        raise ValueError(f"GRID: unknown keys {unknown} in {path!r}; expected grid, seeds, situations, fixed")
    if not isinstance(document["grid"], dict):
        raise ValueError(f"GRID: 'grid' in {path!r} must be an object, name -> list of values")
    return document


def _study(args: argparse.Namespace) -> int:
    from ilqg_rs import study
    from ilqg_rs.tables import TABLE_AXES

    try:
        document = _read_study(args.grid)
    except ValueError as error:
        print(error, file=sys.stderr)
        return 2
    grid = document["grid"]
    seeds = args.seeds if args.seeds is not None else document.get("seeds", 3)
    situations = args.situations or document.get("situations")
    try:
        frame = study.run(
            grid,
            seeds=seeds,
            situations=situations,
            path=args.output,
            fixed=document.get("fixed"),
            max_workers=args.workers,
            progress=not args.quiet,
        )
    except (TypeError, ValueError) as error:
        print(f"study: {error}", file=sys.stderr)
        return 2
    errors = int(frame["error"].notna().sum())
    print(f"{len(frame)} runs, {int(frame['converged'].sum())} converged, {errors} errors; rows in {args.output}")
    for situation in dict.fromkeys(frame["situation"]):
        if all(name in frame for name in TABLE_AXES):
            table = study.table_i(frame, situation, compare="paper" if args.compare_paper else None)
            print()
            print(study.to_markdown(table, title=f"Situation {situation}"))
        else:
            by = [name for name in grid if name in frame] or ["seed"]
            summary = study.summarize(frame, by=by, situation=situation)
            print(f"\nsituation {situation}: {int(summary['converged'].sum())}/{len(summary)} settings converge")
            print(summary[["runs", "n_converged", "iterations", "final_distance", "rollouts"]].to_string())
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ilqg_rs",
        description=__doc__.splitlines()[0],
        epilog=_EXIT_CODES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from ilqg_rs import __version__  # the package is imported already: this module is part of it

    parser.add_argument("--version", action="version", version=f"ilqg_rs {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser(
        "demo",
        help="learn Cartesian positioning on the bundled MuJoCo iiwa",
        epilog="exit codes: 0 reached the tolerance, 2 bad arguments, 4 did not reach it",
    )
    demo.add_argument("--situation", choices=["S", "R"], default="S", help="the paper's set-up (default S)")
    demo.add_argument("--mode", choices=["kinematic", "physics"], default="kinematic")
    demo.add_argument("--cost-model", choices=["state", "state_action", "task"], default="state")
    demo.add_argument("--seed", type=_SEED, default=0)
    demo.add_argument("--tolerance", type=_POSITIVE, default=0.1, help="mm (default 0.1)")
    demo.add_argument("--max-iterations", type=_ITERATIONS, default=16)
    demo.add_argument("--output", default="learning_curve.png", help="PNG of the learning curve")
    arm = commands.add_parser(
        "arm",
        help="learn Cartesian positioning on a real iiwa (KUKA Sunrise Toolbox server)",
        description=__doc__.split("\n\n")[2].replace("\n", " "),
        epilog=_EXIT_CODES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    arm.add_argument("--host", type=_host, required=True, help="the robot controller running the KST server")
    arm.add_argument("--port", type=_PORT, default=30001)
    arm.add_argument("--target", type=_FINITE, nargs=3, required=True, metavar=("X", "Y", "Z"), help="mm, base frame")
    arm.add_argument("--tcp-offset", type=_FINITE, default=0.0, help="mm along the flange z axis (default 0)")
    arm.add_argument("--cost-model", choices=["state", "task"], default="task")
    arm.add_argument("--seed", type=_SEED, default=0)
    arm.add_argument("--tolerance", type=_POSITIVE, default=0.1, help="mm (default 0.1)")
    arm.add_argument("--max-iterations", type=_ITERATIONS, default=16)
    arm.add_argument("--margin", type=_NON_NEGATIVE, default=5.0, help="degrees kept from the joint limits (default 5)")
    arm.add_argument("--max-step", type=_POSITIVE, default=60.0, help="degrees per joint per move (default 60)")
    arm.add_argument(
        "--max-distance", type=_POSITIVE, default=90.0, help="degrees per joint from the start (default 90)"
    )
    arm.add_argument(
        "--relative-velocity", type=_FRACTION, default=0.1, help="fraction of the joint speed limits (default 0.1)"
    )
    arm.add_argument(
        "--override",
        type=_PERCENT,
        default=100.0,
        help="the speed override set on the pendant, percent (default 100); the move timeouts are computed for it",
    )
    arm.add_argument("--reply-timeout", type=_POSITIVE, default=5.0, help="seconds per reply (default 5)")
    arm.add_argument("--connect-timeout", type=_POSITIVE, default=10.0, help="seconds to connect (default 10)")
    arm.add_argument("--log", default="ilqg_rs_arm_run.jsonl", help="run log (resumed when it holds this run)")
    arm.add_argument(
        "--return-to-start",
        action="store_true",
        help="when resuming, let the client bring the arm back to the logged start through the envelope from "
        "wherever it is",
    )
    arm.add_argument(
        "--between-rollouts",
        choices=["stay", "return"],
        default="stay",
        help="'stay' (default): each rollout starts where the last ended, the least motion; 'return': the arm "
        "goes back to the start before every rollout",
    )
    arm.add_argument("--dry-run", action="store_true", help="print the envelope and the first commands, move nothing")
    arm.add_argument("--yes", action="store_true", help="do not ask for confirmation")
    studying = commands.add_parser("study", help="run a parameter study on the bundled MuJoCo iiwa")
    studying.add_argument("grid", metavar="GRID.json", help="the grid (name -> list of values) or {grid, seeds, ...}")
    studying.add_argument("--seeds", type=int, default=None, help="seeds per setting (default the file's, or 3)")
    studying.add_argument(
        "--situations", nargs="+", choices=["S", "R"], default=None, help="default the file's, or S R"
    )
    studying.add_argument("--output", default="study.jsonl", help="JSON-lines rows (resumed when it exists)")
    studying.add_argument("--workers", type=int, default=None, help="processes (default all cores)")
    studying.add_argument("--compare-paper", action="store_true", help="each Table I cell beside the paper's")
    studying.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.command == "study":
        return _study(args)
    if args.command == "demo":
        return _demo(args)
    if args.command == "arm":
        return _arm(args)
    parser.error(f"unknown command {args.command}")
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
