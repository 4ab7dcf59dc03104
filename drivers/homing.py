"""The master's side of CiA 402 homing mode (0x6060 = 6), over SDO.

This module owns the homing procedure of one drive (:func:`home_axis`), the check whether
a drive has been homed since its power-on (:func:`is_homed`, used at the start of a run),
and their records (:class:`HomingCounts`, :class:`HomingResult`).  It talks to a drive
through an :class:`.configuration.SdoPort` (read/write of one object); it sends no PDO and
no SYNC: a homing runs on the drive's own clock.

The procedure (:func:`home_axis`): 0x6060 = 6 (read back in 0x6061); the method 0x6098,
home offset 0x607C, speeds 0x6099:01/02 and acceleration 0x609A in the drive's counts;
shutdown, switch on, enable operation (each confirmed by statusword within
``drives.state_timeout_s``); controlword bit 4 starts it; the statusword is polled for
bit 13 (homing error), bit 12 (homing attained) with bit 10 (target reached); it ends
after the axis's ``timeout_s``.  On every way out (done, error, timeout, Ctrl-C) the drive
is halted (bit 8) while it still moves, then disabled (disable voltage, confirmed by
statusword), and 0x6060 goes back to 8 (CSP).

"Homed since power-on" is what CiA 402 gives a master: in homing mode a drive reports
statusword bit 12 (homing attained) with bit 10 once a homing has completed, and 0 after a
power-on.  :func:`is_homed` selects homing mode, reads the statusword and selects CSP again.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from typing import Callable, Sequence

from .configuration import SdoNoAnswer, SdoPort, SdoRefused
from .constants import (
    MODE_CSP,
    OD_CONTROLWORD,
    OD_ERROR_CODE,
    OD_MODES_OF_OPERATION,
    OD_MODES_OF_OPERATION_DISPLAY,
    OD_POSITION_ACTUAL,
    OD_STATUSWORD,
)
from .states import (
    CW_BIT_HALT,
    CW_BIT_HOMING_START,
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    MODE_HOMING,
    OD_HOME_OFFSET,
    OD_HOMING_ACCELERATION,
    OD_HOMING_METHOD,
    OD_HOMING_SPEEDS,
    SW_HOMING_ATTAINED,
    SW_HOMING_ERROR,
    SW_TARGET_REACHED,
    PowerState,
    describe_statusword,
    power_state,
)
from .units import INT32_MAX, INT32_MIN, AxisScale

POLL_PERIOD_S = 0.02            # statusword reads while a homing runs
HALT_TIMEOUT_S = 5.0            # a halted drive reports rest (bit 10) within this
#: A homing ends in one of these (a fault ends it in the drive's own fault reaction).
_LEFT = (PowerState.SWITCH_ON_DISABLED, PowerState.NOT_READY_TO_SWITCH_ON, PowerState.FAULT,
         PowerState.FAULT_REACTION_ACTIVE)


class HomingFailed(Exception):
    """A homing did not complete; ``str()`` is one line naming the axis and why."""


@dataclass(frozen=True, slots=True)
class HomingCounts:
    """One axis's homing parameters as the drive takes them (0x6098, 0x607C, 0x6099, 0x609A)."""
    method: int
    offset_counts: int
    speed_switch_counts_s: int
    speed_zero_counts_s: int
    acceleration_counts_s2: int

    @classmethod
    def of(cls, homing, scale: AxisScale) -> "HomingCounts":
        """From a :class:`athena_hil.config.HomingConfig` (axis units) and the axis's scale."""
        offset = round(scale.sign * homing.offset * scale.counts_per_unit) + scale.offset_counts
        if not INT32_MIN <= offset <= INT32_MAX:
            raise HomingFailed(f"{scale.axis}: home offset {homing.offset:g} is {offset} counts, "
                               "outside int32")
        speed = scale.length_to_counts
        return cls(homing.method, offset, speed(homing.speed_switch), speed(homing.speed_zero),
                   speed(homing.acceleration))


@dataclass(frozen=True, slots=True)
class HomingResult:
    """How one axis's homing ended."""
    axis: str
    node_id: int
    method: int
    homed: bool
    duration_s: float
    position: float | None      # axis units after the homing (None: not read)
    detail: str                 # what happened, one line

    def as_json(self) -> dict:
        return {"axis": self.axis, "node_id": self.node_id, "method": self.method,
                "homed": self.homed, "duration_s": round(self.duration_s, 3),
                "position": self.position, "detail": self.detail}


def axes_needing_homing(cfg) -> list[int]:
    """Indices of the configured axes whose ``homing:`` is not ``none``."""
    return [i for i, ax in enumerate(cfg.drives.axes) if ax.homing is not None]


# --------------------------------------------------------------------------- the check
def is_homed(port: SdoPort) -> bool:
    """Whether the drive reports a completed homing since its power-on (homing mode,
    statusword bits 12 and 10, not 13); the drive is left in CSP (0x6060 = 8)."""
    _select_mode(port, MODE_HOMING)
    try:
        sw = port.read(OD_STATUSWORD, 0)
    finally:
        _select_mode(port, MODE_CSP)
    return bool(sw & SW_HOMING_ATTAINED and sw & SW_TARGET_REACHED and not sw & SW_HOMING_ERROR)


def unhomed_axes(cfg, ports: Sequence[SdoPort]) -> list[str]:
    """The axes (``"q1 (node 1)"``) that need homing and report none since power-on."""
    out = []
    for i in axes_needing_homing(cfg):
        if not is_homed(ports[i]):
            ax = cfg.drives.axes[i]
            out.append(f"{ax.name} (node {ax.node_id})")
    return out


# --------------------------------------------------------------------------- the procedure
def home_axis(port: SdoPort, scale: AxisScale, homing, *, state_timeout_s: float,
              stop_requested: Callable[[], bool] = lambda: False, fault_reset: bool = False,
              clock: Callable[[], float] = time.monotonic) -> HomingResult:
    """Home one drive (see the module docstring); ``fault_reset``: a drive found in FAULT is
    reset first (controlword bit 7 rising), else it is refused.  Never raises for the
    drive's own failures: the result says what happened, and the drive ends disabled in CSP."""
    counts = HomingCounts.of(homing, scale)
    started = clock()
    label = f"{scale.axis} (node {scale.node_id})"
    failures = (HomingFailed, SdoRefused, SdoNoAnswer)
    try:
        if fault_reset:
            _reset_fault(port, state_timeout_s, clock, label)
        detail, homed = _run(port, counts, homing, state_timeout_s, stop_requested, clock, label), True
    except failures as exc:
        detail, homed = _describe(exc, label), False
    except BaseException:
        with contextlib.suppress(*failures):
            _leave(port, label, clock)
        raise
    try:
        _leave(port, label, clock)
    except failures as exc:
        left = _describe(exc, label)
        detail, homed = (f"{detail}; {left}" if not homed else left), False
    try:
        position = scale.from_counts(port.read(OD_POSITION_ACTUAL, 0))
    except (SdoRefused, SdoNoAnswer):
        position = None
    return HomingResult(scale.axis, scale.node_id, counts.method, homed, clock() - started,
                        position, detail)


def _describe(exc: Exception, label: str) -> str:
    if isinstance(exc, SdoRefused):
        return f"{label}: the drive refused 0x{exc.index:04X}:{exc.subindex:02X}: {exc}"
    if isinstance(exc, SdoNoAnswer):
        return f"{label}: {exc}"
    return str(exc)


def _run(port: SdoPort, counts: HomingCounts, homing, state_timeout_s: float,
         stop_requested: Callable[[], bool], clock: Callable[[], float], label: str) -> str:
    state = power_state(port.read(OD_STATUSWORD, 0))
    if state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
        code = port.read(OD_ERROR_CODE, 0)
        raise HomingFailed(f"{label}: in {describe_statusword(port.read(OD_STATUSWORD, 0))} (error code "
                           f"0x603F = 0x{code:04X}), expected SWITCH ON DISABLED; `athena-hil home "
                           "--fault-reset` resets it")
    _select_mode(port, MODE_HOMING, label)
    port.write(OD_HOMING_METHOD, 0, counts.method)
    port.write(OD_HOME_OFFSET, 0, counts.offset_counts)
    if not homing.at_current_position:
        port.write(OD_HOMING_SPEEDS, 1, counts.speed_switch_counts_s)
        port.write(OD_HOMING_SPEEDS, 2, counts.speed_zero_counts_s)
        port.write(OD_HOMING_ACCELERATION, 0, counts.acceleration_counts_s2)
    for word, expected in ((CW_SHUTDOWN, PowerState.READY_TO_SWITCH_ON),
                           (CW_SWITCH_ON, PowerState.SWITCHED_ON),
                           (CW_ENABLE_OPERATION, PowerState.OPERATION_ENABLED)):
        port.write(OD_CONTROLWORD, 0, word)
        _await_state(port, expected, state_timeout_s, clock, label, word)
    port.write(OD_CONTROLWORD, 0, CW_ENABLE_OPERATION | CW_BIT_HOMING_START)
    deadline = clock() + homing.timeout_s
    while True:
        sw = port.read(OD_STATUSWORD, 0)
        if sw & SW_HOMING_ERROR:
            raise HomingFailed(f"{label}: the drive reports a homing error (statusword 0x{sw:04X}, "
                               "bit 13)")
        if power_state(sw) is not PowerState.OPERATION_ENABLED:
            raise HomingFailed(f"{label}: left OPERATION ENABLED during the homing: "
                               f"{describe_statusword(sw)}")
        if sw & SW_HOMING_ATTAINED and sw & SW_TARGET_REACHED:
            return f"homing attained (method {counts.method}, statusword 0x{sw:04X})"
        if stop_requested():
            raise HomingFailed(f"{label}: interrupted (Ctrl-C); halted and disabled, not homed")
        if clock() >= deadline:
            raise HomingFailed(f"{label}: not attained within timeout_s = {homing.timeout_s:g} s "
                               f"(statusword 0x{sw:04X}); halted and disabled")
        time.sleep(POLL_PERIOD_S)


def _reset_fault(port: SdoPort, timeout_s: float, clock: Callable[[], float], label: str) -> None:
    """A drive in FAULT: controlword 0x00 then 0x80 (the rising edge of bit 7), SWITCH ON
    DISABLED within ``timeout_s``; any other drive is left as it is."""
    if power_state(port.read(OD_STATUSWORD, 0)) in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
        _await_state(port, PowerState.FAULT, timeout_s, clock, label, CW_DISABLE_VOLTAGE)
        port.write(OD_CONTROLWORD, 0, CW_DISABLE_VOLTAGE)
        port.write(OD_CONTROLWORD, 0, CW_FAULT_RESET)
        _await_state(port, PowerState.SWITCH_ON_DISABLED, timeout_s, clock, label, CW_FAULT_RESET)


def _await_state(port: SdoPort, expected: PowerState, timeout_s: float,
                 clock: Callable[[], float], label: str, word: int) -> None:
    deadline = clock() + timeout_s
    while True:
        sw = port.read(OD_STATUSWORD, 0)
        if power_state(sw) is expected:
            return
        if clock() >= deadline:
            raise HomingFailed(f"{label}: still {describe_statusword(sw)} {timeout_s:g} s after "
                               f"controlword 0x{word:02X}, expected {expected.value}")
        time.sleep(POLL_PERIOD_S)


def _leave(port: SdoPort, label: str, clock: Callable[[], float]) -> None:
    """Halt while the drive still moves (bit 10 not yet set), disable voltage (confirmed),
    then CSP.  Raises :class:`HomingFailed` if the drive stays enabled."""
    sw = port.read(OD_STATUSWORD, 0)
    if power_state(sw) is PowerState.OPERATION_ENABLED and not sw & SW_TARGET_REACHED:
        port.write(OD_CONTROLWORD, 0, CW_ENABLE_OPERATION | CW_BIT_HALT)
        deadline = clock() + HALT_TIMEOUT_S
        while not port.read(OD_STATUSWORD, 0) & SW_TARGET_REACHED and clock() < deadline:
            time.sleep(POLL_PERIOD_S)
    port.write(OD_CONTROLWORD, 0, CW_DISABLE_VOLTAGE)
    sw = port.read(OD_STATUSWORD, 0)
    if power_state(sw) not in _LEFT:
        raise HomingFailed(f"{label}: still {describe_statusword(sw)} after disable voltage")
    _select_mode(port, MODE_CSP, label)


def _select_mode(port: SdoPort, mode: int, label: str = "the drive") -> None:
    """0x6060 = ``mode``, confirmed by 0x6061 (modes of operation display)."""
    port.write(OD_MODES_OF_OPERATION, 0, mode)
    shown = port.read(OD_MODES_OF_OPERATION_DISPLAY, 0)
    if shown != mode:
        raise HomingFailed(f"{label}: 0x6061 (modes of operation display) shows {shown} after "
                           f"0x6060 = {mode}, expected {mode}")

