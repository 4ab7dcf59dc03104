"""Space-mouse deflection -> velocity command per axis (the paper's Definition 1, with hysteresis).

Each channel (x, y, z and the optional twist) maps |deflection| in [0, 1] to a
sign-preserving staircase of velocity levels.  With breakpoints b_1 < ... < b_n
and hysteresis h (config ``command.hysteresis``; config guarantees h is smaller
than every breakpoint gap), per axis:

* level j is ENTERED (from below) when |d| >= b_j;
* level j is LEFT downwards when |d| < b_j - h.

So a hand resting on a breakpoint does not make the level chatter.  With h = 0
this is exactly the paper's mapping: level = the largest j with |d| >= b_j.
The sign of the command is the sign of the current deflection.

Input hygiene (the mapper is the one place that sees raw readings), on every value
of every sample: values outside [-1, 1] are clamped and counted; a non-finite value
(NaN, +-inf) or a value that is not a number is not a deflection: it maps to 0 and
is counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real
from typing import NamedTuple, Sequence

from athena_hil.config import CommandConfig, Staircase

AXES = ("x", "y", "z", "twist")


class Deflection(NamedTuple):
    """One space-mouse reading, in device units: nominally in [-1, 1] per channel.

    Not checked here: the input sources pass readings as the device gives them, and
    :meth:`CommandMapper.map` clamps and counts.  A device without twist reads twist 0.
    """
    x: float
    y: float
    z: float
    twist: float = 0.0


@dataclass(frozen=True, slots=True)
class AxisCommand:
    """One axis's command.

    ``v``: signed velocity of the level (mm/s, or rad/s for twist).
    ``a_max``: the level's a_max (mm/s^2 or rad/s^2).  Level 0 (rest) has no
    a_max of its own: it carries the a_max of the level being left (0.0 if the
    axis never moved).  The smoother takes the larger of the previous target's
    and this a_max for the transition, so either value gives the same plan.
    ``level``: 0 = rest, j = the j-th level (the sign is in ``v``).
    """
    v: float
    a_max: float
    level: int


@dataclass(frozen=True, slots=True)
class MappedCommand:
    """The command for all four channels from one deflection sample, plus input flags."""
    axes: tuple[AxisCommand, AxisCommand, AxisCommand, AxisCommand]   # x, y, z, twist
    clamped: tuple[bool, bool, bool, bool]       # this sample's value was outside [-1, 1]
    non_finite: tuple[bool, bool, bool, bool]    # this sample's value was NaN/inf/not a number

    @property
    def any_clamped(self) -> bool:
        return any(self.clamped)

    @property
    def any_non_finite(self) -> bool:
        return any(self.non_finite)


_REST = AxisCommand(0.0, 0.0, 0)


def as_deflection(values: Sequence[float]) -> Deflection:
    """``values`` as a :class:`Deflection`: a Deflection as it is, any other sequence of
    3 (x, y, z) or 4 (x, y, z, twist) values through ``Deflection(*values)``.

    Raises ValueError for another number of values (a programming error in the input
    layer, not a bad reading).
    """
    if isinstance(values, Deflection):
        return values
    try:
        n = len(values)
    except TypeError:
        raise ValueError(f"deflection: found {values!r}, expected a Deflection (x, y, z, twist)") from None
    if n not in (3, 4):
        raise ValueError(f"deflection: found {n} values, expected 3 (x, y, z) or 4 (x, y, z, twist)")
    return Deflection(*values)


def _reading(raw: object) -> float:
    """``raw`` as a float; NaN for what is not a real number (a string, a bool, None).
    numpy scalars are numbers.Real and convert."""
    if isinstance(raw, bool) or not isinstance(raw, Real):
        return math.nan
    return float(raw)


class _Channel:
    """Level state of one axis on one staircase."""

    __slots__ = ("breakpoints", "levels", "a_max", "hysteresis", "level", "left_a_max")

    def __init__(self, st: Staircase, hysteresis: float):
        self.breakpoints = st.breakpoints
        self.levels = st.levels
        self.a_max = st.a_max
        self.hysteresis = hysteresis
        self.level = 0
        self.left_a_max = 0.0

    def map(self, d: float) -> AxisCommand:
        mag = abs(d)
        bps = self.breakpoints
        memoryless_level = 0
        while memoryless_level < len(bps) and mag >= bps[memoryless_level]:
            memoryless_level += 1
        level = self.level
        if memoryless_level >= level:
            level = memoryless_level
        else:
            # Hold the current level until |d| falls below its breakpoint minus h.
            while level > memoryless_level and mag < bps[level - 1] - self.hysteresis:
                level -= 1
        if level == 0:
            if self.level:
                self.left_a_max = self.a_max[self.level - 1]
            self.level = 0
            return AxisCommand(0.0, self.left_a_max, 0)
        self.level = level
        v = self.levels[level - 1]
        return AxisCommand(v if d > 0 else -v, self.a_max[level - 1], level)


class CommandMapper:
    """Per-robot mapper with explicit per-axis level state (x, y, z + twist).

    Deterministic: the output depends only on the config and the sequence of
    deflections given to :meth:`map`.  ``clamped_count`` and ``nan_count``
    count individual values (not samples) since construction.
    """

    def __init__(self, command_cfg: CommandConfig):
        self.config = command_cfg
        self._channels = [_Channel(command_cfg.staircase, command_cfg.hysteresis) for _ in range(3)]
        self._twist = _Channel(command_cfg.twist, command_cfg.hysteresis)
        self.clamped_count = 0
        self.nan_count = 0          # non-finite or non-numeric values

    def map(self, deflection: Deflection) -> MappedCommand:
        """Map one sample.

        ``deflection``: a :class:`Deflection`; any other sequence of 3 or 4 values is
        converted by :func:`as_deflection` (ValueError for another count).  Every value is
        checked: non-finite or not a number -> 0 and flagged, outside [-1, 1] -> clamped
        and flagged; both are counted.
        """
        clean: list[float] = []
        clamped: list[bool] = []
        non_finite: list[bool] = []
        for raw in as_deflection(deflection):
            d = _reading(raw)
            finite = math.isfinite(d)
            if not finite:
                self.nan_count += 1
                d = 0.0
            out_of_range = d > 1.0 or d < -1.0
            if out_of_range:
                self.clamped_count += 1
                d = 1.0 if d > 0 else -1.0
            clean.append(d)
            clamped.append(out_of_range)
            non_finite.append(not finite)
        x, y, z, twist = clean
        axes = (self._channels[0].map(x), self._channels[1].map(y), self._channels[2].map(z),
                self._twist.map(twist) if self.config.twist_enabled else _REST)
        return MappedCommand(axes, tuple(clamped), tuple(non_finite))

    @property
    def levels(self) -> tuple[int, int, int, int]:
        """Current level index per axis (x, y, z, twist)."""
        return tuple(c.level for c in self._channels) + (self._twist.level,)
