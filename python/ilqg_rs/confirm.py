"""Confirming a success: the tolerance must hold for a bound, not for one lucky measurement.

When a noise-free rollout's measured final distance falls below the tolerance, ``learn``
rolls the same controller out again (noise-free) and decides on these fresh measurements
``d_1 .. d_k`` alone: the triggering one was selected for being low (it won the line search's
comparison and passed the tolerance), so it would bias the verdict towards success. With their
mean ``m`` and standard deviation ``s``, the one-sided upper confidence bound is
``m + t s / sqrt(k)`` (``t`` the Student-t quantile of the confidence, ``k - 1`` degrees of
freedom), decided from ``min_measurements`` on (two measurements that happen to agree would
give a confident bound on nothing). The success is confirmed when that bound is below the
tolerance; it is refuted when the lower bound ``m - t s / sqrt(k)`` is at or above it, or when
``max_measurements`` are spent without a decision. The measured distance of a noisy pose is
biased upwards (noise adds in quadrature), so the mean of measured distances errs on the safe
side.

An environment that declares ``exact_measurements = True`` reports the same numbers for the
same noise-free rollout; one measurement is then the truth and no rollout is repeated.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

__all__ = ["Confirmation", "confirm", "student_t_quantile"]


@dataclasses.dataclass(frozen=True)
class Confirmation:
    """The outcome of a confirmation.

    Attributes:
        confirmed: the upper bound is below the tolerance.
        distance: mean of the measured final distances, mm.
        bound: the upper confidence bound on the distance, mm (the distance itself for an
            exact environment).
        measurements: the fresh measurements of the final distance, mm (none for an exact
            environment, where the triggering one is the truth).
        confidence: of the bound (one-sided).
        method: ``"exact measurements"`` or ``"repeated rollouts"``.
    """

    confirmed: bool
    distance: float
    bound: float
    measurements: tuple[float, ...]
    confidence: float
    method: str

    @property
    def rollouts(self) -> int:
        """Rollouts run to confirm (the triggering one is not counted here)."""
        return len(self.measurements)

    def as_row(self) -> dict[str, float | int | bool | str]:
        """The fields a history row records."""
        return {
            "confirmed": self.confirmed,
            "confirmed_distance": self.distance,
            "distance_bound": self.bound,
            "confirmations": self.rollouts,
            "confirmation": self.method,
        }


def confirm(
    first: float,
    measure: Callable[[], float],
    tolerance: float,
    *,
    exact: bool,
    confidence: float = 0.99,
    min_measurements: int = 3,
    max_measurements: int = 8,
) -> Confirmation:
    """Decides whether a controller whose noise-free rollout measured ``first`` (mm, below
    ``tolerance``) truly reaches the tolerance, calling ``measure()`` (one more noise-free
    rollout, its final distance in mm) as often as needed: at least ``min_measurements`` and at
    most ``max_measurements`` times.

    Raises:
        ValueError: a confidence outside (0.5, 1), or measurement counts that are not
            ``2 <= min_measurements <= max_measurements``.
    """
    if not (0.5 < confidence < 1.0):
        raise ValueError(f"confidence: expected a number in (0.5, 1), got {confidence}")
    if not (isinstance(min_measurements, int) and min_measurements >= 2):
        raise ValueError(f"min_measurements: expected an integer >= 2, got {min_measurements!r}")
    if not (isinstance(max_measurements, int) and max_measurements >= min_measurements):
        raise ValueError(f"max_measurements: expected an integer >= min_measurements, got {max_measurements!r}")
    if exact:
        return Confirmation(first < tolerance, first, first, (), confidence, "exact measurements")
    measurements: list[float] = []
    while True:
        measurements.append(float(measure()))
        if len(measurements) < min_measurements:
            continue
        mean, half_width = _interval(measurements, confidence)
        decided = mean + half_width < tolerance or mean - half_width >= tolerance
        if decided or len(measurements) >= max_measurements:
            bound = mean + half_width
            return Confirmation(bound < tolerance, mean, bound, tuple(measurements), confidence, "repeated rollouts")


def _interval(values: Sequence[float], confidence: float) -> tuple[float, float]:
    """The mean and the half width ``t s / sqrt(k)`` of the one-sided bound."""
    k = len(values)
    mean = math.fsum(values) / k
    s = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (k - 1))
    return mean, student_t_quantile(confidence, k - 1) * s / math.sqrt(k)


def student_t_quantile(p: float, dof: int) -> float:
    """The ``p``-quantile of Student's t with ``dof`` degrees of freedom (``p`` in (0, 1)).

    The distribution function is ``1 - I_x(dof/2, 1/2) / 2`` for ``t > 0``, ``x = dof / (dof +
    t^2)``, with the regularised incomplete beta ``I`` by its continued fraction; the quantile
    is found by bisection to full precision. Written out so that the package needs no SciPy
    for one quantile (the tests compare it with tabulated values).
    """
    if not (0.0 < p < 1.0) or dof < 1:
        raise ValueError(f"p, dof: expected p in (0, 1) and dof >= 1, got {p}, {dof}")
    if p < 0.5:
        return -student_t_quantile(1.0 - p, dof)

    def cdf(t: float) -> float:
        return 1.0 - 0.5 * _incomplete_beta(dof / (dof + t * t), dof / 2.0, 0.5)

    lo, hi = 0.0, 1.0
    while cdf(hi) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    return 0.5 * (lo + hi)


def _incomplete_beta(x: float, a: float, b: float) -> float:
    """The regularised incomplete beta function ``I_x(a, b)``, ``0 <= x <= 1``."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    # The continued fraction converges fast for x < (a + 1) / (a + b + 2); use the symmetry otherwise.
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_fraction(x, a, b) / a
    return 1.0 - math.exp(log_front) * _beta_fraction(1.0 - x, b, a) / b


def _beta_fraction(x: float, a: float, b: float) -> float:
    """The continued fraction of the incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    result = d
    for m in range(1, 300):
        for numerator in (
            m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            result *= c * d
        if abs(c * d - 1.0) < 1e-15:
            break
    return result
