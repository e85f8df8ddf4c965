"""The paper's Table I shipped with the package, our cells beside it, and the LaTeX export."""

from __future__ import annotations

import itertools

import pandas as pd
import pytest

from ilqg_rs import study
from test_study import synthetic_frame


def frame_like_the_paper() -> pd.DataFrame:
    """One run per setting whose outcome is the paper's own (a study that agrees with it)."""
    rows = []
    for _, cell in study.paper_table_i().iterrows():
        converged = bool(cell["converged"])
        rows.append(
            {
                **{name: cell[name] for name in study.PAPER_GRID},
                "situation": "S",
                "seed": 0,
                "converged": converged,
                "iterations": int(cell["iterations"]) if converged else None,
                "final_distance": 0.05 if converged else float(cell["remaining_mm"]),
                "rollouts": 300,
                "error": None,
            }
        )
    return pd.DataFrame(rows)


def test_the_papers_table_has_its_81_settings_and_16_successes():
    paper = study.paper_table_i()
    assert len(paper) == 81
    settings = set(zip(*(paper[name] for name in study.PAPER_GRID), strict=True))
    assert settings == set(itertools.product(*study.PAPER_GRID.values()))
    assert int(paper["converged"].sum()) == 16
    # Iterations exactly where it converged, a remaining distance exactly where it did not.
    assert paper.loc[paper["converged"], "iterations"].notna().all()
    assert paper.loc[paper["converged"], "remaining_mm"].isna().all()
    assert paper.loc[~paper["converged"], "remaining_mm"].notna().all()
    best = paper.loc[paper["iterations"].idxmin()]
    assert {name: best[name] for name in study.PAPER_GRID} == study.PAPER_CHOICE
    assert best["iterations"] == 8


def test_compare_puts_each_cell_beside_the_papers():
    table = study.table_i(frame_like_the_paper(), compare="paper")
    assert table.shape == (27, 3)
    assert table.attrs["paper_count"] == 16 and table.attrs["count"] == 16
    assert table.loc[(1.0, 0.1, 1e4), 1e-7] == "8 ✓ / 8 ✓"
    assert table.loc[(1.0, 0.1, 1e3), 1e-3] == "0.25 / 0.25"
    assert table.loc[(100.0, 10.0, 1e2), 1e-7] == "1e+11 / 1e+11"  # the paper's divergent run
    # Every cell agrees with itself: ours and the paper's halves are equal.
    assert all(a == b for a, b in (cell.split(" / ") for cell in table.to_numpy().ravel()))
    assert (table.attrs["paper_converged"] == table.attrs["converged"]).all().all()
    # Our own cells beside it, where we differ.
    ours = study.table_i(synthetic_frame(), "S", compare="paper")
    assert ours.loc[(1.0, 0.1, 1e4), 1e-7] == "5 ✓ / 8 ✓"
    assert ours.loc[(100.0, 0.1, 1e4), 1e-7] == "40 / 2.6"  # the CSV: 100,0.1,10000,1e-7,false,,2.6
    assert ours.attrs["paper_count"] == int(ours.attrs["paper_converged"].to_numpy().sum())
    assert "ours / the paper's" in study.to_markdown(ours)
    with pytest.raises(ValueError, match="compare: expected None or 'paper'"):
        study.table_i(synthetic_frame(), "S", compare="crocoddyl")


def test_latex_export():
    table = study.table_i(synthetic_frame(), "S")
    text = study.to_latex(table, caption="Situation S: 50% & more", label="tab:s")
    lines = text.splitlines()
    assert lines[:4] == [r"\begin{table}", r"\centering", r"\begin{tabular}{lllrr}", r"\toprule"]
    assert lines[4] == r"$\Sigma_\mathrm{ini}$ & $v$ & $\epsilon$ & $\alpha = 10^{-3}$ & $\alpha = 10^{-7}$ \\"
    assert lines[6] == r"1 & 0.1 & 100 & \textbf{4.5 \checkmark} & \textbf{4.5 \checkmark} \\"
    assert lines[7] == r" & 0.1 & 10000 & \textbf{5 \checkmark} & \textbf{5 \checkmark} \\"
    assert lines[8] == r"\midrule"  # a new cov_ini block
    assert lines[9] == r"100 & 0.1 & 100 & 20 & 40 \\"
    assert lines[-3:] == [r"\caption{Situation S: 50\% \& more}", r"\label{tab:s}", r"\end{table}"]
    assert text.count(r"\begin{tabular}") == text.count(r"\end{tabular}") == 1
    # Without a caption: the legend; no bold when asked.
    plain = study.to_latex(table, bold=False)
    assert r"\textbf" not in plain and r"\caption{Converged (majority of seeds): 4/8 settings." in plain
