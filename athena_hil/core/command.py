"""Space-mouse deflection -> velocity command per axis (seed Definition 1, with hysteresis).

Each channel (x, y, z and the optional twist) maps |deflection| in [0, 1] to a
sign-preserving staircase of velocity levels.  With breakpoints b_1 < ... < b_n
and hysteresis h (config ``command.hysteresis``; config guarantees h is smaller
than every breakpoint gap), per axis:

* level j is ENTERED (from below) when |d| >= b_j;
* level j is LEFT downwards when |d| < b_j - h.

So a hand resting on a breakpoint does not make the level chatter.  With h = 0
this is exactly the seed's mapping: level = the largest j with |d| >= b_j.
The sign of the command is the sign of the current deflection.

Input hygiene (the mapper is the one place that sees raw readings):
values outside [-1, 1] are clamped and counted; a non-finite value (NaN, +-inf)
or a value that is not a number is not a deflection: it maps to 0 and is counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real
from typing import Sequence

from athena_hil.config import CommandConfig, Staircase

AXES = ("x", "y", "z", "twist")


@dataclass(frozen=True)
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


@dataclass(frozen=True)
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
_NO_FLAGS = (False, False, False, False)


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
        seed_level = 0
        while seed_level < len(bps) and mag >= bps[seed_level]:
            seed_level += 1
        level = self.level
        if seed_level >= level:
            level = seed_level
        else:
            # Hold the current level until |d| falls below its breakpoint minus h.
            while level > seed_level and mag < bps[level - 1] - self.hysteresis:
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

    def map(self, deflection: Sequence[float]) -> MappedCommand:
        """Map one sample (x, y, z[, twist]); twist is 0 when omitted.

        Raises ValueError for a sample that does not have 3 or 4 values (a
        programming error in the input layer, not a bad reading).
        """
        n = len(deflection)
        if n not in (3, 4):
            raise ValueError(f"deflection: found {n} values, expected 3 (x, y, z) or 4 (x, y, z, twist)")
        values = (*deflection, 0.0) if n == 3 else deflection
        d0, d1, d2, d3 = values
        # The loop's usual sample: four plain floats in [-1, 1] (NaN fails the comparisons).
        if (type(d0) is float and type(d1) is float and type(d2) is float and type(d3) is float
                and -1.0 <= d0 <= 1.0 and -1.0 <= d1 <= 1.0 and -1.0 <= d2 <= 1.0 and -1.0 <= d3 <= 1.0):
            return self._command(values, _NO_FLAGS, _NO_FLAGS)
        clean = []
        clamped = []
        bad = []
        for raw in values:
            # A string or bool is not a reading; numpy scalars are numbers.Real.  A plain float
            # (every sample of the loop) skips the ABC check, the slow part of this method.
            if type(raw) is float:
                d = raw
            else:
                d = math.nan if isinstance(raw, bool) or not isinstance(raw, Real) else float(raw)
            if not math.isfinite(d):
                self.nan_count += 1
                clean.append(0.0)
                bad.append(True)
                clamped.append(False)
                continue
            bad.append(False)
            if d > 1.0 or d < -1.0:
                self.clamped_count += 1
                d = 1.0 if d > 0 else -1.0
                clamped.append(True)
            else:
                clamped.append(False)
            clean.append(d)
        return self._command(clean, tuple(clamped), tuple(bad))

    def _command(self, clean: Sequence[float], clamped: tuple, bad: tuple) -> MappedCommand:
        ch = self._channels
        twist = self._twist.map(clean[3]) if self.config.twist_enabled else _REST
        axes = (ch[0].map(clean[0]), ch[1].map(clean[1]), ch[2].map(clean[2]), twist)
        return MappedCommand(axes, clamped, bad)

    @property
    def levels(self) -> tuple[int, int, int, int]:
        """Current level index per axis (x, y, z, twist)."""
        return tuple(c.level for c in self._channels) + (self._twist.level,)
