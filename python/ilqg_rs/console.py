"""What the command line prints of a run (a line per iteration under a header, the outcome)
and the exit codes it returns."""

from __future__ import annotations

from ilqg_rs.history import History, Row

__all__ = [
    "COLUMNS",
    "EXIT_INTERRUPTED",
    "EXIT_LINK",
    "EXIT_NOT_REACHED",
    "EXIT_NOT_STARTED",
    "EXIT_REACHED",
    "EXIT_START",
    "EXIT_USAGE",
    "header",
    "line",
    "outcome",
    "print_row",
]

#: Exit codes of ``python -m ilqg_rs``.
EXIT_REACHED = 0  # the tolerance was reached (or the dry run ended)
EXIT_NOT_STARTED = 1  # the operator did not confirm: nothing moved
EXIT_USAGE = 2  # bad arguments, or a run log that cannot take this run: nothing moved
EXIT_LINK = 3  # the link to the arm failed (refused, dropped, silent, nak, garbled)
EXIT_NOT_REACHED = 4  # learning ended without reaching the tolerance
EXIT_START = 5  # the arm is not where the run needs it: nothing moved
EXIT_INTERRUPTED = 130  # Ctrl-C

#: The row's fields the command line prints: field, title, format.
COLUMNS = (
    ("iteration", "it", "{:>3d}"),
    ("total_rollouts", "rollouts", "{:>8d}"),
    ("epsilon", "epsilon", "{:>9.3g}"),
    ("eta", "eta", "{:>9.3g}"),
    ("kl", "KL", "{:>9.3g}"),
    ("accepted", "accepted", "{!s:>8}"),
    ("mean_cost", "mean cost", "{:>11.5g}"),
    ("distance", "distance mm", "{:>11.4g}"),
    ("spread", "spread mm", "{:>9.3g}"),
)


def header() -> str:
    """The titles of the columns, right-aligned over them."""
    widths = [len(fmt.format(0 if name != "accepted" else True)) for name, _, fmt in COLUMNS]
    return "  ".join(title.rjust(max(w, len(title))) for (_, title, _), w in zip(COLUMNS, widths, strict=True))


def line(row: Row) -> str:
    """An iteration's line; after a restart, a note before it (the arm went back to x0)."""
    cells = [fmt.format(getattr(row, name)).rjust(len(title)) for name, title, fmt in COLUMNS]
    text = "  ".join(cells)
    if row.restart:
        return f"(the run had stalled: iteration {row.iteration} began anew from x0 with another seed)\n{text}"
    return text


def print_row(row: Row) -> None:
    """``learn``'s callback that prints each iteration's line as it ends."""
    print(line(row), flush=True)


def outcome(history: History, tolerance: float) -> str:
    """Whether the run reached ``tolerance`` (mm), its final distance, iterations and rollouts."""
    reached = "reached" if history.converged else "did not reach"
    return (
        f"{reached} {tolerance} mm: final distance {history.final_distance:.4g} mm after "
        f"{history.iterations} iterations and {history.rollouts} rollouts"
    )
