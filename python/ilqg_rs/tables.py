"""The tables of a parameter study: aggregation over seeds and the paper's Table I layout.

The input is the DataFrame of :func:`ilqg_rs.study.run` (one row per run). :func:`summarize`
aggregates the seeds of each setting by majority, :func:`count_converged` counts the settings
that converge, :func:`table_i` lays them out as the paper's Table I (per ``cov_ini`` block, rows
``v`` x ``epsilon``, columns ``alpha``), and :func:`to_markdown` and :func:`style_table_i`
render it. ``ilqg_rs.study`` re-exports all five.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["TABLE_AXES", "count_converged", "style_table_i", "summarize", "table_i", "to_markdown"]

#: The columns that make a setting of the paper's grid.
TABLE_AXES = ("cov_ini", "v", "epsilon", "alpha")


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
    if value >= 100:
        return f"{value:.0f}"
    if value >= 1:
        return f"{value:.3g}"
    return f"{value:.2g}"


def _format_iterations(value: float) -> str:
    return f"{value:g}"


def table_i(frame, situation: str | None = None, mark: str = " ✓"):
    """The paper's Table I layout: rows ``(cov_ini, v, epsilon)``, columns ``alpha``.

    A cell is the median iterations to the tolerance (0.1 mm), followed by ``mark``, where the
    setting converges in a majority of seeds; else the median distance (mm) left after the
    last iteration (16). ``"error"`` when every run of the setting raised.

    Args:
        frame: rows of :func:`ilqg_rs.study.run` with columns ``cov_ini``, ``v``, ``epsilon``, ``alpha``.
        situation: the situation to show (required when the frame has several).
        mark: appended to converged cells.

    Returns:
        a DataFrame of strings; index ``(cov_ini, v, epsilon)``, columns ``alpha``.
        ``.attrs["converged"]`` holds the boolean table of converged cells, ``.attrs["values"]``
        the numbers, ``.attrs["count"]``/``.attrs["settings"]`` the converged and total settings.
    """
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
    return cells


def _label(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def to_markdown(table, title: str | None = None, bold: bool = True) -> str:
    """Markdown of a :func:`table_i` table (no ``tabulate`` needed).

    One table; the ``cov_ini`` value is written on the first row of its block; converged
    cells are bold (when ``bold``). A legend and the count of converged settings follow.
    """
    converged = table.attrs.get("converged")
    names = list(table.index.names)
    header = [_md(name) for name in names] + [f"α = {_label(a)}" for a in table.columns]
    lines = []
    if title:
        lines += [f"**{title}**", ""]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join(["---"] * len(names) + ["---:"] * len(table.columns)) + "|")
    previous = None
    for index, row in table.iterrows():
        index = index if isinstance(index, tuple) else (index,)
        labels = [_label(v) for v in index]
        if previous is not None and index[0] == previous:
            labels[0] = ""
        previous = index[0]
        cells = []
        for column in table.columns:
            cell = str(row[column])
            if bold and converged is not None and bool(converged.loc[index if len(index) > 1 else index[0], column]):
                cell = f"**{cell}**"
            cells.append(cell)
        lines.append("| " + " | ".join(labels + cells) + " |")
    if "count" in table.attrs:
        lines += [
            "",
            f"Converged (majority of seeds): {table.attrs['count']}/{table.attrs['settings']} settings. "
            "✓: median iterations to the tolerance; otherwise the median distance left (mm).",
        ]
    return "\n".join(lines)


def _md(name: str) -> str:
    return {"cov_ini": "cov_ini", "v": "v", "epsilon": "ε", "alpha": "α"}.get(name, name)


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
