"""Plots: the paper's learning curves (noise-free distance on a log scale per iteration)."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from ilqg_rs.tables import symbol


def learning_curve(history: Any, ax=None, label: str | None = None, tolerance: bool = True):
    """Noise-free distance (mm, log scale) before the first and after each iteration.

    Args:
        history: an ``ilqg_rs.History``.
        ax: a matplotlib Axes to draw on (a new figure when None).
        label: the legend entry.
        tolerance: draw the tolerance as a dashed line.

    Returns:
        the Axes.
    """
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 4))
    distances = history.distances
    ax.semilogy(range(len(distances)), distances, marker="o", label=label)
    if tolerance:
        ax.axhline(history.tolerance, color="grey", linestyle="--", linewidth=1)
    ax.set_xlabel("iteration")
    ax.set_ylabel("distance to target (mm)")
    ax.grid(True, which="both", alpha=0.3)
    if label is not None:
        ax.legend()
    return ax


def learning_curves(histories: Iterable[Any], labels: Iterable[str] | None = None, ax=None):
    """Several learning curves on one Axes (e.g. one per parameter value)."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 4))
    histories = list(histories)
    names: list[str | None] = list(labels) if labels is not None else [None] * len(histories)
    for i, (history, label) in enumerate(zip(histories, names, strict=False)):
        learning_curve(history, ax=ax, label=label, tolerance=(i == 0))
    return ax


def distance_vs_rollouts(
    runs: Any,
    ax=None,
    band: tuple[float, float] | None = (0.0, 1.0),
    tolerance: float | None = 0.1,
    max_rollouts: int | None = None,
):
    """Distance (mm, log scale) against rollouts used: per method, the median over its runs
    (seeds) and a band between two quantiles of them.

    Every rollout counts, as in the docs' tables: a learner's batches, its noise-free
    evaluations and confirmations, a baseline's every move. Each run is a step function (its
    distance changes only when it measures a better solution); a run that has stopped keeps its
    last distance.

    Args:
        runs: a mapping of method name -> list of runs, or a list of runs grouped by their
            labels; a run is an ``ilqg_rs.History`` or an :class:`ilqg_rs.baselines.Curve`.
        ax: the Axes (a new figure when None).
        band: the quantiles of the band over runs, ``(0, 1)`` the whole range, None: no band.
        tolerance: drawn as a dashed line (None: no line).
        max_rollouts: the right end of the axis (None: the longest run).

    Returns:
        the Axes.

    Raises:
        ValueError: no runs, a method without runs, or a band that is not two quantiles
            ``0 <= low < high <= 1``.
    """
    import matplotlib.pyplot as plt
    import numpy as np

    from ilqg_rs.baselines import Curve, curve_of_history

    def as_curve(run: Any, label: str) -> Curve:
        return run if isinstance(run, Curve) else curve_of_history(run, label)

    if isinstance(runs, dict):
        groups = {str(label): [as_curve(run, str(label)) for run in items] for label, items in runs.items()}
    else:
        groups = {}
        for run in runs:
            curve = as_curve(run, "ilqg_rs")
            groups.setdefault(curve.label, []).append(curve)
    if not groups or any(not curves for curves in groups.values()):
        raise ValueError("runs: expected at least one run per method")
    if band is not None and not (len(band) == 2 and 0.0 <= band[0] < band[1] <= 1.0):
        raise ValueError(f"band: expected two quantiles 0 <= low < high <= 1, got {band!r}")
    if ax is None:
        _, ax = plt.subplots(figsize=(7, 4.2))
    end = max_rollouts or max(int(curve.rollouts[-1]) for curves in groups.values() for curve in curves)
    grid = np.arange(end + 1)
    for index, (label, curves) in enumerate(groups.items()):
        colour = f"C{index % 10}"
        values = np.array([curve.at(grid) for curve in curves])
        name = f"{label} ({len(curves)} runs)" if len(curves) > 1 else label
        ax.step(grid, np.median(values, axis=0), where="post", color=colour, label=name)
        if band is not None and len(curves) > 1:
            low, high = np.quantile(values, band, axis=0)
            ax.fill_between(grid, low, high, step="post", color=colour, alpha=0.2, linewidth=0)
    if tolerance is not None:
        ax.axhline(tolerance, color="grey", linestyle="--", linewidth=1)
    ax.set_yscale("log")
    ax.set_xlim(0, end)
    ax.set_xlabel("rollouts")
    ax.set_ylabel("distance to target (mm)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return ax


# ---------------------------------------------------------------- parameter studies
# (``ilqg_rs.study``: one row per run, with a ``curve`` column of distances per iteration)


def _value_label(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _compact(value: Any) -> str:
    """A short tick label: ``1e-05`` as ``1e-5``, ``10000`` as ``1e4``."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value != 0:
        exponent = math.log10(abs(value))
        if (abs(value) >= 1e3 or abs(value) < 1e-2) and abs(exponent - round(exponent)) < 1e-9:
            return f"{'-' if value < 0 else ''}1e{round(exponent)}"
        return f"{value:g}"
    return str(value)


def success_heatmap(
    frame: Any,
    situation: str | None = None,
    rows: tuple[str, str] = ("v", "epsilon"),
    columns: str = "alpha",
    blocks: str = "cov_ini",
    axes=None,
    annotate: bool = True,
):
    """Heat map of the success rate (share of seeds reaching the tolerance) per setting, one
    panel per value of ``blocks`` (the layout of the paper's Table I).

    Args:
        frame: rows of ``ilqg_rs.study.run``.
        situation: the situation to show (None: all rows).
        rows: the two parameters on each panel's vertical axis (outer first).
        columns: the parameter on the horizontal axis (shown from large to small values).
        blocks: one panel per value of this parameter.
        axes: a sequence of Axes, one per block (new figure when None).
        annotate: write ``converged/runs`` in each cell.

    Returns:
        the Axes (a list).
    """
    import matplotlib.pyplot as plt
    import numpy as np

    from ilqg_rs.tables import summarize

    by = (blocks, *rows, columns)
    summary = summarize(frame, by=by, situation=situation)
    block_values = list(summary.index.get_level_values(blocks).unique())
    n_rows = len(summary.xs(block_values[0], level=blocks).index.droplevel(columns).unique())
    if axes is None:
        _, axes = plt.subplots(
            1,
            len(block_values),
            figsize=(2.6 * len(block_values) + 2.4, 1.2 + 0.32 * n_rows),
            squeeze=False,
            sharey=True,
            constrained_layout=True,
        )
        axes = list(axes[0])
    axes = list(axes)
    image = None
    for k, (ax, block) in enumerate(zip(axes, block_values, strict=False)):
        part = summary.xs(block, level=blocks)
        rate = part["success_rate"].unstack(columns)
        ok = part["n_converged"].unstack(columns)
        runs = part["runs"].unstack(columns)
        order = sorted(rate.columns, reverse=True)
        rate, ok, runs = rate[order], ok[order], runs[order]
        image = ax.imshow(rate.to_numpy(dtype=float), vmin=0.0, vmax=1.0, cmap="RdYlGn", aspect="auto")
        ax.set_xticks(range(len(order)), [_compact(c) for c in order])
        ax.set_xlabel(symbol(columns))
        ax.set_title(f"{symbol(blocks)} = {_compact(block)}", fontsize=10)
        # The outer row parameter's groups, separated by a line.
        outer = [idx[0] if isinstance(idx, tuple) else idx for idx in rate.index]
        for i in range(1, len(outer)):
            if outer[i] != outer[i - 1]:
                ax.axhline(i - 0.5, color="white", linewidth=2)
        if k == 0:
            labels = [
                "  ".join(f"{symbol(name)}={_compact(v)}" for name, v in zip(rows, idx, strict=True))
                for idx in (i if isinstance(i, tuple) else (i,) for i in rate.index)
            ]
            ax.set_yticks(range(len(rate.index)), labels, fontsize=8)
        else:
            ax.tick_params(axis="y", left=False)
        if annotate:
            for i in range(rate.shape[0]):
                for j in range(rate.shape[1]):
                    value = rate.iat[i, j]
                    if np.isfinite(value):
                        # Dark text on the pale middle of the colour map, white on its dark ends.
                        colour = "black" if 0.3 <= value <= 0.7 else "white"
                        ax.text(
                            j,
                            i,
                            f"{int(ok.iat[i, j])}/{int(runs.iat[i, j])}",
                            ha="center",
                            va="center",
                            fontsize=7,
                            color=colour,
                        )
    if image is not None:
        axes[0].figure.colorbar(image, ax=axes, label="success rate", shrink=0.8)
    if situation is not None:
        axes[0].figure.suptitle(f"Situation {situation}: runs reaching the tolerance")
    return axes


def _padded_curves(curves: Iterable[Any], length: int | None = None):
    """Curves of different lengths (runs stop at the tolerance) as one array, each padded with
    its last value (the controller kept)."""
    import numpy as np

    curves = [np.asarray(c, dtype=float) for c in curves if c is not None and len(c)]
    if not curves:
        return np.empty((0, 0))
    length = length or max(len(c) for c in curves)
    return np.array([np.concatenate([c, np.full(length - len(c), c[-1])])[:length] for c in curves])


def parameter_curves(
    frame: Any,
    parameter: str,
    situation: str | None = None,
    baseline: dict[str, Any] | None = None,
    ax=None,
    tolerance: float | None = 0.1,
    seeds: bool = True,
):
    """Learning curves per value of one parameter, the others at ``baseline``, like the
    paper's Figs. 3-4: the median over seeds of the noise-free distance (mm, log scale)
    against iterations, and each seed's curve thin.

    Args:
        frame: rows of ``ilqg_rs.study.run``.
        parameter: the column to vary.
        situation: the situation to show (None: all rows).
        baseline: values of the other varied parameters; default the paper's choice
            (``ilqg_rs.study.PAPER_CHOICE``) where it is in the frame, else each column's
            first value.
        ax: the Axes (a new figure when None).
        tolerance: draw it as a dashed line (None: no line).
        seeds: draw the individual runs too.

    Returns:
        the Axes.
    """
    import matplotlib.pyplot as plt
    import numpy as np

    from ilqg_rs.tables import PAPER_CHOICE, RESULT_COLUMNS

    if parameter not in frame:
        raise ValueError(f"parameter: no column {parameter!r}")
    if situation is not None:
        frame = frame[frame["situation"] == situation]
    varied = [
        c
        for c in frame.columns
        if c not in RESULT_COLUMNS and c not in ("situation", "seed", parameter) and frame[c].map(repr).nunique() > 1
    ]
    chosen = {}
    for column in varied:
        if baseline is not None and column in baseline:
            chosen[column] = baseline[column]
        elif column in PAPER_CHOICE and (frame[column] == PAPER_CHOICE[column]).any():
            chosen[column] = PAPER_CHOICE[column]
        else:
            chosen[column] = frame[column].iloc[0]
    mask = np.ones(len(frame), dtype=bool)
    for column, value in chosen.items():
        mask &= (frame[column] == value).to_numpy()
    selected = frame[mask]
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 4))
    for index, (value, group) in enumerate(selected.groupby(parameter, sort=True)):
        colour = f"C{index % 10}"
        curves = _padded_curves(group["curve"])
        if curves.size == 0:
            continue
        if seeds:
            for curve in curves:
                ax.semilogy(range(len(curve)), curve, color=colour, alpha=0.25, linewidth=0.8)
        n_ok = int(group["converged"].sum())
        ax.semilogy(
            range(curves.shape[1]),
            np.median(curves, axis=0),
            color=colour,
            marker="o",
            markersize=3,
            label=f"{parameter} = {_value_label(value)} ({n_ok}/{len(group)})",
        )
    if tolerance is not None:
        ax.axhline(tolerance, color="grey", linestyle="--", linewidth=1)
    ax.set_xlabel("iteration")
    ax.set_ylabel("distance to target (mm)")
    fixed = ", ".join(f"{k} = {_value_label(v)}" for k, v in chosen.items())
    ax.set_title((f"{situation}: " if situation else "") + (fixed or parameter), fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return ax


def parameter_figure(
    frame: Any,
    situation: str | None = None,
    parameters: Iterable[str] = ("cov_ini", "v", "epsilon", "alpha"),
    baseline: dict[str, Any] | None = None,
):
    """One :func:`parameter_curves` panel per parameter (a 2-column grid); returns the Figure."""
    import math

    import matplotlib.pyplot as plt

    parameters = [p for p in parameters if p in frame]
    n_rows = max(1, math.ceil(len(parameters) / 2))
    fig, axes = plt.subplots(n_rows, 2, figsize=(11, 3.8 * n_rows), squeeze=False, constrained_layout=True)
    for ax, parameter in zip(axes.flat, parameters, strict=False):  # spare axes are hidden below
        parameter_curves(frame, parameter, situation=situation, baseline=baseline, ax=ax)
    for ax in list(axes.flat)[len(parameters) :]:
        ax.set_visible(False)
    return fig
