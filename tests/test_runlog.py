"""Runs that lose nothing: ``learn(..., log=path)`` writes every rollout and update, and resumes
after a crash or a dropped link without repeating completed rollouts; a log resumes only the run
that wrote it, survives a torn last line, is locked against a second writer and is checked
record by record."""

import json
import math
import os
import re
import tempfile
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ilqg_rs
from ilqg_rs.arm import ArmConnectionError, ArmStartMismatch, FakeKstServer, KstArm
from ilqg_rs.envs import R_TCP_OFFSET, IiwaPositioning
from ilqg_rs.runlog import RunLog, RunLogLocked, RunLogRepaired, environment_identity
from ilqg_rs.runlog.records import seal as _seal
from lock_holder import lock_held_by_another_process


class Crash(Exception):
    pass


class Flaky:
    """A reset/step environment (no batched path) that dies after ``budget`` moves; it counts
    its resets and moves."""

    def __init__(self, budget, env=None):
        self.env = IiwaPositioning.situation("R") if env is None else env
        self.budget, self.moves, self.resets = budget, 0, 0
        self.state_dim, self.action_dim = self.env.state_dim, self.env.action_dim
        self.joint_limits, self.target_points = self.env.joint_limits, self.env.target_points

    def reset(self):
        self.resets += 1
        return self.env.reset()

    def step(self, u):
        if self.moves >= self.budget:
            raise Crash()
        self.moves += 1
        return self.env.step(u)

    def distance(self, x):
        return self.env.distance(x)

    def tool_points(self, x):
        return self.env.tool_points(x)


class Identified(Flaky):
    """A Flaky environment that identifies itself like the environment it wraps."""

    def identity(self):
        return self.env.identity()


def learner(cost_model, seed=3, env=None):
    env = IiwaPositioning.situation("R") if env is None else env
    options = {"targets": env.target_points} if cost_model == "task" else {}
    return ilqg_rs.Learner(env.x0, cost_model=cost_model, seed=seed, **options)


def run_until_done(path, cost_model, budget):
    """Reruns learn() on a fresh crashing environment until it finishes; counts the moves."""
    moves = crashes = 0
    while True:
        env = Flaky(budget)
        try:
            history = ilqg_rs.learn(env, learner(cost_model), progress=False, log=path)
            return history, moves + env.moves, crashes
        except Crash:
            moves += env.moves
            crashes += 1


def quietly(function, *args, **kwargs):
    """``function(*args, **kwargs)`` with the run log's repair warnings recorded, not raised."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RunLogRepaired)
        result = function(*args, **kwargs)
    return result, [w for w in caught if issubclass(w.category, RunLogRepaired)]


@pytest.mark.parametrize("cost_model,budget", [("task", 13), ("state", 97)])
def test_a_crashing_run_resumes_to_the_same_history(tmp_path, cost_model, budget):
    reference_env = Flaky(10**9)
    reference = ilqg_rs.learn(reference_env, learner(cost_model), progress=False)
    history, moves, crashes = run_until_done(tmp_path / "run.jsonl", cost_model, budget)
    assert crashes >= 2
    assert history.converged and reference.converged
    assert history.rows == reference.rows  # the same iterations, distances and rollout counts
    horizon = reference.settings["horizon"]
    # Completed rollouts are never repeated: only the rollout in progress at each crash is.
    assert reference_env.moves <= moves <= reference_env.moves + crashes * (horizon - 1)


def test_the_log_holds_every_rollout_and_the_learner_after_each_update(tmp_path):
    path = tmp_path / "run.jsonl"
    env = Identified(10**9)
    history = ilqg_rs.learn(env, learner("task"), progress=False, log=path)
    records = RunLog(path).records
    assert records[0]["kind"] == "start" and records[0]["identity"] == env.env.identity()
    assert records[0]["settings"] == history.settings
    rollouts = [r for r in records if r["kind"] == "rollout"]
    assert len(rollouts) == history.rollouts
    updates = [r for r in records if r["kind"] == "update"]
    assert [u["row"] for u in updates] == history.rows
    final = ilqg_rs.Learner(np.zeros(7))
    final.__setstate__(updates[-1]["learner"])
    assert final.iteration == history.iterations


def test_resuming_a_finished_run_runs_nothing(tmp_path):
    path = tmp_path / "run.jsonl"
    first = ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False, log=path)
    idle = Flaky(0)  # any move would raise
    again = ilqg_rs.learn(idle, learner("task"), progress=False, log=path)
    assert again.rows == first.rows and again.converged


# ------------------------------------------------------------------ a torn last line


def test_a_torn_last_line_is_removed_and_the_log_stays_resumable(tmp_path):
    path = tmp_path / "run.jsonl"
    reference = ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False)
    with pytest.raises(Crash):
        ilqg_rs.learn(Flaky(20), learner("task"), progress=False, log=path)
    intact = path.read_bytes()
    fragment = b'{"kind": "rollout", "phase": "bat'
    path.write_bytes(intact + fragment)  # the process died mid-write
    reader = RunLog(path)  # reading ignores the fragment and changes nothing
    assert reader.torn == len(fragment) and path.read_bytes() == intact + fragment
    # The first resume removes the fragment (and says so) before it appends anything ...
    repaired = f"removed a torn last line \\({len(fragment)} bytes"
    with pytest.warns(RunLogRepaired, match=repaired), pytest.raises(Crash):
        ilqg_rs.learn(Flaky(7), learner("task"), progress=False, log=path)
    data = path.read_bytes()
    assert data.startswith(intact) and data.endswith(b"\n")
    assert all(json.loads(line) for line in data.splitlines())  # the fragment is gone: every line is JSON
    # ... so the next resume reads every line and finishes the run as if nothing happened.
    history, _, _ = run_until_done(path, "task", 10**9)
    assert history.rows == reference.rows


def test_a_complete_last_record_without_its_newline_is_kept(tmp_path):
    path = tmp_path / "run.jsonl"
    reference = ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False)
    with pytest.raises(Crash):
        ilqg_rs.learn(Flaky(20), learner("task"), progress=False, log=path)
    path.write_bytes(path.read_bytes().rstrip(b"\n"))  # cut exactly before the last newline
    records = len(RunLog(path).records)
    history, repairs = quietly(ilqg_rs.learn, Flaky(10**9), learner("task"), progress=False, log=path)
    assert repairs == [] and history.rows == reference.rows
    assert len(RunLog(path).records) > records


# ------------------------------------------------------------------ a log resumes only its own run


def test_a_log_of_another_learner_is_refused(tmp_path):
    path = tmp_path / "run.jsonl"
    with pytest.raises(Crash):
        ilqg_rs.learn(Flaky(20), learner("task", seed=3), progress=False, log=path)
    before = path.read_bytes()
    env = Flaky(20)
    with pytest.raises(ValueError, match=r"holds another run.*learner\.seed: logged 3, now 4"):
        ilqg_rs.learn(env, learner("task", seed=4), progress=False, log=path)
    assert env.resets == 0 and path.read_bytes() == before


def _situation_s(**options):
    return IiwaPositioning.situation("S", **options)


@pytest.mark.parametrize(
    "other,learn_options,named",
    [
        (dict(target=np.array([400.0, 400.0, 400.0])), {}, "target: logged [500.0, 500.0, 500.0], now [400.0, 400.0"),
        (dict(mode="physics", n_threads=1), {}, 'mode: logged "kinematic", now "physics"'),
        ({}, dict(v=5.0), "settings.v: logged 0.1, now 5.0"),
        ({}, dict(alpha=1e-3), "settings.alpha"),
        (dict(tcp_offset=10.0), {}, "tool_offsets"),
    ],
)
def test_a_log_of_another_environment_or_settings_is_refused_before_anything_moves(
    tmp_path, other, learn_options, named
):
    """The state model's learner knows nothing of the target, the mode or v: the run log's
    record of the environment and the settings refuses what the learner's configuration
    cannot."""
    path = tmp_path / "run.jsonl"
    first = Identified(150, _situation_s())
    with pytest.raises(Crash):
        ilqg_rs.learn(first, learner("state", env=first.env), progress=False, log=path)
    before = path.read_bytes()
    second = Identified(10**9, _situation_s(**other))
    with pytest.raises(ValueError, match="holds another run") as refused:
        ilqg_rs.learn(second, learner("state", env=second.env), progress=False, log=path, **learn_options)
    assert named in str(refused.value)
    assert second.resets == 0 and second.moves == 0  # refused before the first reset
    assert path.read_bytes() == before
    second.env.close()


def test_an_environment_without_identity_is_identified_by_its_protocol(tmp_path):
    path = tmp_path / "run.jsonl"
    with pytest.raises(Crash):
        ilqg_rs.learn(Flaky(20), learner("task"), progress=False, log=path)
    logged = RunLog(path).start["identity"]
    assert logged == environment_identity(Flaky(0))
    assert logged["environment"].endswith("Flaky") and logged["tool_points"] is True
    narrower = Flaky(10**9)
    narrower.joint_limits = narrower.joint_limits * 0.9
    lrn = learner("task")
    lrn.bounds = Flaky(0).joint_limits  # the same learner: only the environment differs
    with pytest.raises(ValueError, match="joint_limits: logged"):
        ilqg_rs.learn(narrower, lrn, progress=False, log=path)
    assert narrower.resets == 0


# ------------------------------------------------------------------ one writer at a time


class Meddler(Flaky):
    """Tries, during its own run's first move, to run a second learn() on the same log."""

    def __init__(self, path):
        super().__init__(10**9)
        self.path, self.attempt, self.intruder = path, None, None

    def step(self, u):
        if self.attempt is None:
            self.intruder = Flaky(10**9)
            try:
                ilqg_rs.learn(self.intruder, learner("task"), progress=False, log=self.path)
                self.attempt = "ran"
            except RunLogLocked as exc:
                self.attempt = exc
        return super().step(u)


def test_a_second_writer_fails_at_once_and_the_first_run_is_unharmed(tmp_path):
    path = tmp_path / "run.jsonl"
    reference = ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False)
    env = Meddler(path)
    history = ilqg_rs.learn(env, learner("task"), progress=False, log=path)
    assert isinstance(env.attempt, RunLogLocked) and "being written by another run" in str(env.attempt)
    assert env.intruder.resets == 0 and env.intruder.moves == 0
    assert history.rows == reference.rows
    iterations = [r["iteration"] for r in RunLog(path).records if r["kind"] == "update"]
    assert iterations == list(range(1, history.iterations + 1))


class ResetMeddler(Flaky):
    """Tries, during its own run's first reset (the move to the start), to run a second
    learn() on the same log: the first run holds the lock before anything moves."""

    def __init__(self, path):
        super().__init__(10**9)
        self.path, self.attempt, self.intruder = path, None, None

    def reset(self):
        if self.attempt is None:
            self.intruder = Flaky(10**9)
            try:
                ilqg_rs.learn(self.intruder, learner("task"), progress=False, log=self.path)
                self.attempt = "ran"
            except RunLogLocked as exc:
                self.attempt = exc
        return super().reset()


def test_the_log_is_locked_before_the_first_reset_so_the_loser_never_moves(tmp_path):
    path = tmp_path / "run.jsonl"
    env = ResetMeddler(path)
    history = ilqg_rs.learn(env, learner("task"), progress=False, log=path)
    assert isinstance(env.attempt, RunLogLocked)
    assert env.intruder.resets == 0 and env.intruder.moves == 0  # the loser did not move to the start
    assert history.converged and RunLog(path).start is not None


def test_a_log_held_open_by_the_caller_is_used_and_left_locked(tmp_path):
    path = tmp_path / "run.jsonl"
    with RunLog(path, write=True) as held:
        history = ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False, log=held)
        assert held.is_locked() is False and RunLog(path).is_locked()  # still held by this caller
        other = Flaky(10**9)
        with pytest.raises(RunLogLocked):
            ilqg_rs.learn(other, learner("task"), progress=False, log=path)
        assert other.resets == 0
    assert [r["iteration"] for r in RunLog(path).records if r["kind"] == "update"] == [
        row["iteration"] for row in history.rows
    ]
    with pytest.raises(ValueError, match="open to read only"):
        ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False, log=RunLog(path))


def test_a_log_locked_by_another_process_is_refused(tmp_path):
    path = tmp_path / "run.jsonl"
    with lock_held_by_another_process(path):
        env = Flaky(10**9)
        with pytest.raises(RunLogLocked):
            ilqg_rs.learn(env, learner("task"), progress=False, log=path)
        assert env.resets == 0
    assert ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False, log=path).converged


# ------------------------------------------------------------------ every record checked


def test_a_file_that_is_not_a_log_is_refused(tmp_path):
    path = tmp_path / "notes.jsonl"
    path.write_text(json.dumps({"hello": 1}) + "\n")
    with pytest.raises(ValueError, match="line 1 is not an ilqg_rs run log record"):
        ilqg_rs.learn(Flaky(20), learner("task"), progress=False, log=path)


@pytest.fixture(scope="module")
def real_log(tmp_path_factory):
    """The lines of a finished task-model run's log."""
    path = tmp_path_factory.mktemp("log") / "run.jsonl"
    ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False, log=path)
    return path.read_text().splitlines()


def _find(lines, kind, last=False):
    """The index and record of the first (or last) record of ``kind``."""
    order = range(len(lines) - 1, -1, -1) if last else range(len(lines))
    for i in order:
        record = json.loads(lines[i])
        if record["kind"] == kind:
            return i, record
    raise AssertionError(kind)


def _replace(lines, kind, change, last=False):
    """``lines`` with the first (last) record of ``kind`` changed, and that line's number."""
    i, record = _find(lines, kind, last)
    changed = change(record)
    return [*lines[:i], changed if isinstance(changed, str) else resealed(changed), *lines[i + 1 :]], i + 1


def resealed(record):
    """The line of an edited record with its checksum made again (the semantic checks then
    decide, not the checksum)."""
    return _seal(json.dumps({key: value for key, value in record.items() if key != "crc32"}))


def _without_first_rollout(lines):
    """The first batch rollout removed: the 'told' record then comes before its whole batch."""
    i, _ = _find(lines, "rollout")
    shorter = [*lines[:i], *lines[i + 1 :]]
    return shorter, _find(shorter, "told")[0] + 1


def _edit(record, **fields):
    return {**record, **fields}


BROKEN = {
    "a list": lambda lines: _replace(lines, "told", lambda r: "[1, 2, 3]"),
    "a rollout's states of another shape": lambda lines: _replace(
        lines, "rollout", lambda r: _edit(r, states={"__array__": [[0.0] * 7], "shape": [1, 7]})
    ),
    "an array tag that does not decode": lambda lines: _replace(
        lines, "rollout", lambda r: _edit(r, actions={"__array__": [1.0, 2.0], "shape": [5, 5]})
    ),
    "states that are not an array": lambda lines: _replace(lines, "rollout", lambda r: _edit(r, states="x")),
    "no row in an update": lambda lines: _replace(lines, "update", lambda r: _edit(r, row=None)),
    "an unknown kind": lambda lines: _replace(lines, "told", lambda r: _edit(r, kind="note")),
    "an unknown phase": lambda lines: _replace(lines, "rollout", lambda r: _edit(r, phase="warmup")),
    "an iteration out of order": lambda lines: _replace(lines, "rollout", lambda r: _edit(r, iteration=2)),
    "a rollout twice (two writers)": lambda lines: (
        [lines[0], lines[1], *lines[1:]],
        3,
    ),
    "a batch index beyond the batch": lambda lines: _replace(lines, "rollout", lambda r: _edit(r, index=40)),
    "told before its batch": _without_first_rollout,
    "format 1": lambda lines: _replace(lines, "start", lambda r: _edit(r, version=1)),
    "no start": lambda lines: (lines[1:], 1),
    "a second start": lambda lines: ([*lines[:3], lines[0], *lines[3:]], 4),
    "a bad learner state": lambda lines: _replace(
        lines, "update", lambda r: _edit(r, learner={"config": {}}), last=True
    ),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_a_record_of_the_wrong_shape_is_not_a_run_log_naming_the_line(tmp_path, real_log, case):
    lines, number = BROKEN[case](real_log)
    path = tmp_path / "broken.jsonl"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=f"line {number}") as refused:
        ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False, log=path)
    message = str(refused.value)
    assert "not an ilqg_rs run log record" in message or "not a run log record" in message or "learner state" in message
    if case == "format 1":
        assert "older ilqg_rs" in message


def _last_rollout_with(lines, **fields):
    i, record = _find(lines, "rollout", last=True)
    return [*lines[:i], resealed({**record, **fields}), *lines[i + 1 :]], i + 1


def _distances(values):
    return {"__array__": values, "shape": [len(values)]}


def _flip_a_digit(lines, index):
    """A digit of line ``index`` changed, its checksum left as it was (a damaged file)."""
    line = lines[index]
    at = max(i for i, c in enumerate(line[: line.index('"crc32"')]) if c.isdigit() and c != "9")
    return [*lines[:index], line[:at] + str(int(line[at]) + 1) + line[at + 1 :], *lines[index + 1 :]], index + 1


DAMAGED = {
    "NaN in the last rollout's distances": lambda lines: _last_rollout_with(lines, distances=_distances([0, math.nan])),
    "Inf in the last rollout's distances": lambda lines: _last_rollout_with(lines, distances=_distances([0, math.inf])),
    "1e300 in the last rollout's distances": lambda lines: _last_rollout_with(lines, distances=_distances([0, 1e300])),
    "a negative distance in the last rollout": lambda lines: _last_rollout_with(
        lines, distances=_distances([0.0, -1.0])
    ),
    "1e300 in the last rollout's states": lambda lines: _last_rollout_with(
        lines, states={"__array__": [[1e300] * 3, [0.0] * 3], "shape": [2, 3]}
    ),
    "a negative distance in the last row": lambda lines: _replace(
        lines, "update", lambda r: _edit(r, row={**r["row"], "distance": -1.0}), last=True
    ),
    "NaN in the last row": lambda lines: _replace(
        lines, "update", lambda r: _edit(r, row={**r["row"], "distance": math.nan}), last=True
    ),
    "a row's total rollouts going back": lambda lines: _replace(
        lines, "update", lambda r: _edit(r, row={**r["row"], "total_rollouts": -1}), last=True
    ),
    "a flipped digit in the last record": lambda lines: _flip_a_digit(lines, len(lines) - 1),
    "a flipped digit in the first record": lambda lines: _flip_a_digit(lines, 0),
    "a flipped digit in a learner state": lambda lines: _flip_a_digit(lines, _find(lines, "update")[0]),
    "JSON nested 100000 deep": lambda lines: (
        [*lines[:3], _seal('{"kind": "rollout", "x": ' + "[" * 100000 + "]" * 100000 + "}"), *lines[3:]],
        4,
    ),
    "a line without its checksum": lambda lines: (
        [*lines[:2], json.dumps({k: v for k, v in json.loads(lines[2]).items() if k != "crc32"}), *lines[2:3]],
        3,
    ),
}


@pytest.mark.parametrize("case", sorted(DAMAGED))
def test_every_record_is_checked_before_anything_moves(tmp_path, case):
    path = tmp_path / "run.jsonl"
    ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False, log=path)  # states of n = 3, T = 1
    lines, number = DAMAGED[case](path.read_text().splitlines())
    path.write_text("\n".join(lines) + "\n")
    env = Flaky(10**9)
    with pytest.raises(ValueError, match=rf"log: '{re.escape(str(path))}' line {number}\b"):
        ilqg_rs.learn(env, learner("task"), progress=False, log=path)
    assert env.resets == 0 and env.moves == 0


def test_a_line_that_is_not_json_is_named(tmp_path, real_log):
    path = tmp_path / "broken.jsonl"
    path.write_text("\n".join([*real_log[:4], "{not json", *real_log[4:]]) + "\n")
    with pytest.raises(ValueError, match="line 5 is not JSON"):
        ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False, log=path)


# ------------------------------------------------------------------ truncation at any byte


def _kinematic_r():
    env = IiwaPositioning.situation("R")
    return env, learner("task", env=env)


@pytest.fixture(scope="module")
def truncation_case():
    """A finished run's history and log bytes (kinematic R, task model: about 90 kB in 31
    records), and a scratch directory on a RAM disk when there is one (the log syncs every
    record)."""
    scratch = tempfile.TemporaryDirectory(dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
    path = os.path.join(scratch.name, "run.jsonl")
    env, lrn = _kinematic_r()
    history = ilqg_rs.learn(env, lrn, progress=False, log=path)
    with open(path, "rb") as handle:
        data = handle.read()
    yield history, data, scratch.name
    scratch.cleanup()


def resume_truncated(data, offset, directory, reference):
    """Truncates the log at ``offset`` and resumes it. Returns what happened: "identical" (the
    same rows as the uninterrupted run), "refused" (a ValueError) or "mixed" (a different run)."""
    path = os.path.join(directory, f"cut{offset}.jsonl")
    with open(path, "wb") as handle:
        handle.write(data[:offset])
    env, lrn = _kinematic_r()
    try:
        history, _ = quietly(ilqg_rs.learn, env, lrn, progress=False, log=path)
    except ValueError:
        return "refused"
    finally:
        os.remove(path)
    same = [without_motion(r) for r in history.rows] == [without_motion(r) for r in reference.rows]
    return "identical" if same and history.converged == reference.converged else "mixed"


def without_motion(row):
    """A row without its motion times: a resumed process starts its arm afresh, so the move back
    to the start differs from the interrupted one's (the logged rollouts' time is counted)."""
    return {key: value for key, value in row.items() if not key.endswith("motion_time")}


def _kind_of_cut(data, offset):
    if offset == 0:
        return "empty file"
    if data[offset - 1 : offset] == b"\n":
        return "at a line end"
    if b"\n" not in data[:offset]:
        return "inside the start record"
    return "inside a later record"


def test_truncation_at_every_line_end_and_next_to_it_resumes_identically(truncation_case):
    history, data, directory = truncation_case
    ends = [i + 1 for i, byte in enumerate(data) if byte == ord("\n")]
    offsets = sorted({0, *ends, *(e - 1 for e in ends), *(e + 1 for e in ends if e < len(data))})
    outcomes = {resume_truncated(data, offset, directory, history) for offset in offsets}
    assert outcomes == {"identical"}


@settings(max_examples=200, deadline=None, database=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fraction=st.floats(min_value=0.0, max_value=1.0))
def test_truncation_at_any_byte_resumes_identically_or_is_refused(truncation_case, fraction):
    history, data, directory = truncation_case
    offset = round(fraction * len(data))
    assert resume_truncated(data, offset, directory, history) in ("identical", "refused")


@pytest.mark.slow
@pytest.mark.timeout(1200)  # some 9,000 resumed runs
def test_truncation_sweep_counts(truncation_case):
    """Every 10th byte offset of the log, counted by where the cut falls and what it gave
    (printed with ``-s``; the reliability page's figures)."""
    history, data, directory = truncation_case
    counts: dict[tuple[str, str], int] = {}
    for offset in range(0, len(data) + 1, 10):
        outcome = resume_truncated(data, offset, directory, history)
        key = (_kind_of_cut(data, offset), outcome)
        counts[key] = counts.get(key, 0) + 1
    print(f"\nlog of {len(data)} bytes; cases tried per kind: {dict(sorted(counts.items()))}")
    assert {outcome for _, outcome in counts} <= {"identical", "refused"}


# ------------------------------------------------------------------ the arm


def test_an_arm_note_in_the_log_is_kept_and_skipped_on_resume(tmp_path):
    path = tmp_path / "run.jsonl"
    reference = ilqg_rs.learn(Flaky(10**9), learner("task"), progress=False)
    with pytest.raises(Crash):
        ilqg_rs.learn(Flaky(20), learner("task"), progress=False, log=path)
    with RunLog(path, write=True) as log:
        log.append({"kind": "arm", "event": "stopped", "joints": [0.0] * 7, "command": None})
    history, _, _ = run_until_done(path, "task", 10**9)
    assert history.rows == reference.rows
    assert [r["event"] for r in RunLog(path).records if r["kind"] == "arm"] == ["stopped"]


@pytest.mark.timeout(120)
def test_a_dropped_link_ends_cleanly_and_the_run_resumes_after_a_restart(tmp_path):
    x0 = np.array([140.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    target = np.array([-600.0, 400.0, 750.0])
    sim = IiwaPositioning(target, x0=x0, mode="physics", tcp_offset=R_TCP_OFFSET, n_threads=1)
    limits = sim.joint_limits
    envelope = ilqg_rs.SafetyEnvelope(limits[:, 0] + 2, limits[:, 1] - 2, max_step=75.0, center=x0, max_distance=100.0)
    path = tmp_path / "arm.jsonl"
    timing = dict(connect_timeout=2.0, reply_timeout=1.0, time_scale=0.002)

    def attempt(server, resume=False):
        # A resumed run finds the arm where the link dropped: return_to_start lets reset()
        # bring it back through the envelope instead of refusing to start.
        with KstArm(
            "127.0.0.1",
            server.port,
            target=target,
            x0=x0,
            tcp_offset=R_TCP_OFFSET,
            envelope=envelope,
            return_to_start=resume,
            **timing,
        ) as arm:
            learner_ = ilqg_rs.Learner(x0, cost_model="task", targets=arm.target_points, seed=1, envelope=envelope)
            return ilqg_rs.learn(arm, learner_, progress=False, log=path)

    with FakeKstServer(sim, time_scale=0.002, drop_after=120) as server:  # drops in the second iteration
        with pytest.raises(ArmConnectionError):
            attempt(server)
        assert server.state == "dead"
        logged = [r for r in RunLog(path).records if r["kind"] == "rollout"]
        assert len(logged) > 0
        moves_before = len(server.moves)
        with pytest.raises(ilqg_rs.arm.ArmTimeout, match="does not answer"):
            attempt(server, resume=True)  # the used-up session accepts the connection, never answers
        server.restart()  # the operator restarts the application on the pendant
        with pytest.raises(ArmStartMismatch):
            attempt(server)  # without return_to_start the client refuses: the arm is not at x0
        server.restart()
        history = attempt(server, resume=True)
    assert history.converged, history
    # The resumed attempt ran only the rollouts the log did not have: each is a move back to x0
    # and T = 1 move out, plus the envelope-limited way back to x0 at the start.
    assert len(server.moves) - moves_before <= 2 * (history.rollouts - len(logged)) + 4
    for before, commanded in server.moves:
        assert envelope.contains(commanded, before)
    sim.close()
