"""``study.run(..., env=...)``: studies on any environment (here the Gymnasium reacher of
``examples/gymnasium_reacher.py``), rows labelled with the user's names."""

from __future__ import annotations

import concurrent.futures as cf
import math
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from ilqg_rs import study
from ilqg_rs.envs import from_gymnasium

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))
from gymnasium_reacher import PlanarReacher

DEGREES = 180.0 / math.pi


def reacher(target_x: float = 0.25):
    """A study's environment factory: module-level, so it pickles to a process pool."""
    return from_gymnasium(
        PlanarReacher(target=(target_x, 0.2)),
        reward_scale=1000.0,
        action_scale=DEGREES,
        observation_scale=DEGREES,
        exact_measurements=True,
    )


def far_reacher(target_x: float = 0.3):
    return reacher(target_x)


def start_distance(target_x: float) -> float:
    arm = PlanarReacher(target=(target_x, 0.2))
    return 1000.0 * float(np.linalg.norm(arm.fingertip(arm.start) - arm.target))


def test_rows_carry_the_users_names_and_the_factory_gets_its_options():
    with cf.ThreadPoolExecutor(2) as pool:
        frame = study.run(
            {"target_x": [0.2, 0.25]},
            seeds=2,
            env={"near": reacher, "far": far_reacher},
            executor=pool,
            progress=False,
        )
    assert list(frame["situation"]) == ["near"] * 4 + ["far"] * 4
    assert list(frame["target_x"]) == [0.2, 0.2, 0.25, 0.25] * 2
    assert frame["error"].isna().all(), frame["error"].tolist()
    assert frame["converged"].all()
    assert (frame["final_distance"] < 0.1).all()
    # The target went to the factory: each row starts at its own target's distance.
    for _, row in frame.iterrows():
        assert row["initial_distance"] == pytest.approx(start_distance(row["target_x"]), rel=1e-12)
    # A subset of the environments, by name.
    with cf.ThreadPoolExecutor(1) as pool:
        far = study.run({"cov_ini": [1.0]}, seeds=1, env={"near": reacher, "far": far_reacher}, situations="far",
                        executor=pool, progress=False)  # fmt: skip
    assert list(far["situation"]) == ["far"]
    assert far["initial_distance"].iloc[0] == pytest.approx(start_distance(0.3))


def test_a_single_factory_is_named_after_itself_and_runs_in_the_default_process_pool(tmp_path):
    path = tmp_path / "reacher.jsonl"
    frame = study.run({"cov_ini": [1.0, 4.0]}, seeds=1, env=reacher, path=path, max_workers=2, progress=False)
    assert list(frame["situation"]) == ["reacher", "reacher"]
    assert frame["error"].isna().all(), frame["error"].tolist()
    assert frame["converged"].all()
    rows = study.load(path)
    assert sorted(row["cov_ini"] for row in rows) == [1.0, 4.0]
    # Resumed: nothing is run again.
    with cf.ThreadPoolExecutor(1) as pool:
        again = study.run({"cov_ini": [1.0, 4.0]}, seeds=1, env=reacher, path=path, executor=pool, progress=False)
    assert again["wall_time"].tolist() == frame["wall_time"].tolist()


def test_bad_environments_and_names_are_refused():
    with pytest.raises(ValueError, match=r"unknown parameter 'mode'.*factory 'reacher' \['target_x'\]"):
        study.expand({"mode": ["physics"]}, env=reacher)
    with pytest.raises(ValueError, match=r"situations: \['S'\] are not among the environments"):
        study.expand({"cov_ini": [1.0]}, env={"near": reacher}, situations=("S",))
    with pytest.raises(TypeError, match="env: expected a factory"):
        study.expand({"cov_ini": [1.0]}, env=42)
    with pytest.raises(TypeError, match="the factory of 'x' is not callable"):
        study.expand({"cov_ini": [1.0]}, env={"x": 42})
    with pytest.raises(ValueError, match="env: expected at least one"):
        study.expand({"cov_ini": [1.0]}, env={})
    # Learner and learn arguments are always allowed; a factory with **options takes anything.
    specs = study.expand({"cov_ini": [1.0], "anything": [1]}, seeds=1, env={"free": lambda **options: None})
    assert specs == [{"situation": "free", "seed": 0, "cov_ini": 1.0, "anything": 1}]


def test_a_factory_that_fails_gives_an_error_row():
    def broken(**options):
        raise RuntimeError("no robot today")

    with cf.ThreadPoolExecutor(1) as pool:
        frame = study.run({"cov_ini": [1.0]}, seeds=1, env={"broken": broken}, executor=pool, progress=False)
    assert frame["error"].iloc[0] == "RuntimeError: no robot today"
    assert not frame["converged"].iloc[0]
