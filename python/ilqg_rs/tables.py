"""The tables of a parameter study: aggregation over seeds and the paper's Table I layout.

The input is the DataFrame of :func:`ilqg_rs.study.run` (one row per run). :func:`summarize`
aggregates the seeds of each setting by majority, :func:`count_converged` counts the settings
that converge, :func:`table_i` lays them out as the paper's Table I (per ``cov_ini`` block, rows
``v`` x ``epsilon``, columns ``alpha``), and :func:`to_markdown` and :func:`style_table_i`
render it. ``ilqg_rs.study`` re-exports all five.

The paper's own Table I ships with the package (:func:`paper_table_i`): Guérin, Gibaru,
Nyiri and Thiery (2016) ran each of the 81 settings once on situation S (all joints at 0°,
target (500, 500, 500) mm), N = 40 samples, at most 16 iterations to 0.1 mm, in V-REP; 16
settings converged, the best in 8 iterations (``cov_ini = 1, v = 0.1, epsilon = 1e4,
alpha = 1e-7``). ``table_i(frame, compare="paper")`` puts each of our cells beside the paper's,
and :func:`to_latex` writes a table for a paper of your own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from importlib import resources
from typing import Any

from ilqg_rs._core import DEFAULT_ALPHA, DEFAULT_V

__all__ = [
    "PAPER_CHOICE",
    "PAPER_GRID",
    "RESULT_COLUMNS",
    "TABLE_AXES",
    "count_converged",
    "paper_table_i",
    "style_table_i",
    "summarize",
    "symbol",
    "table_i",
    "to_latex",
    "to_markdown",
]

#: The columns that make a setting of the paper's grid.
TABLE_AXES = ("cov_ini", "v", "epsilon", "alpha")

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

#: How the tables and the plots write each parameter of the grid: (text, for Markdown and plot
#: labels; LaTeX math, without the dollars). Any other name is written as it is.
_SYMBOLS = {
    "cov_ini": ("cov_ini", r"\Sigma_\mathrm{ini}"),
    "v": ("v", "v"),
    "epsilon": ("ε", r"\epsilon"),
    "alpha": ("α", r"\alpha"),
}


def symbol(name: str) -> str:
    """The parameter ``name`` as the Markdown tables and the plots write it (``"ε"`` for
    ``"epsilon"``); other names as they are."""
    return _SYMBOLS[name][0] if name in _SYMBOLS else name


def _latex_symbol(name: str) -> str:
    """The parameter ``name`` for a LaTeX table: math for a parameter of the grid, else the
    name escaped as text."""
    return f"${_SYMBOLS[name][1]}$" if name in _SYMBOLS else _latex(str(name))


def summarize(frame, by: Sequence[str] = TABLE_AXES, situation: str | None = None):
    """One row per setting (aggregated over seeds).

    The majority rule of Table I: a setting converges when more than half of its runs do;
    then ``value`` is the median iterations of the converged runs, else the median final
    distance (mm) of all runs that did not fail.

    Args:
        frame: rows of :func:`ilqg_rs.study.run`.
        by: the columns that make a setting.
        situation: keep only this situation (None: all, then add ``"situation"`` to ``by``
            yourself if the frame has several).

    Returns:
        a DataFrame indexed by ``by`` with ``runs``, ``n_converged``, ``success_rate``,
        ``converged`` (majority), ``iterations`` (median of the converged runs, NaN if none),
        ``final_distance`` (median, mm), ``rollouts`` (median of the converged runs),
        ``errors`` (runs that raised) and ``value`` (what Table I shows).
    """
    import pandas as pd

    missing = [name for name in list(by) + (["situation"] if situation is not None else []) if name not in frame]
    if missing:
        raise ValueError(f"frame: no column {missing}")
    if situation is not None:
        frame = frame[frame["situation"] == situation]
        if frame.empty:
            raise ValueError(f"situation: no rows for {situation!r}")

    def one(group):
        converged = group["converged"].astype(bool)
        iterations = pd.to_numeric(group.loc[converged, "iterations"], errors="coerce").astype(float)
        rollouts = pd.to_numeric(group.loc[converged, "rollouts"], errors="coerce").astype(float)
        final = group["final_distance"].astype(float)
        runs = len(group)
        n_ok = int(converged.sum())
        majority = n_ok * 2 > runs
        median_iterations = float(iterations.median()) if n_ok else math.nan
        median_final = float(final.median()) if final.notna().any() else math.nan
        return pd.Series(
            {
                "runs": runs,
                "n_converged": n_ok,
                "success_rate": n_ok / runs,
                "converged": majority,
                "iterations": median_iterations,
                "final_distance": median_final,
                "rollouts": float(rollouts.median()) if n_ok else math.nan,
                "errors": int(group["error"].notna().sum()),
                "value": median_iterations if majority else median_final,
            }
        )

    rows = {
        key if isinstance(key, tuple) else (key,): one(group)
        for key, group in frame.groupby(list(by), sort=True, dropna=False)
    }
    summary = pd.DataFrame.from_dict(rows, orient="index")
    summary.index = pd.MultiIndex.from_tuples(list(rows), names=list(by))
    summary["converged"] = summary["converged"].astype(bool)
    for column in ("runs", "n_converged", "errors"):
        summary[column] = summary[column].astype(int)
    return summary


def count_converged(frame, situation: str | None = None, by: Sequence[str] = TABLE_AXES) -> int:
    """Settings that converge by the majority rule (e.g. out of the paper's 81)."""
    return int(summarize(frame, by=by, situation=situation)["converged"].sum())


def _format_number(value: float) -> str:
    if value is None or not math.isfinite(value):
        return "–"
    if value >= 1e4:  # 10 m and more: a divergent run
        return f"{value:.0e}"
    if value >= 100:
        return f"{value:.0f}"
    if value >= 1:
        return f"{value:.3g}"
    return f"{value:.2g}"


def _format_iterations(value: float) -> str:
    return f"{value:g}"


def paper_table_i():
    """The paper's Table I: one row per setting (81), one run each on situation S.

    Returns:
        a DataFrame with the setting (``cov_ini``, ``v``, ``epsilon``, ``alpha``),
        ``converged`` (0.1 mm within 16 iterations), ``iterations`` (the iterations to 0.1 mm
        where it converged, else NaN) and ``remaining_mm`` (the distance left after 16
        iterations where it did not, else NaN; ``1e11`` is the paper's one divergent run).
    """
    import pandas as pd

    with resources.files("ilqg_rs").joinpath("data/paper_table_i.csv").open(encoding="utf-8") as handle:
        frame = pd.read_csv(handle)
    for column in (*TABLE_AXES, "iterations", "remaining_mm"):
        frame[column] = frame[column].astype(float)
    frame["converged"] = frame["converged"].astype(bool)
    return frame


def _paper_cells(mark: str):
    """The paper's cells in :func:`table_i`'s layout (strings), and its converged cells."""
    paper = paper_table_i().set_index(list(TABLE_AXES))
    value = paper["iterations"].where(paper["converged"], paper["remaining_mm"])
    text = [
        _format_iterations(v) + mark if ok else _format_number(v)
        for v, ok in zip(value, paper["converged"], strict=True)
    ]
    cells = paper.assign(text=text)["text"].unstack("alpha")
    converged = paper["converged"].unstack("alpha")
    order = sorted(cells.columns, reverse=True)
    return cells[order], converged[order]


def table_i(frame, situation: str | None = None, mark: str = " ✓", compare: str | None = None):
    """The paper's Table I layout: rows ``(cov_ini, v, epsilon)``, columns ``alpha``.

    A cell is the median iterations to the tolerance (0.1 mm), followed by ``mark``, where the
    setting converges in a majority of seeds; else the median distance (mm) left after the
    last iteration (16). ``"error"`` when every run of the setting raised.

    Args:
        frame: rows of :func:`ilqg_rs.study.run` with columns ``cov_ini``, ``v``, ``epsilon``, ``alpha``.
        situation: the situation to show (required when the frame has several).
        mark: appended to converged cells.
        compare: ``"paper"``: each cell reads ``ours / paper's`` (:func:`paper_table_i`; the
            paper ran situation S once per setting); a setting the paper did not run shows
            ``–`` on its side.

    Returns:
        a DataFrame of strings; index ``(cov_ini, v, epsilon)``, columns ``alpha``.
        ``.attrs["converged"]`` holds the boolean table of converged cells, ``.attrs["values"]``
        the numbers, ``.attrs["count"]``/``.attrs["settings"]`` the converged and total settings;
        with ``compare="paper"`` also ``.attrs["paper_converged"]`` (the paper's converged cells
        of these settings) and ``.attrs["paper_count"]`` (how many).

    Raises:
        ValueError: several situations and none chosen; a ``compare`` other than ``"paper"``.
    """
    if compare not in (None, "paper"):
        raise ValueError(f"compare: expected None or 'paper', got {compare!r}")
    if situation is None and "situation" in frame and frame["situation"].nunique() > 1:
        raise ValueError(f"situation: the frame has several ({sorted(frame['situation'].unique())}); choose one")
    summary = summarize(frame, by=TABLE_AXES, situation=situation)
    values = summary["value"].unstack("alpha")
    converged = summary["converged"].unstack("alpha").fillna(False).astype(bool)
    errors = (summary["errors"] == summary["runs"]).unstack("alpha").fillna(False).astype(bool)
    # Columns as in the paper: alpha from large to small.
    order = sorted(values.columns, reverse=True)
    values, converged, errors = values[order], converged[order], errors[order]
    cells = values.copy().astype(object)
    for row in values.index:
        for column in values.columns:
            value = values.at[row, column]
            if errors.at[row, column]:
                cells.at[row, column] = "error"
            elif converged.at[row, column]:
                cells.at[row, column] = _format_iterations(value) + mark
            else:
                cells.at[row, column] = _format_number(value)
    cells.columns.name = "alpha"
    cells.attrs["converged"] = converged
    cells.attrs["values"] = values
    cells.attrs["count"] = int(summary["converged"].sum())
    cells.attrs["settings"] = len(summary)
    cells.attrs["situation"] = situation
    if compare == "paper":
        paper, paper_converged = _paper_cells(mark)
        paper = paper.reindex(index=cells.index, columns=cells.columns)
        paper_converged = paper_converged.reindex(index=cells.index, columns=cells.columns).fillna(False).astype(bool)
        for row in cells.index:
            for column in cells.columns:
                theirs = paper.at[row, column]
                cells.at[row, column] = f"{cells.at[row, column]} / {theirs if isinstance(theirs, str) else '–'}"
        cells.attrs["paper_converged"] = paper_converged
        cells.attrs["paper_count"] = int(paper_converged.to_numpy().sum())
    return cells


def _label(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def to_markdown(table, title: str | None = None, bold: bool = True) -> str:
    """Markdown of a :func:`table_i` table. Written out, not ``DataFrame.to_markdown``: that
    needs ``tabulate``, a dependency for one table, and cannot bold the converged cells or
    write a block's ``cov_ini`` once.

    One table; the ``cov_ini`` value is written on the first row of its block; converged
    cells are bold (when ``bold``). A legend and the count of converged settings follow.
    """
    names = list(table.index.names)
    header = [symbol(name) for name in names] + [f"{symbol('alpha')} = {_label(a)}" for a in table.columns]
    lines = []
    if title:
        lines += [f"**{title}**", ""]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join(["---"] * len(names) + ["---:"] * len(table.columns)) + "|")
    for _, labels, cells in _rendered_rows(table, lambda text: text, "**{}**" if bold else "{}"):
        lines.append("| " + " | ".join(labels + cells) + " |")
    if "count" in table.attrs:
        lines += ["", _legend(table)]
    return "\n".join(lines)


def _rendered_rows(table, escape, bold: str):
    """Per row of a :func:`table_i` table: whether a new block of the first index level starts,
    the index labels (the first level only where its block starts) and the cells, escaped by
    ``escape`` and, where converged, formatted by ``bold`` (a ``str.format`` pattern)."""
    converged = table.attrs.get("converged")
    previous = None
    for index, row in table.iterrows():
        index = index if isinstance(index, tuple) else (index,)
        labels = [escape(_label(v)) for v in index]
        starts = previous is None or index[0] != previous
        if not starts:
            labels[0] = ""
        previous = index[0]
        cells = []
        for column in table.columns:
            cell = escape(str(row[column]))
            if converged is not None and bool(converged.loc[index if len(index) > 1 else index[0], column]):
                cell = bold.format(cell)
            cells.append(cell)
        yield starts, labels, cells


def _legend(table) -> str:
    """The sentence under a rendered :func:`table_i` table."""
    legend = (
        f"Converged (majority of seeds): {table.attrs['count']}/{table.attrs['settings']} settings. "
        "✓: median iterations to the tolerance; otherwise the median distance left (mm)."
    )
    if "paper_count" in table.attrs:
        legend += (
            f" Each cell: ours / the paper's (one run on situation S; {table.attrs['paper_count']}/"
            f"{table.attrs['settings']} converged there)."
        )
    return legend


_LATEX_SPECIAL = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}"}


def _latex_number(value: Any) -> str:
    """A number for LaTeX math: powers of ten below 0.01 as ``10^{-k}``."""
    if isinstance(value, (int, float)) and 0 < value < 0.01:
        exponent = math.log10(value)
        if abs(exponent - round(exponent)) < 1e-9:
            return f"10^{{{round(exponent)}}}"
    return _label(value)


def _latex(text: str) -> str:
    text = "".join(_LATEX_SPECIAL.get(c, c) for c in text)
    return text.replace("✓", r"\checkmark").replace("–", "--")


def to_latex(table, caption: str | None = None, label: str | None = None, bold: bool = True) -> str:
    r"""LaTeX of a :func:`table_i` table: a ``table`` with a ``booktabs`` ``tabular`` (the
    preamble needs ``\usepackage{booktabs}``, and ``amssymb`` for ``\checkmark``).

    The ``cov_ini`` value is written on the first row of its block, a ``\midrule`` between
    blocks; converged cells are bold (when ``bold``). Written out, not ``Styler.to_latex``: that
    needs jinja2 at run time, and its block rows and rules would be styled by hand anyway.

    Args:
        table: a :func:`table_i` table (with ``compare="paper"`` too).
        caption: the caption; None: the legend of :func:`to_markdown`.
        label: ``\label{...}``, if given.
    """
    names = list(table.index.names)
    header = [_latex_symbol(name) for name in names]
    header += [f"${_SYMBOLS['alpha'][1]} = {_latex_number(a)}$" for a in table.columns]
    lines = [
        r"\begin{table}",
        r"\centering",
        r"\begin{tabular}{" + "l" * len(names) + "r" * len(table.columns) + "}",
        r"\toprule",
        " & ".join(header) + r" \\",
        r"\midrule",
    ]
    rows = _rendered_rows(table, _latex, r"\textbf{{{}}}" if bold else "{}")
    for i, (block_starts, labels, cells) in enumerate(rows):
        if block_starts and i > 0:
            lines.append(r"\midrule")
        lines.append(" & ".join(labels + cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    if caption is None and "count" in table.attrs:
        caption = _legend(table)
    if caption:
        lines.append(rf"\caption{{{_latex(caption)}}}")
    if label:
        lines.append(rf"\label{{{label}}}")
    lines.append(r"\end{table}")
    return "\n".join(lines)


def style_table_i(table, caption: str | None = None):
    """A ``pandas.Styler`` of a :func:`table_i` table: converged cells green, the others
    shaded by the distance left (needs jinja2). ``.to_html()`` gives the HTML."""
    converged = table.attrs["converged"]
    values = table.attrs["values"]

    def colours(_):
        import pandas as pd

        out = pd.DataFrame("", index=table.index, columns=table.columns)
        for row in table.index:
            for column in table.columns:
                if bool(converged.at[row, column]):
                    out.at[row, column] = "background-color: #b7e1b0; font-weight: bold"
                else:
                    value = values.at[row, column]
                    if value is None or not math.isfinite(value):
                        out.at[row, column] = "background-color: #dddddd"
                    else:
                        # 0.1 mm -> pale, >= 100 mm -> strong red.
                        level = min(max((math.log10(max(value, 0.1)) + 1.0) / 3.0, 0.0), 1.0)
                        red = int(255 - 80 * level)
                        out.at[row, column] = f"background-color: rgb(255, {red}, {red})"
        return out

    styler = table.style.apply(colours, axis=None)
    if caption is None and "count" in table.attrs:
        situation = table.attrs.get("situation")
        caption = (
            f"Table I{f' ({situation})' if situation else ''}: "
            f"{table.attrs['count']}/{table.attrs['settings']} settings converge; "
            "green: median iterations to 0.1 mm, else median distance left (mm)"
        )
    if caption:
        styler = styler.set_caption(caption)
    return styler
