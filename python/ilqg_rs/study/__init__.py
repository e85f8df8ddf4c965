"""Parameter studies: a grid of settings x seeds x situations, run in parallel, resumable.

Notation: state ``x`` (n), action ``u`` (m), horizon ``T``, samples ``N``.

A study is the Cartesian product of a grid (parameter name -> list of values) with seeds and
situations (the paper's ``"S"`` and ``"R"`` of :class:`ilqg_rs.envs.IiwaPositioning`). Each run
builds the environment and an :class:`ilqg_rs.Learner` from plain parameters and calls
:func:`ilqg_rs.learn`; its outcome is one row of a pandas DataFrame. A parameter may be

* any ``Learner`` argument but ``x0`` and ``seed``: ``cov_ini``, ``epsilon``, ``step_rule``,
  ``cost_model``, ``horizon``, ``n_samples``, ``ridge``, ``psd``, ``margin``, ...;
* any cost or ``learn`` argument: ``v``, ``alpha``, ``tolerance``, ``max_iterations`` (with
  ``cost_model="task"``, ``v`` and ``alpha`` go to the Learner too);
* any option of the environment: ``mode`` (``"kinematic"`` or ``"physics"``), ``settle_time``,
  ``tcp_offset``, ...

Any environment instead of the iiwa: ``run(..., env=factory)`` or ``env={"name": factory,
...}``. A factory is called with the grid's environment options as keyword arguments (the names
its signature takes) and returns an :class:`ilqg_rs.Environment` (with ``x0``, else its
``reset()`` is the learner's start; ``target_points`` for the task model); the rows'
``situation`` column holds your names (a single factory's name is its ``__name__``). With a
process pool the factories must pickle (module-level functions or classes, not lambdas); build
a Gymnasium environment inside such a function and return ``ilqg_rs.envs.from_gymnasium(...)``.

Runs go through any ``concurrent.futures.Executor`` (a process pool over all cores by default)
or a Dask ``distributed.Client``. Rows are appended to a JSON-lines file as each run ends, so
an interrupted study resumes where it stopped; a run that raises becomes a row with its error.
The file is read back line by line and every line checked: a line that is not a finished
run's row (torn, not JSON, of the wrong shape, types or parameters) is reported with a
:class:`ResultsFileWarning` and its run counts as not done. Parameter values are plain values
(numbers, strings, booleans, None, lists and dicts of them), so that the file holds them
exactly; anything else is refused up front.

Rendering lives in :mod:`ilqg_rs.tables`, re-exported here: :func:`table_i` is the paper's
Table I (per ``cov_ini`` block, rows ``v`` x ``epsilon``, columns ``alpha``), :func:`to_markdown`
and :func:`style_table_i` render it, :func:`summarize` and :func:`count_converged` aggregate the
seeds; ``ilqg_rs.plot.success_heatmap`` and ``ilqg_rs.plot.parameter_curves`` draw the figures.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import os
import sys
import time
import warnings
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from ilqg_rs._json import json_default, plain
from ilqg_rs.study.grid import (
    LEARN_PARAMETERS,
    RESERVED,
    env_parameters,
    environments,
    expand,
    learner_parameters,
    run_key,
)
from ilqg_rs.study.results import ResultsFileWarning, check_row, load, read, to_frame
from ilqg_rs.tables import (
    PAPER_CHOICE,
    PAPER_GRID,
    RESULT_COLUMNS,
    count_converged,
    paper_table_i,
    style_table_i,
    summarize,
    table_i,
    to_latex,
    to_markdown,
)

__all__ = [
    "PAPER_CHOICE",
    "PAPER_GRID",
    "RESULT_COLUMNS",
    "ResultsFileWarning",
    "check_row",
    "count_converged",
    "expand",
    "load",
    "paper_table_i",
    "run",
    "run_key",
    "run_one",
    "style_table_i",
    "summarize",
    "table_i",
    "to_latex",
    "to_markdown",
]


def run_one(spec: Mapping[str, Any], factory: Any = None) -> dict[str, Any]:
    """Runs one setting; never raises for a failing run (the row carries the error).

    Module-level and built from plain values so that it pickles to any worker.

    Args:
        spec: ``situation``, ``seed`` and the parameters (see the module docstring).
        factory: the environment factory of this run (called with the spec's environment
            options); None: ``IiwaPositioning.situation(spec["situation"], ...)``.

    Returns:
        the row: the spec's items, then ``converged``, ``iterations`` (to the tolerance; None
        when not converged), ``iterations_run``, ``initial_distance``, ``final_distance``,
        ``best_distance`` (mm), ``rollouts``, ``wall_time`` (s), ``curve`` (the noise-free
        distance before the first and after each iteration, mm, a list) and ``error`` (None or
        ``"ExceptionType: message"``).
    """
    from ilqg_rs.envs import IiwaPositioning
    from ilqg_rs.learner import Learner
    from ilqg_rs.loop import learn

    spec = dict(spec)
    row: dict[str, Any] = {**plain(spec), **dict.fromkeys(RESULT_COLUMNS)}
    row["converged"] = False
    start = time.perf_counter()
    try:
        learner_names = set(learner_parameters())
        if factory is None:
            env_names = set(env_parameters())
        else:  # what is neither the learner's nor learn's is the factory's
            env_names = set(spec) - learner_names - set(LEARN_PARAMETERS) - set(RESERVED)
        learner_options = {k: v for k, v in spec.items() if k in learner_names}
        learn_options = {k: v for k, v in spec.items() if k in LEARN_PARAMETERS}
        env_options = {k: v for k, v in spec.items() if k in env_names}
        unknown = set(spec) - learner_names - env_names - set(LEARN_PARAMETERS) - set(RESERVED)
        if unknown:
            raise ValueError(f"unknown parameters {sorted(unknown)}")
        if factory is not None:
            env = factory(**env_options)
        else:
            if env_options.get("mode") == "physics":
                # The study runs in parallel over runs: one simulation thread per run.
                env_options.setdefault("n_threads", 1)
            env = IiwaPositioning.situation(spec["situation"], **env_options)
        try:
            if learner_options.get("cost_model") == "task":
                learner_options.setdefault("targets", env.target_points)
                for name in ("v", "alpha"):
                    if name in learn_options:
                        learner_options[name] = learn_options[name]
            x0 = getattr(env, "x0", None)
            x0 = env.reset() if x0 is None else x0
            learner = Learner(x0, seed=int(spec["seed"]), **learner_options)
            history = learn(env, learner, progress=False, **learn_options)
        finally:
            close = getattr(env, "close", None)
            if close is not None:
                close()
        row.update(
            converged=bool(history.converged),
            iterations=history.iterations if history.converged else None,
            iterations_run=history.iterations,
            initial_distance=float(history.initial_distance),
            final_distance=float(history.final_distance),
            best_distance=float(history.best_distance),
            rollouts=int(history.rollouts),
            curve=[float(d) for d in history.distances],
        )
    except Exception as exc:  # a failing run is a row, never a lost study
        row["error"] = f"{type(exc).__name__}: {exc}"
    row["wall_time"] = time.perf_counter() - start
    return row


def _main_is_importable() -> bool:
    """Whether worker processes can set up the ``__main__`` module: it was run with ``-m``,
    from a file that exists, or has no file at all (an interactive session, a notebook,
    ``python -c``). A script read from standard input (``python - < script.py``) has the file
    ``<stdin>``, which a worker cannot run."""
    main = sys.modules.get("__main__")
    if main is None or getattr(getattr(main, "__spec__", None), "name", None):
        return True
    file = getattr(main, "__file__", None)
    if file is None:
        return True
    origin = multiprocessing.process.ORIGINAL_DIR  # type: ignore[attr-defined]
    return os.path.isfile(os.path.join(origin, file) if origin and not os.path.isabs(file) else file)


def _default_executor(max_workers: int | None) -> cf.Executor:
    workers = max_workers or os.cpu_count() or 1
    if not _main_is_importable():
        warnings.warn(
            "study.run: worker processes cannot import the main module (a script read from standard "
            "input?); the runs go to threads of this process instead. Run the script from a file, or "
            "pass executor=..., for processes.",
            RuntimeWarning,
            stacklevel=3,
        )
        return cf.ThreadPoolExecutor(max_workers=workers)
    # forkserver/spawn: no fork() of a multi-threaded parent (Rust, MuJoCo, Jupyter threads).
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(method))


def _as_executor(executor: Any) -> cf.Executor:
    if isinstance(executor, cf.Executor):
        return executor
    if hasattr(executor, "get_executor") and hasattr(executor, "submit"):
        # A Dask distributed.Client: its concurrent.futures face. pure=False: every run is
        # executed, its wall time measured.
        return executor.get_executor(pure=False)
    raise TypeError(f"executor: expected a concurrent.futures.Executor or a Dask Client, got {type(executor).__name__}")


def run(
    grid: Mapping[str, Sequence[Any]],
    seeds: int | Iterable[int] = 3,
    situations: Iterable[str] | None = None,
    executor: Any = None,
    path: str | os.PathLike[str] | None = None,
    *,
    env: Any = None,
    fixed: Mapping[str, Any] | None = None,
    max_workers: int | None = None,
    progress: bool = True,
    retry_errors: bool = False,
):
    """Runs a parameter study and returns one row per run (a pandas DataFrame).

    Args:
        grid: parameter name -> list of values (see the module docstring for the names).
        seeds: a count (seeds ``0 .. seeds-1``) or the seeds; the Learner's noise seed.
        situations: ``"S"``, ``"R"`` (``IiwaPositioning.situation``; None: both), or with
            ``env`` some of its names (None: all).
        executor: a ``concurrent.futures.Executor`` (thread or process pool, a Dask
            ``client.get_executor()``) or a Dask ``distributed.Client``; None: a process pool
            of ``max_workers`` (default all cores), shut down at the end; a thread pool, with
            a ``RuntimeWarning``, when worker processes could not import the main module (a
            script read from standard input).
        path: a JSON-lines file; each finished run is appended at once, and the runs already
            in the file are not run again (resume). Each line is checked: a bad one is
            reported (:class:`ResultsFileWarning`) and its run run again; a torn last line is
            cut off before the first new row is appended. None: nothing is written.
        env: an environment factory, or a mapping of names to factories, instead of the
            bundled iiwa; the names label the rows (``situation``). See the module docstring.
        fixed: parameters shared by all runs, recorded in every row (e.g. ``{"mode":
            "kinematic"}``).
        max_workers: the default pool's size.
        progress: a tqdm bar over the runs.
        retry_errors: run again the runs whose row in ``path`` carries an error.

    Returns:
        a DataFrame in the order of :func:`expand`: the parameters, ``situation``, ``seed``,
        then :data:`RESULT_COLUMNS` (``iterations`` is the iterations to the tolerance,
        ``<NA>`` when not converged; ``curve`` a list of distances in mm). Runs whose worker
        failed outside the run (a crashed process) have an ``error`` too but are not written
        to ``path``, so a rerun tries them again.

    Raises:
        ValueError: a bad grid (see :func:`expand`).
        TypeError: an executor of another kind, a parameter value the results file cannot
            hold (see :func:`expand`), or an ``env`` that is not a factory.
    """
    specs = expand(grid, seeds=seeds, situations=situations, fixed=fixed, env=env)
    factories, _ = environments(env, situations)
    keys = [run_key(spec) for spec in specs]
    if len(set(keys)) != len(keys):
        raise ValueError("grid: the same run appears twice (repeated values?)")
    parameters = [name for name in specs[0] if name not in RESERVED]
    columns = parameters + list(RESERVED) + list(RESULT_COLUMNS)

    done: dict[str, dict[str, Any]] = {}
    unterminated, complete = None, False
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        wanted = set(keys)
        rows, unterminated, complete = read(path)
        for row in rows:
            key = row["key"]
            if key in wanted and not (retry_errors and row["error"]):
                done[key] = row
    todo = [(key, spec) for key, spec in zip(keys, specs, strict=True) if key not in done]

    results: dict[str, dict[str, Any]] = dict(done)
    own = executor is None
    pool = _default_executor(max_workers) if own and todo else (None if own else _as_executor(executor))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(specs), initial=len(done), desc="study", unit="run")
    handle = None
    if path is not None and todo:
        if unterminated is not None and not complete:
            os.truncate(path, unterminated)  # the torn last line (reported above): its run is run again
        handle = path.open("a", encoding="utf-8")
        if unterminated is not None and complete:
            handle.write("\n")  # a valid last line without its newline
    futures: dict[cf.Future, tuple[str, dict[str, Any]]] = {}
    try:
        for key, spec in todo:
            assert pool is not None  # made above whenever there is something to run
            if factories is None:
                futures[pool.submit(run_one, spec)] = (key, spec)
            else:
                futures[pool.submit(run_one, spec, factories[spec["situation"]])] = (key, spec)
        for future in cf.as_completed(futures):
            key, spec = futures[future]
            try:
                row = future.result()
                stored = True
            except Exception as exc:  # the worker died, the task could not be sent, ...
                message = f"{type(exc).__name__}: {exc}"
                if isinstance(exc, BrokenProcessPool):
                    message += (
                        " (a worker crashed, or could not start: a script must call "
                        "study.run under `if __name__ == '__main__':`)"
                    )
                row = {
                    **plain(spec),
                    **dict.fromkeys(RESULT_COLUMNS),
                    "converged": False,
                    "error": message,
                }
                stored = False
            results[key] = row
            if handle is not None and stored:
                handle.write(json.dumps({"key": key, **row}, allow_nan=False, default=json_default) + "\n")
                handle.flush()
            if bar is not None:
                bar.update(1)
                ok = sum(1 for r in results.values() if r.get("converged"))
                bar.set_postfix(converged=f"{ok}/{len(results)}", refresh=False)
    except BaseException:
        for future in futures:
            future.cancel()
        raise
    finally:
        if handle is not None:
            handle.close()
        if bar is not None:
            bar.close()
        if own and pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    rows = []
    for key in keys:
        row = {name: value for name, value in results[key].items() if name != "key"}
        rows.append(row)
    return to_frame(rows, columns)
