"""CiA 402 homing mode (0x6060 = 6) of one simulated drive: the home switch and the motion.

This module owns :class:`SimHoming`, the homing procedure a simulated drive runs when
controlword bit 4 rises in OPERATION ENABLED with homing mode selected, and the statusword
bits it reports in homing mode (:meth:`SimHoming.statusword_bits`).  The drive
(:class:`.simulator.SimulatedAxisDrive`) owns the position and the power state; this
module moves the position while homing and says when the position is to be set.  It
imports only :mod:`.states`.

Methods (0x6098) implemented, all positions in the drive's counts:

- 35 and 37, the current position: the position actual becomes the home offset 0x607C at
  once, without motion.
- 19, 20, 21 and 22, the home switch without the index pulse.  The switch's edge is at
  ``switch_counts`` (``simulator.home_switch`` in the config, the axis's own unit).  The
  simulated switch is wired the way the method expects it: for 19 and 20 (a positive home
  switch) it is active at and above the edge, for 21 and 22 (a negative home switch) at and
  below it.  The drive moves at 0x6099:01 (speed during the search for the switch) toward
  the side from which the last approach starts, reverses, and crosses the edge at 0x6099:02
  (speed during the search for zero): 19 and 22 cross it moving negative, 20 and 21 moving
  positive.  Every change of speed is ramped at 0x609A.  At the edge the position becomes
  the home offset 0x607C and the drive brakes to rest; it is not moved back onto the edge.

Statusword in homing mode (CiA 402): bit 10 target reached, bit 12 homing attained, bit 13
homing error, as the standard's table has them: 0/0/0 in progress, 1/0/0 interrupted or not
started, 0/1/0 attained and still braking, 1/1/0 done, 0/0/1 error while moving, 1/0/1 error
at rest.  Halt (controlword bit 8) interrupts a homing: the drive brakes at 0x609A.  A
homing is never attained after a power-on until one completes ("homed since power-on"):
bit 12 stays 1 in homing mode until the next power-on, reset node or homing start.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from .states import SW_HOMING_ATTAINED, SW_HOMING_ERROR, SW_TARGET_REACHED

#: The homing methods the simulated drive implements (others are refused, abort 0x06090030).
SWITCH_METHODS = {19: (+1, -1), 20: (+1, +1), 21: (-1, +1), 22: (-1, -1)}
"""method: (side of the edge where the switch is active, direction of the last approach)."""
CURRENT_POSITION_METHODS = (35, 37)
SIM_HOMING_METHODS = frozenset(SWITCH_METHODS) | frozenset(CURRENT_POSITION_METHODS)



class Phase(enum.Enum):
    IDLE = "not started"
    SEARCH_SWITCH = "searching the switch"
    SEARCH_ZERO = "searching the edge"
    BRAKING = "attained, braking"
    DONE = "done"
    INTERRUPTED = "interrupted"
    ERROR = "error"


@dataclass(frozen=True, slots=True)
class HomingParameters:
    """What the drive's objects hold at the start, in counts: 0x6098, 0x607C, 0x6099:01/02, 0x609A."""
    method: int
    offset_counts: int
    speed_switch_counts_s: float
    speed_zero_counts_s: float
    acceleration_counts_s2: float


class SimHoming:
    """The homing procedure of one drive (see the module docstring).

    The drive calls :meth:`start` on the rising edge of controlword bit 4, :meth:`step`
    once per cycle while it is enabled in homing mode, :meth:`interrupt` when it leaves
    OPERATION ENABLED or homing mode, or on halt, and :meth:`abort` on a fault (a hardware
    limit reached while searching the switch is one: homing error)."""

    def __init__(self, switch_counts: float, homed: bool):
        self.switch_counts = switch_counts      # moves with the position frame
        self.homed = homed
        self.phase = Phase.IDLE
        self.params: HomingParameters | None = None
        self.v_cmd = 0.0
        self.error = ""

    # ------------------------------------------------------------------ the statusword
    @property
    def in_progress(self) -> bool:
        return self.phase in (Phase.SEARCH_SWITCH, Phase.SEARCH_ZERO, Phase.BRAKING)

    def statusword_bits(self, velocity: float) -> int:
        """Bits 10, 12 and 13 in homing mode (the CiA 402 table)."""
        if self.phase is Phase.ERROR:
            return SW_HOMING_ERROR | (SW_TARGET_REACHED if velocity == 0.0 else 0)
        if self.phase in (Phase.SEARCH_SWITCH, Phase.SEARCH_ZERO):
            return 0
        if self.phase is Phase.BRAKING:
            return SW_HOMING_ATTAINED
        if self.phase is Phase.INTERRUPTED and velocity != 0.0:
            return 0
        return SW_TARGET_REACHED | (SW_HOMING_ATTAINED if self.homed else 0)

    # ------------------------------------------------------------------ commands
    def active(self, position: float) -> bool:
        """The home switch's state at ``position`` (counts)."""
        side = SWITCH_METHODS[self.params.method][0] if self.params else -1
        return position >= self.switch_counts if side > 0 else position <= self.switch_counts

    def start(self, params: HomingParameters, position: float) -> float | None:
        """Start a homing at ``position``; returns the new position actual for methods 35 and
        37 (set at once), else None (the motion runs in :meth:`step`)."""
        self.params, self.homed, self.error = params, False, ""
        if params.method in CURRENT_POSITION_METHODS:
            self.phase, self.homed = Phase.DONE, True
            self.switch_counts += params.offset_counts - position
            return float(params.offset_counts)
        if params.method not in SWITCH_METHODS:
            self._fail(f"homing method {params.method} is not implemented")
            return None
        if params.speed_switch_counts_s <= 0 or params.speed_zero_counts_s <= 0 \
                or params.acceleration_counts_s2 <= 0:
            self._fail("homing speeds and acceleration must be > 0")
            return None
        final_dir = SWITCH_METHODS[params.method][1]
        if self.active(position) == self._state_before_edge():
            self.phase, self.v_cmd = Phase.SEARCH_ZERO, final_dir * params.speed_zero_counts_s
        else:
            self.phase, self.v_cmd = Phase.SEARCH_SWITCH, -final_dir * params.speed_switch_counts_s
        return None

    def _state_before_edge(self) -> bool:
        """The switch's state on the side the last approach starts from."""
        side, final_dir = SWITCH_METHODS[self.params.method]
        return side != final_dir        # moving toward the active side, it is inactive before

    def interrupt(self) -> None:
        """Halt, a disable, a fault or another mode: a homing in progress ends unattained."""
        if self.phase in (Phase.SEARCH_SWITCH, Phase.SEARCH_ZERO):
            self.phase, self.v_cmd = Phase.INTERRUPTED, 0.0
        elif self.phase is Phase.BRAKING:
            self.phase, self.v_cmd = Phase.DONE, 0.0

    def abort(self, why: str) -> None:
        """A fault (e.g. a limit) during a homing: homing error."""
        if self.in_progress:
            self._fail(why)

    def power_on(self, homed: bool) -> None:
        self.homed, self.phase, self.params, self.v_cmd, self.error = homed, Phase.IDLE, None, 0.0, ""

    def _fail(self, why: str) -> None:
        self.phase, self.v_cmd, self.error, self.homed = Phase.ERROR, 0.0, why, False

    # ------------------------------------------------------------------ motion
    def step(self, position: float, velocity: float, dt: float) -> tuple[float, float, float]:
        """One cycle of ``dt`` s in OPERATION ENABLED: (position, velocity, shift), where
        ``shift`` (counts) was added to the position frame when the edge was crossed (the
        caller moves its own counts-valued state by it too; 0 otherwise)."""
        accel = self.params.acceleration_counts_s2 if self.params else 0.0
        if accel <= 0:
            return position, 0.0, 0.0
        dv = max(-accel * dt, min(accel * dt, self.v_cmd - velocity))
        velocity += dv
        new = position + velocity * dt
        shift = 0.0
        if self.phase is Phase.SEARCH_SWITCH and self.active(new) == self._state_before_edge():
            final_dir = SWITCH_METHODS[self.params.method][1]
            self.phase, self.v_cmd = Phase.SEARCH_ZERO, final_dir * self.params.speed_zero_counts_s
        elif self.phase is Phase.SEARCH_ZERO and self.active(new) != self._state_before_edge():
            shift = self.params.offset_counts - self.switch_counts
            new += shift
            self.switch_counts += shift
            self.phase, self.v_cmd, self.homed = Phase.BRAKING, 0.0, True
        if self.phase is Phase.BRAKING and velocity == 0.0:
            self.phase = Phase.DONE
        return new, velocity, shift
