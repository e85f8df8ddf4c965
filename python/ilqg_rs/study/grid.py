"""A study's runs: the grid expanded with seeds and situations into plain run specifications,
every name and value checked up front, and the key that identifies a run in a results file."""

from __future__ import annotations

import inspect
import itertools
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from ilqg_rs._json import plain

__all__ = [
    "LEARN_PARAMETERS",
    "RESERVED",
    "env_parameters",
    "environments",
    "expand",
    "learner_parameters",
    "run_key",
]

#: The study's parameters that go to ``learn`` (and the distance cost), not to the learner.
LEARN_PARAMETERS = ("v", "alpha", "tolerance", "max_iterations")
#: The columns every row has besides the parameters and the outcome.
RESERVED = ("situation", "seed")


def learner_parameters() -> tuple[str, ...]:
    """The ``Learner`` arguments a study may vary (all but ``x0``, ``seed``, ``v``, ``alpha``)."""
    from ilqg_rs import _core

    names = inspect.signature(_core.Learner).parameters
    return tuple(name for name in names if name not in ("x0", "seed", "v", "alpha"))


def env_parameters() -> tuple[str, ...]:
    """The options of the bundled iiwa's environment."""
    from ilqg_rs.envs import IiwaPositioning

    # Its __init__'s: the class's own signature is that of the __new__ that picks the torque mode.
    return tuple(name for name in inspect.signature(IiwaPositioning.__init__).parameters if name != "self")


def _factory_parameters(factory: Any) -> tuple[str, ...] | None:
    """The keyword arguments an environment factory takes; None when it takes any (``**``)."""
    try:
        parameters = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):
        return None
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        return None
    return tuple(p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))


def environments(env: Any, situations: Iterable[str] | None) -> tuple[dict[str, Any] | None, list[str] | None]:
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
    learner = set(learner_parameters()) | set(LEARN_PARAMETERS)
    for name in names:
        if name in RESERVED:
            raise ValueError(f"grid: {name!r} is set by run(..., {name}s=...), not by the grid")
        if name in learner:
            continue
        for label, factory in factories.items():
            accepted = _factory_parameters(factory)
            if accepted is not None and name not in accepted:
                raise ValueError(
                    f"grid: unknown parameter {name!r}; expected a Learner argument, a learn/cost argument "
                    f"{list(LEARN_PARAMETERS)} or an argument of the environment factory {label!r} {sorted(accepted)}"
                )


def _check_names(names: Iterable[str]) -> None:
    known = set(learner_parameters()) | set(LEARN_PARAMETERS) | set(env_parameters())
    for name in names:
        if name in RESERVED:
            raise ValueError(f"grid: {name!r} is set by run(..., {name}s=...), not by the grid")
        if name not in known:
            raise ValueError(
                f"grid: unknown parameter {name!r}; expected a Learner argument "
                f"{sorted(learner_parameters())}, a learn/cost argument {list(LEARN_PARAMETERS)} "
                f"or an environment option {sorted(env_parameters())}"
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
    factories, chosen = environments(env, situations)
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
