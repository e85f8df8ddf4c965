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
import inspect
import itertools
import json
import math
import multiprocessing
import os
import sys
import time
import warnings
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np

from ilqg_rs._core import DEFAULT_ALPHA, DEFAULT_V
from ilqg_rs._json import json_default, plain
from ilqg_rs.tables import count_converged, paper_table_i, style_table_i, summarize, table_i, to_latex, to_markdown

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
    "run_one",
    "style_table_i",
    "summarize",
    "table_i",
    "to_latex",
    "to_markdown",
]

#: The grid of the paper's Table I (four parameters, three values each): 3^4 = 81 settings.
PAPER_GRID: dict[str, list[float]] = {
    "cov_ini": [1.0, 10.0, 100.0],
    "v": [0.1, 1.0, 10.0],
    "epsilon": [1e2, 1e3, 1e4],
    "alpha": [1e-3, 1e-5, 1e-7],
}

#: The paper's chosen setting.
PAPER_CHOICE: dict[str, float] = {"cov_ini": 1.0, "v": DEFAULT_V, "epsilon": 1e4, "alpha": DEFAULT_ALPHA}

#: The outcome columns of a study's rows (after the parameters, ``situation`` and ``seed``).
RESULT_COLUMNS = (
    "converged",
    "iterations",
    "iterations_run",
    "initial_distance",
    "final_distance",
    "best_distance",
    "rollouts",
    "wall_time",
    "curve",
    "error",
)

_LEARN_PARAMETERS = ("v", "alpha", "tolerance", "max_iterations")
_RESERVED = ("situation", "seed")


class ResultsFileWarning(UserWarning):
    """A line of a study's results file that is not a finished run's row: it is skipped, and
    its run counts as not done (``run`` runs it again)."""


def _learner_parameters() -> tuple[str, ...]:
    from ilqg_rs import _core

    names = inspect.signature(_core.Learner).parameters
    return tuple(name for name in names if name not in ("x0", "seed", "v", "alpha"))


def _env_parameters() -> tuple[str, ...]:
    from ilqg_rs.envs import IiwaPositioning

    return tuple(inspect.signature(IiwaPositioning).parameters)


def _factory_parameters(factory: Any) -> tuple[str, ...] | None:
    """The keyword arguments an environment factory takes; None when it takes any (``**``)."""
    try:
        parameters = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):
        return None
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        return None
    return tuple(p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))


def _environments(env: Any, situations: Iterable[str] | None) -> tuple[dict[str, Any] | None, list[str] | None]:
    """``run``'s ``env`` as a mapping of names to factories (None: the iiwa), and the
    situations it implies."""
    if env is None:
        return None, None if situations is None else ([situations] if isinstance(situations, str) else list(situations))
    if isinstance(env, Mapping):
        factories = dict(env)
        if not factories:
            raise ValueError("env: expected at least one name -> factory")
    elif callable(env):
        factories = {getattr(env, "__name__", type(env).__name__): env}
    else:
        raise TypeError(
            f"env: expected a factory (callable) or a mapping of names to factories, got {type(env).__name__}"
        )
    for name, factory in factories.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"env: names must be non-empty strings, got {name!r}")
        if not callable(factory):
            raise TypeError(f"env: the factory of {name!r} is not callable ({type(factory).__name__})")
    if situations is None:
        return factories, list(factories)
    chosen = [situations] if isinstance(situations, str) else list(situations)
    unknown = [name for name in chosen if name not in factories]
    if unknown:
        raise ValueError(f"situations: {unknown} are not among the environments {sorted(factories)}")
    return factories, chosen


def _check_env_names(names: Iterable[str], factories: Mapping[str, Any]) -> None:
    """Every name of the grid is a Learner/learn argument or one every factory takes."""
    learner = set(_learner_parameters()) | set(_LEARN_PARAMETERS)
    for name in names:
        if name in _RESERVED:
            raise ValueError(f"grid: {name!r} is set by run(..., {name}s=...), not by the grid")
        if name in learner:
            continue
        for label, factory in factories.items():
            accepted = _factory_parameters(factory)
            if accepted is not None and name not in accepted:
                raise ValueError(
                    f"grid: unknown parameter {name!r}; expected a Learner argument, a learn/cost argument "
                    f"{list(_LEARN_PARAMETERS)} or an argument of the environment factory {label!r} {sorted(accepted)}"
                )


def _check_names(names: Iterable[str]) -> None:
    known = set(_learner_parameters()) | set(_LEARN_PARAMETERS) | set(_env_parameters())
    for name in names:
        if name in _RESERVED:
            raise ValueError(f"grid: {name!r} is set by run(..., {name}s=...), not by the grid")
        if name not in known:
            raise ValueError(
                f"grid: unknown parameter {name!r}; expected a Learner argument "
                f"{sorted(_learner_parameters())}, a learn/cost argument {list(_LEARN_PARAMETERS)} "
                f"or an environment option {sorted(_env_parameters())}"
            )


def expand(
    grid: Mapping[str, Sequence[Any]],
    seeds: int | Iterable[int] = 3,
    situations: Iterable[str] | None = None,
    fixed: Mapping[str, Any] | None = None,
    *,
    env: Any = None,
) -> list[dict[str, Any]]:
    """The runs of a study: the Cartesian product of the grid's values x seeds x situations.

    Args:
        grid: parameter name -> list of values (a scalar counts as one value).
        seeds: a count (``range(seeds)``) or the seeds themselves.
        situations: names for ``IiwaPositioning.situation`` (None: ``("S", "R")``), or, with
            ``env``, some of its names (None: all).
        fixed: parameters shared by every run (e.g. ``{"mode": "kinematic"}``).
        env: an environment factory or a mapping of names to factories (see the module
            docstring); None: the bundled iiwa.

    Returns:
        one dict per run: ``{"situation", "seed", **fixed, **grid point}``, in the order
        situation, grid (first key slowest), seed.

    Raises:
        ValueError: an unknown parameter name, ``situation``/``seed`` in the grid, a name in
            both ``grid`` and ``fixed``, an empty list of values, or a NaN or infinite value.
        TypeError: a value the results file cannot hold exactly (anything but numbers,
            strings, booleans, None, real arrays, and lists, tuples and dicts of them; e.g. a
            ``SafetyEnvelope``).
    """
    fixed = dict(fixed or {})
    grid = {
        name: list(values) if isinstance(values, (list, tuple, range, np.ndarray)) else [values]
        for name, values in grid.items()
    }
    factories, chosen = _environments(env, situations)
    if factories is None:
        _check_names(list(grid) + list(fixed))
    else:
        _check_env_names(list(grid) + list(fixed), factories)
    both = sorted(set(grid) & set(fixed))
    if both:
        raise ValueError(f"fixed: {both} are also in the grid")
    for name, values in grid.items():
        if not values:
            raise ValueError(f"grid: {name!r} has no values")
        for value in values:
            _check_value("grid", name, value)
    for name, value in fixed.items():
        _check_value("fixed", name, value)
    seeds = list(range(seeds)) if isinstance(seeds, (int, np.integer)) else [int(s) for s in seeds]
    situations = chosen if chosen is not None else ["S", "R"]
    if not seeds or not situations:
        raise ValueError("seeds, situations: expected at least one of each")
    names = list(grid)
    specs = []
    for situation in situations:
        for point in itertools.product(*(grid[name] for name in names)):
            for seed in seeds:
                specs.append({"situation": situation, "seed": seed, **fixed, **dict(zip(names, point, strict=True))})
    return specs


def _check_value(argument: str, name: str, value: Any, _depth: int = 0) -> None:
    """A parameter value the results file holds exactly, or a TypeError/ValueError naming it."""

    def refuse(why: str, error: type[Exception] = TypeError) -> Exception:
        return error(f"{argument}: {name!r} = {value!r}: {why}")

    if value is None or isinstance(value, (bool, str, int, np.bool_, np.integer)):
        return
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            raise refuse("the results file (JSON) has no NaN or infinity", ValueError)
        return
    if _depth > 32:
        raise refuse("nested too deeply")
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise refuse(f"expected an array of real numbers, got dtype {value.dtype}")
        if not np.all(np.isfinite(value)):
            raise refuse("the results file (JSON) has no NaN or infinity", ValueError)
        return
    if isinstance(value, (list, tuple)):
        for item in value:
            _check_value(argument, name, item, _depth + 1)
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise refuse(f"dict keys are strings in the results file, got {type(key).__name__}")
            _check_value(argument, name, item, _depth + 1)
        return
    raise refuse(
        f"a {type(value).__name__} cannot be written to the results file; expected numbers, strings, "
        "booleans, None, real arrays, or lists and dicts of them"
    )


def _key_value(value: Any) -> Any:
    # 1 and 1.0 are the same setting: numbers enter the key as floats.
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, list):
        return [_key_value(item) for item in value]
    if isinstance(value, dict):
        return {key: _key_value(item) for key, item in value.items()}
    return repr(value)


def run_key(spec: Mapping[str, Any]) -> str:
    """The identity of a run (its parameters, situation and seed) as a canonical string."""
    return json.dumps(_key_value(plain(dict(spec))), sort_keys=True)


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
    import ilqg_rs
    from ilqg_rs.envs import IiwaPositioning

    spec = dict(spec)
    row: dict[str, Any] = {**plain(spec), **dict.fromkeys(RESULT_COLUMNS)}
    row["converged"] = False
    start = time.perf_counter()
    try:
        learner_names = set(_learner_parameters())
        if factory is None:
            env_names = set(_env_parameters())
        else:  # what is neither the learner's nor learn's is the factory's
            env_names = set(spec) - learner_names - set(_LEARN_PARAMETERS) - set(_RESERVED)
        learner_options = {k: v for k, v in spec.items() if k in learner_names}
        learn_options = {k: v for k, v in spec.items() if k in _LEARN_PARAMETERS}
        env_options = {k: v for k, v in spec.items() if k in env_names}
        unknown = set(spec) - learner_names - env_names - set(_LEARN_PARAMETERS) - set(_RESERVED)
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
            learner = ilqg_rs.Learner(x0, seed=int(spec["seed"]), **learner_options)
            history = ilqg_rs.learn(env, learner, progress=False, **learn_options)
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


def load(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The rows of a study file (JSON lines), in file order; a missing file has none.

    Every line is checked (:func:`check_row`); a line that is not a finished run's row (a
    torn last line of a study killed while writing, bytes that are not UTF-8, not JSON, a
    JSON list, missing or mistyped columns, parameters that disagree with the key) is
    reported with a :class:`ResultsFileWarning` naming the file and the line, and skipped.
    """
    return _read(Path(path))[0]


def _read(path: Path) -> tuple[list[dict[str, Any]], int | None, bool]:
    """The valid rows; where the last line starts when it lacks its newline (None when the
    file ends with one); whether that line is a valid row. Warns for each bad line."""
    if not path.exists():
        return [], None, False
    data = path.read_bytes()
    rows: list[dict[str, Any]] = []
    start, unterminated, valid = 0, None, False
    for number, raw in enumerate(data.split(b"\n"), start=1):
        last = start + len(raw) == len(data)
        row, reason = _parse_line(raw, last)
        if row is not None:
            rows.append(row)
        elif reason is not None:
            warnings.warn(
                f"study file {str(path)!r} line {number}: {reason}; skipped, its run counts as not done",
                ResultsFileWarning,
                stacklevel=3,
            )
        if last and raw:
            unterminated, valid = start, row is not None
        start += len(raw) + 1
    return rows, unterminated, valid


class _NonFinite(ValueError):
    pass


def _refuse_constant(name: str) -> Any:
    raise _NonFinite(f"holds {name} (rows hold finite numbers)")


def _parse_line(raw: bytes, last: bool) -> tuple[dict[str, Any] | None, str | None]:
    """One line of a results file: ``(row, None)`` for a valid row, ``(None, reason)`` for a
    bad line, ``(None, None)`` for a blank one."""
    try:
        line = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        return None, f"not UTF-8 text (byte {error.start})"
    if not line.strip():
        return None, None
    try:
        row = json.loads(line, parse_constant=_refuse_constant)
    except _NonFinite as error:
        return None, str(error)
    except json.JSONDecodeError:
        return None, "an incomplete last line (the study stopped while writing it)" if last else "not JSON"
    except RecursionError:
        return None, "nested too deeply"
    reason = check_row(row)
    return (None, reason) if reason else (row, None)


def _is_count(value: Any) -> bool:
    return type(value) is int and value >= 0


def _is_distance(value: Any) -> bool:
    return type(value) in (int, float) and math.isfinite(value) and value >= 0


def check_row(row: Any) -> str | None:
    """What is wrong with ``row`` as a line of a results file, or None for a finished run's
    row: a JSON object with the run's ``key`` (which its parameters must give again) and
    every column of :data:`RESULT_COLUMNS` of the right type, consistent with each other."""
    if not isinstance(row, dict):
        return f"expected a JSON object, got {'a list' if isinstance(row, list) else type(row).__name__}"
    missing = [name for name in ("key", *_RESERVED, *RESULT_COLUMNS) if name not in row]
    if missing:
        return f"missing {missing}"
    if not isinstance(row["key"], str):
        return "'key' is not a string"
    parameters = {name: value for name, value in row.items() if name != "key" and name not in RESULT_COLUMNS}
    if run_key(parameters) != row["key"]:
        return "its parameters do not give its key"
    checks = {
        "converged": lambda v: isinstance(v, bool),
        "iterations": lambda v: v is None or _is_count(v),
        "iterations_run": lambda v: v is None or _is_count(v),
        "initial_distance": lambda v: v is None or _is_distance(v),
        "final_distance": lambda v: v is None or _is_distance(v),
        "best_distance": lambda v: v is None or _is_distance(v),
        "rollouts": lambda v: v is None or _is_count(v),
        "wall_time": _is_distance,
        "curve": lambda v: v is None or (isinstance(v, list) and all(_is_distance(d) for d in v)),
        "error": lambda v: v is None or isinstance(v, str),
    }
    for name, valid in checks.items():
        if not valid(row[name]):
            return f"{name!r} is {row[name]!r}"
    if row["error"] is not None:
        return "an error row that says converged" if row["converged"] else None
    outcome = ("iterations_run", "initial_distance", "final_distance", "best_distance", "rollouts", "curve")
    empty = [name for name in outcome if row[name] is None]
    if empty:
        return f"a finished run without {empty}"
    if len(row["curve"]) != row["iterations_run"] + 1:
        return f"'curve' has {len(row['curve'])} distances for {row['iterations_run']} iterations"
    if (row["iterations"] is None) == row["converged"]:
        return "'iterations' disagrees with 'converged'"
    return None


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


def _frame(rows: list[dict[str, Any]], columns: list[str]):
    import pandas as pd

    frame = pd.DataFrame(rows, columns=columns)
    frame["converged"] = frame["converged"].astype(bool)
    for column in ("iterations", "iterations_run", "rollouts"):
        frame[column] = pd.array(
            [None if v is None or (isinstance(v, float) and math.isnan(v)) else int(v) for v in frame[column]],
            dtype="Int64",
        )
    for column in ("initial_distance", "final_distance", "best_distance", "wall_time"):
        frame[column] = frame[column].astype(float)
    frame["error"] = frame["error"].astype(object).where(frame["error"].notna(), None)
    return frame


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
    factories, _ = _environments(env, situations)
    keys = [run_key(spec) for spec in specs]
    if len(set(keys)) != len(keys):
        raise ValueError("grid: the same run appears twice (repeated values?)")
    parameters = [name for name in specs[0] if name not in _RESERVED]
    columns = parameters + list(_RESERVED) + list(RESULT_COLUMNS)

    done: dict[str, dict[str, Any]] = {}
    unterminated, complete = None, False
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        wanted = set(keys)
        rows, unterminated, complete = _read(path)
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
    return _frame(rows, columns)
