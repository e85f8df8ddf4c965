"""The command line of ilqg_rs: ``ilqg-rs`` (or ``python -m ilqg_rs``) with a subcommand.

``demo`` learns the positioning task on the bundled iiwa, ``study`` runs a parameter study on
it, ``arm`` learns it on a real KUKA LBR iiwa behind the KUKA Sunrise Toolbox server; each
subcommand's ``--help`` says what it does and takes.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

from ilqg_rs.console import (
    EXIT_LINK,
    EXIT_NOT_REACHED,
    EXIT_REACHED,
    EXIT_START,
    EXIT_USAGE,
    header,
    outcome,
    print_row,
)

_EXIT_CODES = """exit codes:
  0  the tolerance was reached (or the dry run ended)
  1  not started: the operator did not confirm (nothing moved)
  2  bad arguments, or a run log that cannot take this run (nothing moved)
  3  the link to the arm failed: restart the server application on the pendant, then rerun
     the same command to resume from the log
  4  learning ended without reaching the tolerance
  5  the arm is not where the run needs it (nothing moved)
  130  interrupted (Ctrl-C)"""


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
    print(header())
    history = ilqg_rs.learn(
        env,
        learner,
        tolerance=args.tolerance,
        max_iterations=args.max_iterations,
        progress=False,
        callback=print_row,
    )
    elapsed = time.perf_counter() - start
    print(f"{outcome(history, args.tolerance)} ({elapsed:.1f} s)")
    ax = history.plot(label=f"situation {args.situation}, {args.cost_model} model")
    ax.set_title(f"iiwa positioning, {args.mode} mode: {history.rollouts} rollouts")
    ax.figure.tight_layout()
    ax.figure.savefig(args.output, dpi=120)
    plt.close(ax.figure)
    print(f"learning curve written to {args.output}")
    return EXIT_REACHED if history.converged else EXIT_NOT_REACHED


def _arm(args: argparse.Namespace) -> int:
    from ilqg_rs.arm import ArmError
    from ilqg_rs.arm.session import ArmSession, Stop

    try:
        with ArmSession(args) as session:
            history = session.run()
    except Stop as stop:
        print(f"error: {stop}" if stop.code in (EXIT_USAGE, EXIT_START, EXIT_LINK) else str(stop), file=sys.stderr)
        return stop.code
    except ArmError as error:  # a failure the steps did not expect (kept typed, no traceback)
        print(f"error: {error}", file=sys.stderr)
        return EXIT_LINK
    if history is None:
        return EXIT_REACHED
    print(f"{outcome(history, args.tolerance)}; log {args.log}")
    return EXIT_REACHED if history.converged else EXIT_NOT_REACHED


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


_DESCRIPTION = "Learn high-precision robot positioning without a geometric model (KL-constrained iLQG)."

_DEMO = (
    "Learns Cartesian positioning on the bundled MuJoCo iiwa: prints one line per iteration and a summary, "
    "and writes the learning curve (distance on a log scale) to a PNG."
)

_STUDY = (
    "Runs a parameter study (ilqg_rs.study.run) on the bundled iiwa: every setting of the grid with every seed "
    "and situation, in parallel, resumable from its JSON-lines file; prints the converged settings per "
    "situation, as the paper's Table I when the grid has its four parameters."
)

_ARM = (
    "Learns Cartesian positioning on a real KUKA LBR iiwa behind the KUKA Sunrise Toolbox server. Before "
    "anything moves it checks its arguments, the run log (that it is free, and holds nothing but this run: the "
    "same target, tool, settings and start pose) and the arm's measured joints; it prints the safety envelope, "
    "the first commands and their predicted motion time, asks for confirmation, then learns, logging every "
    "rollout. After a failure: restart the server application on the pendant and rerun the same command to "
    "resume."
)


def main(argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    """Runs the command line with ``argv`` (default ``sys.argv[1:]``) and returns its exit
    code; ``prog`` names it in the help (default: how it was called)."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description=_DESCRIPTION,
        epilog=_EXIT_CODES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from ilqg_rs import __version__  # the package is imported already: this module is part of it

    parser.add_argument("--version", action="version", version=f"ilqg_rs {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser(
        "demo",
        help="learn Cartesian positioning on the bundled MuJoCo iiwa",
        description=_DEMO,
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
        description=_ARM,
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
    studying = commands.add_parser("study", help="run a parameter study on the bundled MuJoCo iiwa", description=_STUDY)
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
