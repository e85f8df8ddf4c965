"""ilqg_rs.study: grid expansion, rows, resume, errors, executors, Table I rendering."""

from __future__ import annotations

import concurrent.futures as cf
import json
import math
from concurrent.futures.process import BrokenProcessPool

import numpy as np
import pandas as pd
import pytest

from ilqg_rs import study

# A few fast settings (kinematic runs take 10-100 ms each).
SMALL = {"cov_ini": [1.0, 100.0], "epsilon": [1e4]}
FIXED = {"mode": "kinematic", "max_iterations": 6}


class CountingExecutor(cf.ThreadPoolExecutor):
    """A thread pool that counts the runs submitted to it."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls = 0

    def submit(self, fn, /, *args, **kwargs):
        self.calls += 1
        return super().submit(fn, *args, **kwargs)


def comparable(frame: pd.DataFrame) -> list[dict]:
    """The rows without the wall time (the only field that differs between executors)."""
    return frame.drop(columns=["wall_time"]).to_dict("records")


def assert_same_rows(a: pd.DataFrame, b: pd.DataFrame) -> None:
    assert list(a.columns) == list(b.columns)
    for left, right in zip(comparable(a), comparable(b), strict=True):
        assert left.keys() == right.keys()
        for key in left:
            x, y = left[key], right[key]
            if isinstance(x, float) and math.isnan(x):
                assert isinstance(y, float) and math.isnan(y), key
            elif x is pd.NA:
                assert y is pd.NA, key
            else:
                assert x == y, key


# ---------------------------------------------------------------- expansion


def test_expand_is_the_cartesian_product_times_seeds_and_situations():
    specs = study.expand(
        {"cov_ini": [1, 10, 100], "v": [0.1, 1]}, seeds=2, situations=("S", "R"), fixed={"mode": "kinematic"}
    )
    assert len(specs) == 3 * 2 * 2 * 2
    assert specs[0] == {"situation": "S", "seed": 0, "mode": "kinematic", "cov_ini": 1, "v": 0.1}
    assert specs[1] == {"situation": "S", "seed": 1, "mode": "kinematic", "cov_ini": 1, "v": 0.1}
    assert specs[2]["v"] == 1 and specs[2]["cov_ini"] == 1  # the last key varies fastest
    assert {s["situation"] for s in specs[:12]} == {"S"}
    assert len({study.run_key(s) for s in specs}) == len(specs)


def test_expand_accepts_seed_lists_scalars_and_one_situation():
    specs = study.expand({"cov_ini": 1.0, "step_rule": ["paper", "line_search"]}, seeds=[5, 7], situations="R")
    assert [(s["step_rule"], s["seed"]) for s in specs] == [
        ("paper", 5),
        ("paper", 7),
        ("line_search", 5),
        ("line_search", 7),
    ]
    assert all(s["situation"] == "R" for s in specs)


def test_run_key_identifies_equal_numbers():
    assert study.run_key({"cov_ini": 1, "seed": 0}) == study.run_key({"seed": 0, "cov_ini": 1.0})


@pytest.mark.parametrize(
    "grid, fixed, message",
    [
        ({"nonsense": [1]}, None, "unknown parameter 'nonsense'"),
        ({"seed": [1]}, None, "run\\(..., seeds=...\\)"),
        ({"situation": ["S"]}, None, "situations"),
        ({"cov_ini": []}, None, "no values"),
        ({"cov_ini": [1]}, {"cov_ini": 2}, "also in the grid"),
    ],
)
def test_expand_rejects_bad_grids(grid, fixed, message):
    with pytest.raises(ValueError, match=message):
        study.expand(grid, fixed=fixed)


def test_every_kind_of_parameter_is_known():
    study.expand(
        {
            "cov_ini": [1],
            "epsilon": [1e3],
            "step_rule": ["gps"],
            "cost_model": ["task"],
            "horizon": [2],
            "n_samples": [20],
            "v": [1],
            "alpha": [1e-5],
            "tolerance": [0.5],
            "max_iterations": [3],
            "mode": ["kinematic"],
            "settle_time": [1.0],
        }
    )


# ---------------------------------------------------------------- running


def test_one_row_per_run_with_the_outcome():
    with cf.ThreadPoolExecutor(2) as pool:
        frame = study.run(SMALL, seeds=2, situations=("S", "R"), executor=pool, fixed=FIXED, progress=False)
    assert len(frame) == 2 * 2 * 2
    assert list(frame.columns[:6]) == ["mode", "max_iterations", "cov_ini", "epsilon", "situation", "seed"]
    assert list(frame.columns[6:]) == list(study.RESULT_COLUMNS)
    assert frame["error"].isna().all()
    good = frame[(frame["cov_ini"] == 1.0)]
    assert good["converged"].all()
    assert (good["iterations"] <= 6).all()
    assert (good["final_distance"] < 0.1).all()
    for row in frame.itertuples():
        assert len(row.curve) == row.iterations_run + 1
        assert row.curve[0] == pytest.approx(row.initial_distance)
        assert row.curve[-1] == pytest.approx(row.final_distance)
        assert row.best_distance == pytest.approx(min(row.curve))
        assert row.rollouts > 0 and row.wall_time > 0
        assert (row.iterations is pd.NA) == (not row.converged)


def test_task_model_runs_get_their_targets():
    frame = study.run(
        {"cost_model": ["task"]},
        seeds=1,
        situations=("R",),
        executor=cf.ThreadPoolExecutor(1),
        fixed={"max_iterations": 10},
        progress=False,
    )
    assert frame.loc[0, "error"] is None
    assert frame.loc[0, "converged"]


def test_resume_skips_completed_runs(tmp_path):
    path = tmp_path / "study.jsonl"
    first = CountingExecutor(2)
    frame = study.run(SMALL, seeds=2, situations=("S",), executor=first, path=path, fixed=FIXED, progress=False)
    assert first.calls == 4
    assert len(path.read_text().splitlines()) == 4

    again = CountingExecutor(2)
    resumed = study.run(SMALL, seeds=2, situations=("S",), executor=again, path=path, fixed=FIXED, progress=False)
    assert again.calls == 0
    assert_same_rows(frame, resumed)
    assert resumed["wall_time"].tolist() == frame["wall_time"].tolist()  # read back, not rerun

    # An interrupted study: drop a finished line, leave a half-written one.
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:2]) + "\n" + lines[3][: len(lines[3]) // 2])
    more = CountingExecutor(2)
    with pytest.warns(study.ResultsFileWarning, match="line 3: an incomplete last line"):
        grown = study.run(
            {**SMALL, "epsilon": [1e3, 1e4]},
            seeds=2,
            situations=("S",),
            executor=more,
            path=path,
            fixed=FIXED,
            progress=False,
        )
    assert more.calls == 8 - 2
    assert len(grown) == 8
    assert len(study.load(path)) == 8  # the torn line was cut off, no warning now
    assert_same_rows(grown[grown["epsilon"] == 1e4].reset_index(drop=True), frame)
    for pool in (first, again, more):
        pool.shutdown()


def test_a_failing_run_becomes_an_error_row_and_is_not_retried(tmp_path):
    path = tmp_path / "study.jsonl"
    grid = {"cov_ini": [-1.0, 1.0]}
    with CountingExecutor(2) as pool:
        frame = study.run(grid, seeds=1, situations=("S",), executor=pool, path=path, fixed=FIXED, progress=False)
    bad, good = frame.iloc[0], frame.iloc[1]
    assert bad["error"].startswith("ValueError") and "cov_ini" in bad["error"]
    assert not bad["converged"] and bad["curve"] is None and pd.isna(bad["final_distance"])
    assert good["error"] is None and good["converged"]
    assert len(path.read_text().splitlines()) == 2

    with CountingExecutor(2) as pool:
        study.run(grid, seeds=1, situations=("S",), executor=pool, path=path, fixed=FIXED, progress=False)
        assert pool.calls == 0
    with CountingExecutor(2) as pool:
        study.run(
            grid, seeds=1, situations=("S",), executor=pool, path=path, fixed=FIXED, progress=False, retry_errors=True
        )
        assert pool.calls == 1


class FailingExecutor(cf.Executor):
    """Every task fails outside the run (as when a worker process dies)."""

    def submit(self, fn, /, *args, **kwargs):
        future = cf.Future()
        future.set_exception(BrokenProcessPool("worker died"))
        return future


def test_a_lost_worker_gives_error_rows_that_a_rerun_retries(tmp_path):
    path = tmp_path / "study.jsonl"
    frame = study.run(
        SMALL, seeds=1, situations=("S",), executor=FailingExecutor(), path=path, fixed=FIXED, progress=False
    )
    assert frame["error"].str.startswith("BrokenProcessPool").all()
    assert path.read_text() == ""
    with CountingExecutor(1) as pool:
        frame = study.run(SMALL, seeds=1, situations=("S",), executor=pool, path=path, fixed=FIXED, progress=False)
        assert pool.calls == 2
    assert frame["error"].isna().all()


def test_the_default_process_pool_and_a_thread_pool_give_the_same_rows():
    grid = {"cov_ini": [1.0, 10.0], "v": [0.1, 10.0]}
    processes = study.run(grid, seeds=1, situations=("S", "R"), fixed=FIXED, max_workers=2, progress=False)
    with cf.ThreadPoolExecutor(2) as pool:
        threads = study.run(grid, seeds=1, situations=("S", "R"), executor=pool, fixed=FIXED, progress=False)
    assert processes["error"].isna().all()
    assert_same_rows(processes, threads)


def test_a_dask_cluster_gives_the_same_rows(tmp_path):
    distributed = pytest.importorskip("distributed")
    with cf.ThreadPoolExecutor(2) as pool:
        threads = study.run(SMALL, seeds=1, situations=("S", "R"), executor=pool, fixed=FIXED, progress=False)
    with (
        distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster,
        distributed.Client(cluster) as client,
    ):
        with_client = study.run(
            SMALL,
            seeds=1,
            situations=("S", "R"),
            executor=client,
            fixed=FIXED,
            progress=False,
            path=tmp_path / "dask.jsonl",
        )
        with_executor = study.run(
            SMALL, seeds=1, situations=("S", "R"), executor=client.get_executor(), fixed=FIXED, progress=False
        )
    assert_same_rows(with_client, threads)
    assert_same_rows(with_executor, threads)
    assert len((tmp_path / "dask.jsonl").read_text().splitlines()) == 4


def test_a_wrong_executor_is_refused():
    with pytest.raises(TypeError, match="executor"):
        study.run(SMALL, seeds=1, situations=("S",), executor=object(), progress=False)


def test_the_file_holds_plain_json_lines(tmp_path):
    path = tmp_path / "study.jsonl"
    with cf.ThreadPoolExecutor(1) as pool:
        study.run({"cov_ini": [1.0]}, seeds=1, situations=("R",), executor=pool, path=path, fixed=FIXED, progress=False)
    (row,) = [json.loads(line) for line in path.read_text().splitlines()]
    assert row["situation"] == "R" and row["cov_ini"] == 1.0 and row["converged"] is True
    assert isinstance(row["curve"], list) and row["key"] == study.run_key(
        {"situation": "R", "seed": 0, **FIXED, "cov_ini": 1.0}
    )
    assert study.load(path) == [row]


# ---------------------------------------------------------------- Table I


def synthetic_frame() -> pd.DataFrame:
    """3 seeds of a 2 x 1 x 2 x 2 grid (cov_ini, v, epsilon, alpha) with known outcomes."""
    rows = []
    for cov_ini in (1.0, 100.0):
        for epsilon in (1e2, 1e4):
            for alpha in (1e-3, 1e-7):
                for seed in range(3):
                    # converged in 3/3 (cov 1, eps 1e4), 2/3 (cov 1, eps 1e2), else 1/3 or 0/3
                    n_ok = {(1.0, 1e4): 3, (1.0, 1e2): 2, (100.0, 1e2): 1}.get((cov_ini, epsilon), 0)
                    ok = seed < n_ok
                    final = 0.05 if ok else 10.0 * (seed + 1) * (1 + (alpha == 1e-7))
                    rows.append(
                        {
                            "cov_ini": cov_ini,
                            "v": 0.1,
                            "epsilon": epsilon,
                            "alpha": alpha,
                            "situation": "S",
                            "seed": seed,
                            "converged": ok,
                            "iterations": 4 + seed if ok else None,
                            "iterations_run": 4 + seed if ok else 16,
                            "initial_distance": 1000.0,
                            "final_distance": final,
                            "best_distance": final,
                            "rollouts": 200,
                            "wall_time": 0.1,
                            "curve": [1000.0, final],
                            "error": None,
                        }
                    )
    frame = pd.DataFrame(rows)
    other = frame.copy()
    other["situation"] = "R"
    other["converged"] = False
    return pd.concat([frame, other], ignore_index=True)


def test_table_i_layout_and_majority_rule():
    table = study.table_i(synthetic_frame(), "S")
    assert table.shape == (4, 2)
    assert list(table.index.names) == ["cov_ini", "v", "epsilon"]
    assert list(table.columns) == [1e-3, 1e-7]  # as in the paper: alpha from large to small
    assert table.loc[(1.0, 0.1, 1e4), 1e-3] == "5 ✓"  # median of 4, 5, 6
    assert table.loc[(1.0, 0.1, 1e2), 1e-7] == "4.5 ✓"  # 2 of 3: median of the converged 4, 5
    assert table.loc[(100.0, 0.1, 1e2), 1e-3] == "20"  # 1 of 3: median final distance of 0.05, 20, 30
    assert table.loc[(100.0, 0.1, 1e4), 1e-7] == "40"  # 0 of 3: median of 20, 40, 60
    assert table.attrs["count"] == 4 and table.attrs["settings"] == 8
    assert table.attrs["converged"].to_numpy().sum() == 4
    assert study.count_converged(synthetic_frame(), "S") == 4
    assert study.count_converged(synthetic_frame(), "R") == 0


def test_table_i_needs_a_situation_when_there_are_several():
    with pytest.raises(ValueError, match="situation"):
        study.table_i(synthetic_frame())
    with pytest.raises(ValueError, match="no rows"):
        study.table_i(synthetic_frame(), "X")


def test_summarize_counts_errors_and_rates():
    frame = synthetic_frame()
    frame.loc[0, ["converged", "final_distance", "error"]] = [False, np.nan, "ValueError: boom"]
    summary = study.summarize(frame, situation="S")
    first = summary.loc[(1.0, 0.1, 1e2, 1e-3)]
    assert first["errors"] == 1 and first["n_converged"] == 1 and first["success_rate"] == pytest.approx(1 / 3)
    assert not first["converged"]


def test_markdown_rendering():
    table = study.table_i(synthetic_frame(), "S")
    text = study.to_markdown(table, title="Situation S")
    lines = text.splitlines()
    assert lines[0] == "**Situation S**"
    assert lines[2] == "| cov_ini | v | ε | α = 0.001 | α = 1e-07 |"
    assert lines[3] == "|---|---|---|---:|---:|"
    body = lines[4:8]
    assert body[0] == "| 1 | 0.1 | 100 | **4.5 ✓** | **4.5 ✓** |"
    assert body[1] == "|  | 0.1 | 10000 | **5 ✓** | **5 ✓** |"  # cov_ini written once per block
    assert body[2] == "| 100 | 0.1 | 100 | 20 | 40 |"
    assert "4/8 settings" in text


def test_styled_html():
    pytest.importorskip("jinja2")
    html = study.style_table_i(study.table_i(synthetic_frame(), "S")).to_html()
    assert "4/8 settings converge" in html
    assert "#b7e1b0" in html and "4.5 ✓" in html


def test_plots_draw(tmp_path):
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ilqg_rs import plot

    frame = synthetic_frame()
    axes = plot.success_heatmap(frame, "S")
    assert len(axes) == 2 and axes[0].get_title() == "cov_ini = 1"
    ax = plot.parameter_curves(frame, "epsilon", situation="S")
    assert len(ax.get_legend().get_texts()) == 2
    fig = plot.parameter_figure(frame, "S")
    fig.savefig(tmp_path / "curves.png")
    plt.close("all")
