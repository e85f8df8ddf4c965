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
LBR iiwa behind the KUKA Sunrise Toolbox server: it connects, reads the joints (the start
state), prints the safety envelope and the first commands, asks for confirmation, then learns,
logging every rollout; rerun the same command after a dropped link to resume.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from collections.abc import Sequence
from typing import Any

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
    cells = []
    for key, title, fmt in _COLUMNS:
        cell = fmt.format(row[key])
        cells.append(cell.rjust(len(title)))
    return "  ".join(cells)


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
    return 0 if history.converged else 1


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


def _arm(args: argparse.Namespace) -> int:
    import numpy as np

    import ilqg_rs
    from ilqg_rs.arm import ArmError, KstArm
    from ilqg_rs.runlog import RunLog

    log = RunLog(args.log)
    resuming = bool(log.records)
    arm = KstArm(
        args.host,
        args.port,
        target=args.target,
        tcp_offset=args.tcp_offset,
        relative_velocity=args.relative_velocity,
        reply_timeout=args.reply_timeout,
        move_timeout=args.move_timeout,
        connect=False,
        return_to_start=resuming,
        x0=log.records[0]["learner"]["config"]["x0"] if resuming else None,
    )
    try:
        arm.connect()  # checks the joints: at the start (or anywhere in the envelope when resuming)
        x0 = np.asarray(arm.x0, dtype=np.float64)
        limits = arm.joint_limits
        envelope = ilqg_rs.SafetyEnvelope(
            limits[:, 0] + args.margin,
            limits[:, 1] - args.margin,
            max_step=args.max_step,
            center=x0,
            max_distance=args.max_distance,
        )
        arm.envelope = envelope
        options: dict[str, Any] = {"targets": arm.target_points} if args.cost_model == "task" else {}
        learner = ilqg_rs.Learner(x0, cost_model=args.cost_model, seed=args.seed, envelope=envelope, **options)
        print(
            f"KUKA Sunrise Toolbox server {args.host}:{args.port}; start joints "
            f"{np.round(x0, 3).tolist()} degrees; target {list(args.target)} mm, "
            f"start distance {arm.distance(arm.measure()):.2f} mm"
        )
        if resuming:
            print(
                f"resuming the run logged in {args.log} ({sum(r['kind'] == 'update' for r in log.records)} "
                "iterations done); the arm first returns to the start through the envelope"
            )
        print("safety envelope (every command is clipped into it before it is sent):")
        print(_envelope_table(envelope, x0))
        print(
            f"learner: cost model '{learner.cost_model}', T = {learner.horizon}, N = {learner.n_samples}, "
            f"cov_ini = {learner.cov_ini} deg^2, epsilon = {learner.epsilon_ini:g}, seed {learner.seed}"
        )
        if not resuming:
            # The first batch's first commands, as they would be sent (a copy of the learner
            # draws the same noise without using up the learner's own draws).
            noise = copy.deepcopy(learner).sample_noise()
            print("first commands (degrees, and the wire lines):")
            for i in range(min(3, len(noise))):
                degrees, lines = arm.wire_command(learner.controller.act(0, x0, noise[i, 0]), x0)
                print(f"  {np.round(degrees, 3).tolist()}  ->  {' '.join(lines)}")
        if args.dry_run:
            print("dry run: nothing was moved")
            return 0
        if not args.yes:
            answer = input("Type 'yes' to start learning on the arm: ").strip().lower()
            if answer != "yes":
                print("not started: nothing was moved")
                return 1
        history = _learn_printing_rows(arm, learner, args, log=args.log)
    except ArmError as error:
        print(f"stopped: {error}", file=sys.stderr)
        print(f"every completed rollout is in {args.log}: rerun the same command to resume", file=sys.stderr)
        return 3
    finally:
        arm.close()
    print(f"{_outcome(history, args.tolerance)}; log {args.log}")
    return 0 if history.converged else 1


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
    parser = argparse.ArgumentParser(prog="python -m ilqg_rs", description=__doc__.splitlines()[0])
    from ilqg_rs import __version__  # the package is imported already: this module is part of it

    parser.add_argument("--version", action="version", version=f"ilqg_rs {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser("demo", help="learn Cartesian positioning on the bundled MuJoCo iiwa")
    demo.add_argument("--situation", choices=["S", "R"], default="S", help="the paper's set-up (default S)")
    demo.add_argument("--mode", choices=["kinematic", "physics"], default="kinematic")
    demo.add_argument("--cost-model", choices=["state", "state_action", "task"], default="state")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--tolerance", type=float, default=0.1, help="mm (default 0.1)")
    demo.add_argument("--max-iterations", type=int, default=16)
    demo.add_argument("--output", default="learning_curve.png", help="PNG of the learning curve")
    arm = commands.add_parser("arm", help="learn Cartesian positioning on a real iiwa (KUKA Sunrise Toolbox server)")
    arm.add_argument("--host", required=True, help="the robot controller running the KST server")
    arm.add_argument("--port", type=int, default=30001)
    arm.add_argument("--target", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"), help="mm, base frame")
    arm.add_argument("--tcp-offset", type=float, default=0.0, help="mm along the flange z axis (default 0)")
    arm.add_argument("--cost-model", choices=["state", "task"], default="task")
    arm.add_argument("--seed", type=int, default=0)
    arm.add_argument("--tolerance", type=float, default=0.1, help="mm (default 0.1)")
    arm.add_argument("--max-iterations", type=int, default=16)
    arm.add_argument("--margin", type=float, default=5.0, help="degrees kept from the joint limits (default 5)")
    arm.add_argument("--max-step", type=float, default=60.0, help="degrees per joint per move (default 60)")
    arm.add_argument("--max-distance", type=float, default=90.0, help="degrees per joint from the start (default 90)")
    arm.add_argument("--relative-velocity", type=float, default=0.1, help="fraction of the joint speed limits")
    arm.add_argument("--reply-timeout", type=float, default=5.0, help="seconds")
    arm.add_argument("--move-timeout", type=float, default=120.0, help="seconds")
    arm.add_argument("--log", default="ilqg_rs_arm_run.jsonl", help="run log (resumed when it exists)")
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
    return 2


if __name__ == "__main__":
    sys.exit(main())
