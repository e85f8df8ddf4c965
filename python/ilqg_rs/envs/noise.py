"""Measurement models: what a real arm adds to every number it reports.

Units: joint angles in degrees, positions in millimetres.

* ``tool``: each measured tool point gets fresh ``N(0, tool^2)`` noise per coordinate (an
  external tracker, or the controller's forward kinematics of noisy joints);
* ``encoder``: each measured joint angle gets fresh ``N(0, encoder^2)`` noise;
* ``repeatability``: the pose an arm reaches differs from the command by fresh
  ``N(0, repeatability^2)`` per joint at every move;
* ``start``: ``reset()`` lands at ``x0 + N(0, start^2)`` per joint, differently each time.

KUKA gives the LBR iiwa 14 R820's pose repeatability (ISO 9283) as ±0.15 mm;
:meth:`MeasurementNoise.arm_like` is the level the benchmarks call arm-like. The environments
that wear a model (``IiwaPositioning(noise=...)``, ``FakeKstServer(noise=...)``) keep the true
state and true tool points for tests and benchmarks; the learner only ever sees measurements.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np

__all__ = ["MeasurementNoise", "NoiseSource"]


@dataclasses.dataclass(frozen=True)
class MeasurementNoise:
    """Standard deviations of a measurement model (see the module docstring).

    Args:
        tool: mm per coordinate of each measured tool point.
        encoder: degrees per measured joint angle.
        repeatability: degrees per joint between the command and the pose reached, per move.
        start: degrees per joint between ``x0`` and the pose ``reset()`` reaches.

    Raises:
        ValueError: a negative, NaN or infinite level, named.
    """

    tool: float = 0.0
    encoder: float = 0.0
    repeatability: float = 0.0
    start: float = 0.0

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or value < 0:
                raise ValueError(f"{field.name}: expected a finite standard deviation >= 0, got {value!r}")
            object.__setattr__(self, field.name, float(value))

    @classmethod
    def arm_like(cls) -> MeasurementNoise:
        """Tool points 0.02 mm, encoders 0.001°, repeatability 0.001°, start scatter 0.005°."""
        return cls(tool=0.02, encoder=0.001, repeatability=0.001, start=0.005)

    @property
    def exact(self) -> bool:
        """Whether every level is zero (measurements are the truth)."""
        return not any(dataclasses.astuple(self))


class NoiseSource:
    """Draws the noise of a :class:`MeasurementNoise`, seeded and reproducible.

    Each method takes true values and returns what the arm reports (or reaches), with fresh
    noise; with ``noise=None`` (or all levels zero) every method returns its input unchanged
    (a copy) and draws nothing.
    """

    def __init__(self, noise: MeasurementNoise | None, seed: int | None = None):
        if noise is not None and not isinstance(noise, MeasurementNoise):
            raise TypeError(f"noise: expected an ilqg_rs.envs.MeasurementNoise or None, got {type(noise).__name__}")
        self.noise = noise if noise is not None else MeasurementNoise()
        self._rng = np.random.default_rng(seed)

    @property
    def exact(self) -> bool:
        return self.noise.exact

    def _add(self, values: np.ndarray, scale: float) -> np.ndarray:
        values = np.array(values, dtype=np.float64)
        if scale > 0:
            values += scale * self._rng.standard_normal(values.shape)
        return values

    def start(self, x0: np.ndarray, count: int | None = None) -> np.ndarray:
        """True start poses: ``x0`` ``(n,)`` scattered, one ``(n,)`` or ``count`` of them ``(count, n)``."""
        poses = x0 if count is None else np.broadcast_to(x0, (count, *np.shape(x0)))
        return self._add(poses, self.noise.start)

    def reached(self, command: np.ndarray) -> np.ndarray:
        """True poses reached for commands ``(..., n)``."""
        return self._add(command, self.noise.repeatability)

    def joints(self, true: np.ndarray) -> np.ndarray:
        """Measured joints for true joints ``(..., n)``."""
        return self._add(true, self.noise.encoder)

    def points(self, true: np.ndarray) -> np.ndarray:
        """Measured tool points for true ones ``(..., P, 3)``."""
        return self._add(true, self.noise.tool)
