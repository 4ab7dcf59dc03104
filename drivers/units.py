"""Axis units <-> drive counts, and the int32 range every count must fit.

This module owns :class:`AxisScale` (one axis's conversion and its setpoint
checks), :func:`axis_scales` (the four of a configuration) and the int32
limits.  It imports only :mod:`.base` (for :class:`SetpointRefused`); the
master, the simulated drives and the ideal drives convert through it, so a
setpoint means the same counts everywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .base import SetpointRefused

INT32_MIN = -(2 ** 31)
INT32_MAX = 2 ** 31 - 1


@dataclass(frozen=True, slots=True)
class AxisScale:
    """Axis units <-> drive counts for one axis: counts = round(sign * q * counts_per_unit) + offset.

    ``limits`` are the joint limits in axis units; a setpoint outside them, or whose
    counts fall outside int32, is refused (never clamped, never wrapped).  Velocities
    (0x60B1, 0x606C) are in drive velocity units, ``velocity_counts_per_unit`` per axis
    unit/s (None: ``counts_per_unit``, i.e. counts/s).
    """
    axis: str
    node_id: int
    counts_per_unit: float
    sign: int
    offset_counts: int
    limits: tuple[float, float]
    velocity_counts_per_unit: float | None = None

    @property
    def velocity_factor(self) -> float:
        """Drive velocity units per axis unit/s."""
        v = self.velocity_counts_per_unit
        return self.counts_per_unit if v is None else v

    def to_counts(self, q: float) -> int:
        """Target counts of position ``q`` (axis units); raises :class:`SetpointRefused`.

        ``q`` must be a finite int or float (numpy floats are floats); bool is refused."""
        if not isinstance(q, (int, float)) or isinstance(q, bool) or not math.isfinite(q):
            raise SetpointRefused(self.axis, self.node_id, q, "not a finite number")
        lo, hi = self.limits
        if not lo <= q <= hi:
            raise SetpointRefused(self.axis, self.node_id, q,
                                  f"outside the joint limits [{lo:g}, {hi:g}]")
        return self._checked(round(self.sign * q * self.counts_per_unit) + self.offset_counts, q)

    def velocity_to_counts(self, dq: float) -> int:
        """Velocity ``dq`` (axis units/s) in drive velocity units (0x60B1); raises :class:`SetpointRefused`."""
        if not isinstance(dq, (int, float)) or isinstance(dq, bool) or not math.isfinite(dq):
            raise SetpointRefused(self.axis, self.node_id, dq, "velocity not a finite number")
        return self._checked(round(self.sign * dq * self.velocity_factor), dq)

    def from_counts(self, counts: int) -> float:
        """Position in axis units of a drive position in counts."""
        return (counts - self.offset_counts) / (self.sign * self.counts_per_unit)

    def velocity_from_counts(self, counts_per_s: int) -> float:
        """Velocity in axis units/s of a drive velocity (0x606C, drive velocity units)."""
        return counts_per_s / (self.sign * self.velocity_factor)

    def length_to_counts(self, length: float) -> int:
        """An unsigned distance (e.g. the following-error window) in counts."""
        return round(abs(length) * self.counts_per_unit)

    def _checked(self, counts: int, value: float) -> int:
        if not INT32_MIN <= counts <= INT32_MAX:
            raise SetpointRefused(self.axis, self.node_id, value,
                                  f"{counts} counts is outside int32 [{INT32_MIN}, {INT32_MAX}]")
        return counts


def axis_scales(cfg) -> tuple[AxisScale, ...]:
    """The four :class:`AxisScale` of a :class:`athena_hil.config.RobotConfig`."""
    return tuple(AxisScale(a.name, a.node_id, a.counts_per_unit, a.sign, a.offset_counts, lim,
                           a.velocity_counts_per_unit)
                 for a, lim in zip(cfg.drives.axes, cfg.limits.joints.position, strict=True))
