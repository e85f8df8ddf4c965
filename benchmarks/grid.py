"""Time the paper's parameter grid (81 settings × seeds × S and R, kinematic), optionally
against other installations of ilqg_rs, in one run.

What is measured: the wall time of ``ilqg_rs.study.run(study.PAPER_GRID, seeds, ("S", "R"),
fixed={"mode": "kinematic"})`` on a ``concurrent.futures.ProcessPoolExecutor`` of
``--workers`` processes (started and warmed up before the clock starts, so that process
start-up and imports are not timed), no progress bar, no file; and the CPU time of the
workers (``getrusage`` of the children, less that of a pool that only starts up), which other
work on the machine disturbs less than the wall time. Also printed: the settings that converge
(majority of seeds) in S and R and a digest of every run's learning curve, so that two versions
can be seen to compute the same study.

``--compare PYTHON [PYTHON ...]``: the same measurement by each of these interpreters (each
imports the ilqg_rs installed in its own environment), run as child processes of this script,
alternating between the interpreters for ``--repeat`` rounds; the table gives each one's median
and its ratio to the first (this interpreter's, unless ``--no-self``). With ``--quick``, a
3 × 1 × 1 × 1 grid and one seed (the CI's size).

Usage: ``python benchmarks/grid.py [--seeds 3] [--workers 2] [--repeat 3] [--quick]
[--compare /path/to/other/venv/bin/python]``
"""

from __future__ import annotations

import os

# The matrices are small: BLAS threads would only spin and steal the other cores.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import concurrent.futures as cf
import hashlib
import json
import resource
import statistics
import subprocess
import sys
import time

QUICK_GRID = {"cov_ini": [1.0, 10.0, 100.0], "v": [0.1], "epsilon": [1e4], "alpha": [1e-7]}


def _warm(_: int) -> int:
    import ilqg_rs  # noqa: F401  (imported once per worker before timing)

    return os.getpid()


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _warm_pool(workers: int) -> cf.ProcessPoolExecutor:
    pool = cf.ProcessPoolExecutor(max_workers=workers)
    list(pool.map(_warm, range(4 * workers)))
    return pool


def measure(seeds: int, workers: int, quick: bool) -> dict:
    """One timed study: wall seconds, the workers' CPU seconds, runs, converged settings."""
    import ilqg_rs
    from ilqg_rs import study

    grid = QUICK_GRID if quick else study.PAPER_GRID
    # The CPU time of a pool that only starts and imports, to subtract from the timed one's.
    before = _children_cpu()
    _warm_pool(workers).shutdown(wait=True)
    startup = _children_cpu() - before
    before = _children_cpu()
    with _warm_pool(workers) as pool:
        start = time.perf_counter()
        fixed = {"mode": "kinematic"}
        frame = study.run(grid, seeds=seeds, situations=("S", "R"), executor=pool, fixed=fixed, progress=False)
        wall = time.perf_counter() - start
    cpu = _children_cpu() - before - startup
    axes = list(grid)
    # Every run's learning curve, in the study's order: equal digests, equal studies.
    curves = json.dumps([list(map(float, curve)) for curve in frame["curve"]])
    digest = hashlib.sha256(curves.encode()).hexdigest()[:12]
    converged = {}
    for situation in ("S", "R"):
        rows = frame[frame["situation"] == situation]
        majority = rows.groupby(axes)["converged"].mean() > 0.5
        converged[situation] = f"{int(majority.sum())}/{len(majority)}"
    return {
        "version": ilqg_rs.__version__,
        "location": os.path.dirname(ilqg_rs.__file__),
        "wall": wall,
        "cpu": cpu,
        "runs": len(frame),
        "errors": int(frame["error"].notna().sum()),
        "converged": converged,
        "curves": digest,
    }


def compare(pythons: list[str], args: argparse.Namespace) -> None:
    command = [__file__, "--json", "--seeds", str(args.seeds), "--workers", str(args.workers)]
    if args.quick:
        command.append("--quick")
    results: dict[str, list[dict]] = {p: [] for p in pythons}
    for round_ in range(args.repeat):
        # Alternate the order between rounds so that neither side always runs first.
        order = pythons if round_ % 2 == 0 else pythons[::-1]
        for python in order:
            out = subprocess.run([python, *command], check=True, capture_output=True, text=True).stdout
            results[python].append(json.loads(out.strip().splitlines()[-1]))
    size = "quick grid" if args.quick else "the paper's grid (81 settings)"
    print(
        f"{size} × {args.seeds} seeds × S and R, kinematic, {args.workers} workers; "
        f"median of {args.repeat} alternating rounds\n"
    )
    print(
        "| ilqg_rs | runs | converged S | converged R | curves | wall s (each round) | wall s median "
        "| workers' CPU s median | wall / first | CPU / first |"
    )
    print("|---|---:|---:|---:|---|---|---:|---:|---:|---:|")
    first = {key: statistics.median(r[key] for r in results[pythons[0]]) for key in ("wall", "cpu")}
    for python in pythons:
        rows = results[python]
        wall = statistics.median(r["wall"] for r in rows)
        cpu = statistics.median(r["cpu"] for r in rows)
        last = rows[-1]
        each = ", ".join(f"{r['wall']:.2f}" for r in rows)
        print(
            f"| {last['location']} | {last['runs']} | {last['converged']['S']} | {last['converged']['R']} "
            f"| {last['curves']} | {each} | {wall:.2f} | {cpu:.2f} "
            f"| {wall / first['wall']:.2f} | {cpu / first['cpu']:.2f} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--repeat", type=int, default=3, help="rounds (with --compare)")
    parser.add_argument("--quick", action="store_true", help="a 3-setting grid, for CI")
    parser.add_argument("--compare", nargs="+", metavar="PYTHON", help="other interpreters to time")
    parser.add_argument("--no-self", action="store_true", help="with --compare: only the given interpreters")
    parser.add_argument("--json", action="store_true", help="one measurement as a JSON line")
    args = parser.parse_args()
    if args.compare:
        pythons = ([] if args.no_self else [sys.executable]) + args.compare
        compare(pythons, args)
        return
    result = measure(args.seeds, args.workers, args.quick)
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"{result['runs']} runs in {result['wall']:.2f} s, {result['cpu']:.2f} CPU s "
            f"({args.workers} workers, ilqg_rs at "
            f"{result['location']}); converged settings S {result['converged']['S']}, R {result['converged']['R']}; "
            f"{result['errors']} errors"
        )


if __name__ == "__main__":
    main()
