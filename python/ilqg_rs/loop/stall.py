"""A run that has stalled far from its target, and the seed it begins anew with."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ilqg_rs.history import Row

__all__ = ["STALL_FLOOR", "STALL_ITERATIONS", "STALL_SHRINK", "restart_seed", "stalled"]

#: A run has stalled when each of its last ``STALL_ITERATIONS`` iterations kept the distance
#: above ``STALL_SHRINK`` of the one before, all of them above ``STALL_FLOOR`` times the
#: tolerance: held in a local minimum (how the values were chosen: the docs' method page).
STALL_ITERATIONS = 2
STALL_SHRINK = 0.9
STALL_FLOOR = 10.0


def stalled(distances: Any, tolerance: float) -> bool:
    """Whether a run whose kept distances (mm, the first before its first iteration) are
    ``distances`` has stalled: each of the last ``STALL_ITERATIONS`` iterations kept the
    distance above ``STALL_SHRINK`` of the one before, every one of them above ``STALL_FLOOR``
    times the ``tolerance``.

    Raises:
        ValueError: ``distances`` is not a 1-D sequence of finite numbers >= 0, or
            ``tolerance`` is not a positive number."""
    expected = f"distances: expected a 1-D sequence of finite numbers >= 0 (mm), got {distances!r}"
    try:
        values = np.asarray(distances, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(expected) from None
    if values.ndim != 1 or not np.all(np.isfinite(values)) or np.any(values < 0):
        raise ValueError(expected)
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance: expected a positive number of mm, got {tolerance}")
    last = values[-(STALL_ITERATIONS + 1) :]
    if len(last) < STALL_ITERATIONS + 1:
        return False
    floor = STALL_FLOOR * tolerance
    return all(after > STALL_SHRINK * before and after > floor for before, after in itertools.pairwise(last))


def restart_seed(
    rows: Sequence[Row], initial_distance: float, tolerance: float, restarts: int, seed: int
) -> int | None:
    """The seed the next iteration restarts the learner with, or None: the run has stalled
    since its last restart and has restarts left. The ``k``-th restart's seed is derived from
    the run's ``seed`` and ``k`` (reproducible, and unlike ``seed + k`` not another run's)."""
    begun = [i for i, row in enumerate(rows) if row.restart]
    if len(begun) >= restarts:
        return None
    since = rows[begun[-1] :] if begun else rows
    # A restarted learner's first step is measured against the start, like the first one.
    distances = [initial_distance] + [row.distance for row in since]
    if not stalled(distances, tolerance):
        return None
    derived = np.random.SeedSequence([seed, len(begun) + 1]).generate_state(1, dtype=np.uint64)[0]
    return int(derived)
