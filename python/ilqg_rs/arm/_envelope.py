"""The safety envelope of :class:`~ilqg_rs.arm.client.KstArm`: its checks, its parameters for run
logs, the rounding of approved commands for the wire, and the envelope-limited way back to ``x0``.

An envelope is ``ilqg_rs.SafetyEnvelope`` or any object with ``apply(u, x)`` (the approved
command, clipped or refused) and ``contains(u, x)``, on 7 joints in degrees.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ilqg_rs.arm import protocol as kst
from ilqg_rs.arm._link import _N_JOINTS

_ENVELOPE_FIELDS = ("low", "high", "max_step", "center", "max_distance", "mode")


def _refusal(message: str) -> Exception:
    """The envelope's own refusal type (a ``ValueError``)."""
    from ilqg_rs._core import EnvelopeViolation

    return EnvelopeViolation(message)


def checked_envelope(envelope: Any) -> Any:
    """``envelope`` if it has ``apply(u, x)`` and ``contains(u, x)`` (and 7 joints where it says
    how many), else a ``ValueError`` naming it."""
    if not (callable(getattr(envelope, "apply", None)) and callable(getattr(envelope, "contains", None))):
        raise ValueError("envelope: expected an object with apply(u, x) and contains(u, x)")
    for name in ("low", "high"):
        bound = getattr(envelope, name, None)
        if bound is not None and np.shape(bound) != (_N_JOINTS,):
            raise ValueError(f"envelope: expected {_N_JOINTS} joints, its {name} has shape {np.shape(bound)}")
    return envelope


def describe_envelope(envelope: Any) -> dict[str, Any]:
    """The envelope's parameters as plain values (its type name when it has none of them)."""
    described: dict[str, Any] = {}
    for name in _ENVELOPE_FIELDS:
        value = getattr(envelope, name, None)
        if value is not None:
            described[name] = value if isinstance(value, str) else np.asarray(value, dtype=np.float64).tolist()
    return described or {"type": type(envelope).__qualname__}


def wire_radians(envelope: Any, safe: np.ndarray, x: np.ndarray, decimals: int) -> np.ndarray:
    """Radians with ``decimals`` decimals for the envelope-approved ``safe`` (degrees), each
    joint rounded to the nearest wire value that keeps the command inside the envelope."""
    step = 10.0**-decimals
    rad = np.radians(safe)
    wire = kst.quantize(rad, decimals)
    if envelope.contains(np.degrees(wire), x):
        return wire
    for j in range(_N_JOINTS):
        trial = safe.copy()  # the other joints at their approved values, degrees
        choices = [wire[j]] + [float(f"{v:.{decimals}f}") for v in (wire[j] - step, wire[j] + step)]
        choices.sort(key=lambda v: abs(v - rad[j]))
        for value in choices:
            trial[j] = np.degrees(value)
            if envelope.contains(trial, x):
                wire[j] = value
                break
        else:
            raise _refusal(
                f"joint {j + 1}: no {decimals}-decimal radian value near {safe[j]:.6f} degrees lies inside the envelope"
            )
    if not envelope.contains(np.degrees(wire), x):
        raise _refusal(f"the rounded command {np.degrees(wire).tolist()} degrees is outside the envelope")
    return wire


def toward(envelope: Any, x: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """``goal`` if the envelope allows it from ``x``, else the farthest allowed point of
    ``x + f (goal - x)`` for f = 1/2, 1/4, ..."""
    if envelope.contains(goal, x):
        return goal
    fraction = 0.5
    while fraction > 1e-4:
        point = x + fraction * (goal - x)
        if envelope.contains(point, x):
            return point
        fraction /= 2
    raise _refusal(f"reset: the envelope allows no move from {x.tolist()} toward x0 {goal.tolist()} degrees")
