"""The Python face of the learner: the Rust state machine plus saving and loading.

The iteration itself lives in Rust (``ilqg_rs._core.Learner``); this subclass adds what
belongs to Python: files. A saved learner is a JSON document of plain numbers (exact: Python
writes floats with round-trip precision), versioned, safe to load, readable by eye. Saving
replaces the file at once (a crash while writing leaves the previous one); loading checks
every field and refuses anything else with a ``ValueError`` naming the file.
"""

from __future__ import annotations

import json
import os
from typing import Any

from ilqg_rs import _core
from ilqg_rs._json import from_json, to_json

_FORMAT = "ilqg_rs.Learner"


class Learner(_core.Learner):
    """KL-constrained iLQG on locally fitted models, driven by batches of rollouts.

    ``Learner(x0, horizon=None, n_samples=None, cov_ini=1.0, epsilon=1e4,
    step_rule="line_search", cost_model="state", seed=None, u0=None, ridge=1e-6, psd=True,
    margin=0.0, line_search_factors=None, line_search_grow=None, score="final", targets=None,
    v=0.1, alpha=1e-7, exploration_distance=100.0, bounds=None, bound_margin=1.0,
    envelope=None)``

    Args:
        x0: the start state ``(n,)`` (degrees for the iiwa).
        horizon, n_samples: ``T`` and ``N``; None takes the recommended values of the cost model
            (``"state"``/``"state_action"``: T = 3, N = 40; ``"task"``: T = 1, N = 9).
        cov_ini: the initial exploration variance ``S_t = cov_ini I`` (degrees²).
        epsilon: the initial KL bound.
        step_rule: ``"line_search"`` (default, measured best), ``"paper"`` or ``"gps"``.
        cost_model: ``"state"`` (the paper's quadratic fit of the measured cost in ``x``),
            ``"state_action"`` (in ``[x; u]``, ridge by GCV) or ``"task"`` (Gauss-Newton model
            of the known distance cost through regressed tool points; needs ``targets``).
        seed: the noise stream (``sample_noise``); None draws one, kept in ``seed``.
        u0: the initial mean command ``(m,)``; None means ``x0`` ("no move").
        ridge: the relative ridge of the regressions; psd: project fitted Hessians on the PSD cone.
        margin: the line search keeps a candidate only if it beats the current noise-free score
            by more than this (on a real arm: the measurement noise).
        line_search_factors, line_search_grow: candidate epsilons ``eps * factors`` and, while
            ``eps < epsilon``, ``min(grow * eps, epsilon)`` first; None takes the cost model's
            recommended values.
        score: ``"final"`` (the final cost ``c_T``, default) or ``"total"`` (``sum_t c_t``).
        targets: ``(P, 3)`` target points of the task model (mm); v, alpha: its distance cost.
        exploration_distance: the task model resets ``S = cov_ini min(1, d / this)^2 I`` after
            each accepted step (0 disables it).
        bounds: ``(m, 2)`` rows ``[low, high]`` of the commands (joint limits); the mean commands
            of every new controller stay ``bound_margin`` inside them. ``ilqg_rs.learn`` sets
            them from ``env.joint_limits`` when they are None.
        envelope: an ``ilqg_rs.SafetyEnvelope``: every controller the learner hands out
            (``controller``, ``candidates``) applies it in ``act``, and the mean commands stay
            inside its box (``max_step`` and ``max_distance`` too) at each step.

    Protocol (``ilqg_rs.learn`` runs it for you):

    1. roll out ``learner.controller`` ``N`` times with noise ``learner.sample_noise()``
       ``(N, T, m)`` and call ``learner.tell(states (N, T+1, n), actions (N, T, m),
       costs (N, T+1))`` (the task model also takes ``tool_points (N, T+1, P, 3)``);
    2. with ``step_rule="line_search"``, run ``learner.candidates`` once each without noise,
       in order, until ``learner.evaluation_complete(costs)`` says enough, and call
       ``learner.evaluate(costs (C, T+1))`` (the task model also takes their ``states`` and
       ``tool_points``).

    Pickling and ``copy.deepcopy`` round-trip exactly; ``save``/``load`` write JSON.
    """

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes the whole learner state to ``path`` (JSON).

        The document goes to a temporary file next to ``path`` that then replaces it: an
        interrupted save leaves the previous file (or none), never a torn one.
        """
        text = json.dumps({"format": _FORMAT, "state": to_json(self.__getstate__())}, allow_nan=False)
        temporary = f"{os.fspath(path)}.{os.getpid()}.tmp"
        try:
            with open(temporary, "w", encoding="utf-8") as handle:
                handle.write(text)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(temporary, path)
        except BaseException:
            if os.path.exists(temporary):
                os.unlink(temporary)
            raise

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Learner:
        """Reads a learner written by ``save``; every field is checked.

        Raises:
            OSError: the file cannot be read (``FileNotFoundError``, ...).
            ValueError: the file is not a saved learner (not UTF-8, not JSON, another
                format, missing or unknown entries) or its state is not a valid one (an
                unknown version, a bad field, parts that disagree): the message names the
                file and what is wrong.
        """
        state = _read_state(path)
        learner = cls.__new__(cls, [0.0])  # every field, x0 included, comes from the state
        try:
            learner.__setstate__(state)
        except ValueError as error:
            raise ValueError(f"path: {os.fspath(path)!r} holds no valid learner: {error}") from None
        return learner


def _read_state(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``state`` of a saved learner's document, or a ``ValueError`` naming the file."""
    name = os.fspath(path)

    def refuse(reason: str) -> ValueError:
        return ValueError(f"path: {name!r} is not a saved ilqg_rs.Learner: {reason}")

    with open(path, "rb") as handle:
        data = handle.read()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise refuse(f"not UTF-8 text (byte {error.start})") from None
    try:
        document = json.loads(text)
    except json.JSONDecodeError as error:
        raise refuse(f"not JSON ({error.msg} at line {error.lineno}, column {error.colno})") from None
    except RecursionError:
        raise refuse("nested too deeply") from None
    if not isinstance(document, dict):
        raise refuse(f"expected a JSON object, got {type(document).__name__}")
    if document.get("format") != _FORMAT:
        raise refuse(f"'format' is {document.get('format')!r}, expected {_FORMAT!r}")
    if set(document) != {"format", "state"}:
        missing, unknown = {"format", "state"} - set(document), set(document) - {"format", "state"}
        raise refuse(f"missing {sorted(missing)}" if missing else f"unknown entries {sorted(unknown)}")
    try:
        state = from_json(document["state"])
    except ValueError as error:
        raise refuse(str(error)) from None
    except RecursionError:
        raise refuse("nested too deeply") from None
    if not isinstance(state, dict):
        raise refuse(f"'state' is {type(state).__name__}, expected a JSON object")
    return state
