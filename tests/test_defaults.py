"""The defaults written out in the binding's signatures are the core's constants."""

from __future__ import annotations

import ast
import inspect
import re
from pathlib import Path

import ilqg_rs


def test_signature_defaults_are_the_papers_v_and_alpha() -> None:
    assert (ilqg_rs.DEFAULT_V, ilqg_rs.DEFAULT_ALPHA) == (0.1, 1e-7)
    for function in (ilqg_rs.fit, ilqg_rs.distance_cost, ilqg_rs._core.Learner):
        parameters = inspect.signature(function).parameters
        assert parameters["v"].default == ilqg_rs.DEFAULT_V, function
        assert parameters["alpha"].default == ilqg_rs.DEFAULT_ALPHA, function


def test_the_core_decides_the_defaults_of_a_learner() -> None:
    x0 = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]  # seven joints, as the iiwa's defaults were measured on
    state = ilqg_rs.Learner(x0, seed=0)
    assert state.u0.tolist() == x0 and (state.horizon, state.n_samples) == (3, 40)
    task = ilqg_rs.Learner(x0, cost_model="task", targets=[[0.0, 0.0, 0.0]], seed=0)
    assert (task.horizon, task.n_samples, task.line_search_factors) == (1, 8, [1.0, 0.25])
    assert (task.reuse, task.reuse_width, task.min_samples) == (1.0, 3.0, 3)
    assert (state.reuse, state.reuse_width, state.min_samples) == (0.0, 3.0, 3)
    assert (state.horizon_cost, state.score, state.action_unit.tolist()) == ("final", "final", [1.0] * 7)
    envelope = ilqg_rs.SafetyEnvelope([-5.0] * 7, [5.0] * 7)
    assert ilqg_rs.Learner(x0, envelope=envelope, seed=0).bounds.tolist() == [[-5.0, 5.0]] * 7
    # The batch follows the problem: three states, the quadratic's 10 parameters and 4 more.
    assert ilqg_rs.Learner(x0[:3], seed=0).n_samples == 14
    assert ilqg_rs.Learner(x0[:3], cost_model="task", targets=[[0.0, 0.0, 0.0]], seed=0).n_samples == 4


def test_noisy_measurements_resize_a_recommended_batch_only() -> None:
    x0 = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    state = ilqg_rs.Learner(x0, seed=0)
    state.noisy_measurements = True
    assert (state.n_samples, state.batch_size) == (60, 60)
    state.noisy_measurements = False
    assert state.n_samples == 40
    assert ilqg_rs.Learner(x0, seed=0, noisy_measurements=True).n_samples == 60
    assert ilqg_rs.Learner(x0, seed=0, n_samples=40, noisy_measurements=True).n_samples == 40
    task = ilqg_rs.Learner(x0, cost_model="task", targets=[[0.0, 0.0, 0.0]], seed=0, noisy_measurements=True)
    assert task.n_samples == 9
    # The flag and the recommendation travel with the learner.
    copy = ilqg_rs.Learner.__new__(ilqg_rs.Learner, [0.0])
    copy.__setstate__(state.__getstate__())
    copy.noisy_measurements = True
    assert copy.n_samples == 60


# The table of the Learner's fixed defaults against what states them: the constructor's runtime
# defaults, its signatures (the binding's and the stub's) and the docs' table (docs/method.md).

ROOT = Path(__file__).resolve().parents[1]
TABLE = ilqg_rs._core.LEARNER_DEFAULTS
# The constructor's arguments the core fills in (None in the signature), whose values the table holds.
DECIDED_BY_THE_CORE = {"reuse_width", "min_samples"}
# Defaults read back from a task-model learner (the other models keep no task).
TASK_ONLY = {"v", "alpha", "exploration_distance"}


def typed(values: dict[str, object]) -> dict[str, tuple[type, object]]:
    """Values with their types: 1 and 1.0, or True and 1, do not pass for each other."""
    return {name: (type(value), value) for name, value in values.items()}


def test_the_table_holds_the_fixed_defaults_of_the_constructor() -> None:
    assert TABLE.keys() >= {"cov_ini", "epsilon", "ridge", "v", "alpha", "bound_margin"}
    assert (TABLE["v"], TABLE["alpha"]) == (ilqg_rs.DEFAULT_V, ilqg_rs.DEFAULT_ALPHA)
    x0 = [1.0, 2.0, 3.0]
    state = ilqg_rs._core.Learner(x0)
    task = ilqg_rs._core.Learner(x0, cost_model="task", targets=[[0.0, 0.0, 0.0]])
    readback = {"epsilon": "epsilon_ini"}
    runtime = {name: getattr(task if name in TASK_ONLY else state, readback.get(name, name)) for name in TABLE}
    assert typed(runtime) == typed(TABLE)


def signature_defaults(parameters: dict[str, object]) -> dict[str, object]:
    """The defaults that are not None; those that are must be the core's."""
    for name in DECIDED_BY_THE_CORE:
        assert parameters[name] is None, name
    return {name: value for name, value in parameters.items() if value is not None}


def test_the_signatures_defaults_are_the_tables() -> None:
    expected = typed({name: value for name, value in TABLE.items() if name not in DECIDED_BY_THE_CORE})
    parameters = inspect.signature(ilqg_rs._core.Learner).parameters.values()
    runtime = {p.name: p.default for p in parameters if p.default is not inspect.Parameter.empty}
    assert typed(signature_defaults(runtime)) == expected
    stub = ast.parse((ROOT / "python" / "ilqg_rs" / "_core.pyi").read_text(encoding="utf-8"))
    (learner,) = (node for node in stub.body if isinstance(node, ast.ClassDef) and node.name == "Learner")
    (new,) = (node for node in learner.body if isinstance(node, ast.FunctionDef) and node.name == "__new__")
    arguments = new.args.args[len(new.args.args) - len(new.args.defaults) :]
    written = {a.arg: ast.literal_eval(d) for a, d in zip(arguments, new.args.defaults, strict=True)}
    assert written.keys() == runtime.keys()
    assert typed(signature_defaults(written)) == expected


def test_the_docs_table_of_defaults_is_the_cores() -> None:
    readme = (ROOT / "docs" / "method.md").read_text(encoding="utf-8")
    start, end = "<!-- learner-defaults: start -->", "<!-- learner-defaults: end -->"
    assert readme.count(start) == 1 and readme.count(end) == 1
    section = readme[readme.index(start) : readme.index(end)]
    rows = re.findall(r"^\| `(\w+)` \| `([^`]+)` \|$", section, flags=re.MULTILINE)
    stated = {name: ast.literal_eval(value) for name, value in rows}
    assert len(stated) == len(rows)
    assert typed(stated) == typed(TABLE)
