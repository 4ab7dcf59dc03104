"""A simulated 3Dconnexion space mouse: an in-memory HID transport under pyspacemouse's real parser.

The stand-in of the input side: a real USB space mouse cannot exist
on the CI machine, so :class:`FakeHIDDevice` stands in for the
``easyhid.HIDDevice`` that pyspacemouse's ``SpaceMouseDevice`` reads from.
Everything above the USB transport is real: the reports are the bytes a real
device sends, and pyspacemouse's own ``SpaceMouseDevice.read()`` /
``_process()`` parse them with the device spec from its ``devices.toml`` and
the axis convention we open with.  The tests use it directly
(``tests/hid_fixtures.py`` re-exports it); ``athena-hil run --sim --input
sim-spacemouse`` uses :class:`SimulatedSpaceMouseInput`, which plays a
scenario as the device's reports, with HID faults (:data:`HID_FAULT_KINDS`).

Report layout (USB HID, little-endian int16 per axis, raw HID convention:
+x right, +y toward the user, +z down, rotations right-handed about those):

* "split" devices (SpaceNavigator, SpaceMouse Compact/Pro/USB, SpacePilot, ...):
  report id 1 = ``[1, x_lo, x_hi, y_lo, y_hi, z_lo, z_hi]`` (translation),
  report id 2 = ``[2, rx_lo, rx_hi, ry_lo, ry_hi, rz_lo, rz_hi]`` (rotation);
* "combined" devices (SpaceMouse Wireless, Pro Wireless, Enterprise, Universal
  Receiver): report id 1 carries all six axes in bytes 1..12;
* report id 3 = buttons, a little-endian bit mask from byte 1 on.

``tests/test_inputs.py`` checks this layout against pyspacemouse's
``devices.toml`` for every device it lists, so the fixture cannot drift from
the spec it claims to follow.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass
from typing import Iterable, Sequence

from easyhid import HIDException
from pyspacemouse import (
    AxisConvention,
    SpaceMouseDevice,
    apply_axis_convention,
    get_device_specs,
)

from athena_hil.inputs.scenario import Scenario, deflection_at_tick, event_ticks
from athena_hil.inputs.sources import InputError, SpaceMouseInput

REPORT_TRANSLATION = 1
REPORT_ROTATION = 2
REPORT_BUTTONS = 3
INT16_MAX = 2 ** 15 - 1

# Devices whose report id 1 carries all six axes (13 bytes), per devices.toml.
COMBINED_LAYOUT_DEVICES = frozenset({
    "SpaceMouseEnterprise", "SpaceMouseProWireless", "SpaceMouseProWirelessBluetooth",
    "SpaceMouseWireless", "SpaceMouseWirelessNew", "UniversalReceiver",
})


def _int16s(*values: int) -> bytes:
    return struct.pack(f"<{len(values)}h", *values)


def translation_report(x: int, y: int, z: int) -> bytes:
    """Report id 1 of a split-layout device: raw HID translation counts."""
    return bytes([REPORT_TRANSLATION]) + _int16s(x, y, z)


def rotation_report(rx: int, ry: int, rz: int) -> bytes:
    """Report id 2 of a split-layout device: raw HID rotation counts."""
    return bytes([REPORT_ROTATION]) + _int16s(rx, ry, rz)


def combined_report(x: int, y: int, z: int, rx: int, ry: int, rz: int) -> bytes:
    """Report id 1 of a combined-layout device: all six raw HID axes."""
    return bytes([REPORT_TRANSLATION]) + _int16s(x, y, z, rx, ry, rz)


def buttons_report(mask: int, n_bytes: int = 4) -> bytes:
    """Report id 3: button ``i`` pressed when bit ``i`` of ``mask`` is set."""
    return bytes([REPORT_BUTTONS]) + mask.to_bytes(n_bytes, "little")


class FakeHIDDevice:
    """Stands in for ``easyhid.HIDDevice`` (the USB transport only; see module docstring).

    Reports pushed with :meth:`push` queue up like the kernel's hidraw buffer.
    ``read(size)`` returns one report per call as easyhid does: a ``bytearray``
    of exactly ``size`` bytes (zero padded, or truncated like hidapi), or an
    empty ``bytearray`` when non-blocking and nothing is queued.  A blocking read
    on an empty queue would hang a real program, so here it raises instead.
    After :meth:`unplug`, reads fail with the ``HIDException`` easyhid raises when
    hidapi returns -1.
    """

    def __init__(self, device_name: str = "SpaceNavigator"):
        spec = get_device_specs()[device_name]
        self.device_name = device_name
        self.path = "/dev/hidraw-fake"
        self.vendor_id = spec.vendor_id
        self.product_id = spec.product_id
        self.release_number = 0x0431
        self.manufacturer_string = "3Dconnexion"
        self.product_string = device_name
        self.serial_number = ""
        self.usage_page = 1
        self.usage = 8          # HID Generic Desktop: multi-axis controller
        self.interface_number = 0
        self.queue: deque[bytes] = deque()
        self.nonblocking = False
        self.reads = 0          # read() calls that returned a report
        self.written: list[bytes] = []
        self._is_open = False
        self._unplugged = False

    # -- the easyhid.HIDDevice surface pyspacemouse uses
    def open(self) -> None:
        if self._is_open:
            raise HIDException("Failed to open device: HIDDevice already open")
        if self._unplugged:
            raise HIDException("Failed to open device")
        self._is_open = True

    def close(self) -> None:
        self._is_open = False

    def is_open(self) -> bool:
        return self._is_open

    def is_connected(self) -> bool:
        return not self._unplugged

    def set_nonblocking(self, enable_nonblocking: bool) -> None:
        if not self._is_open:
            raise HIDException("HIDDevice not open")
        if type(enable_nonblocking) is not bool:
            raise TypeError
        self.nonblocking = enable_nonblocking

    def read(self, size: int = 64, timeout: int | None = None) -> bytearray:
        if not self._is_open:
            raise HIDException("HIDDevice not open")
        if self._unplugged:
            raise HIDException("Failed to read from HID device: -1")
        if not self.queue:
            if self.nonblocking or timeout is not None:
                return bytearray()
            raise RuntimeError("blocking read on an empty HID queue: a real device would hang here")
        report = self.queue.popleft()
        self.reads += 1
        return bytearray(report[:size].ljust(size, b"\x00"))

    def write(self, data, report_id: int = 0x00) -> int:
        if not self._is_open:
            raise HIDException("HIDDevice not open")
        self.written.append(bytes([report_id]) + bytes(data))
        return len(data) + 1

    # -- test controls
    def push(self, *reports: bytes) -> None:
        """Queue reports as if the device had sent them."""
        self.queue.extend(reports)

    def unplug(self) -> None:
        """Pull the USB cable: every later read fails."""
        self._unplugged = True


def open_fake_spacemouse(hid: FakeHIDDevice,
                         convention: AxisConvention = AxisConvention.HID_Z_UP) -> SpaceMouseDevice:
    """A real ``SpaceMouseDevice`` on the fake transport, opened the way ``pyspacemouse.open`` does.

    Same steps as pyspacemouse's own opening helper (spec from devices.toml,
    axis convention applied, device opened, reads made non-blocking), using
    only its public API.
    """
    spec = apply_axis_convention(get_device_specs()[hid.device_name], convention)
    mouse = SpaceMouseDevice(info=spec, device=hid)
    mouse.open()
    hid.set_nonblocking(True)
    return mouse


# --------------------------------------------------------------------------- the simulated device
#: Faults of the simulated space mouse (``--fault KIND@TIME[=PARAM]`` with ``--input sim-spacemouse``).
HID_FAULT_KINDS = {
    "hid_unplug": "the USB cable is pulled: every later read fails (space mouse lost)",
    "hid_backlog": "param reports (default 1000) of the last state queue up at once, "
                   "then the newest reports follow (a reader that does not drain lags)",
    "hid_overrange": "the reports carry param x the scripted counts (default 4), clipped to int16",
    "hid_silent": "the device stops sending reports, whatever the hand does",
}
_HID_DEFAULTS = {"hid_backlog": 1000, "hid_overrange": 4.0}
# A 3Dconnexion device reports at roughly 60-125 Hz while deflected; one report per
# this period, and one more when it is released (then it goes quiet).
REPORT_PERIOD_S = 0.01


@dataclass(frozen=True)
class HidFault:
    """One fault of the simulated space mouse from tick ``at_tick`` on (see HID_FAULT_KINDS)."""
    kind: str
    at_tick: int
    param: float | None = None

    @property
    def value(self) -> float | None:
        return self.param if self.param is not None else _HID_DEFAULTS.get(self.kind)


def parse_hid_fault(text: str, t_s: float) -> HidFault:
    """``KIND@TIME[=PARAM]``, TIME in s (a multiple of t_s); raises ValueError naming the problem."""
    head, _, param_text = text.partition("=")
    kind, at, time_text = head.partition("@")
    where = f"fault {text!r}"
    if kind not in HID_FAULT_KINDS:
        raise ValueError(f"{where}: unknown space-mouse fault {kind!r}; known: {', '.join(HID_FAULT_KINDS)}")
    if not at or ":" in time_text:
        raise ValueError(f"{where}: expected KIND@TIME[=PARAM] (a space mouse has no node)")
    try:
        time_s = float(time_text)
        param = float(param_text) if param_text else None
    except ValueError:
        raise ValueError(f"{where}: TIME and PARAM must be numbers") from None
    tick = round(time_s / t_s) if math.isfinite(time_s) else -1
    if tick < 0 or abs(time_s / t_s - tick) > 1e-6 * max(1.0, tick):
        raise ValueError(f"{where}: time {time_text!r}, expected a multiple of t_s = {t_s:g} s, >= 0")
    if param is not None and not (math.isfinite(param) and param > 0):
        raise ValueError(f"{where}: parameter {param_text!r}, expected a number > 0")
    return HidFault(kind, tick, param)


class SimulatedSpaceMouseInput(SpaceMouseInput):
    """A scenario played as the HID reports of a simulated space mouse, read by the real
    :class:`~athena_hil.inputs.sources.SpaceMouseInput` (drain, faults) and pyspacemouse's parser.

    Before each sample the device "sends" the reports of the ticks since the last one:
    one every :data:`REPORT_PERIOD_S` while the scripted deflection is not zero, and one
    when it returns to zero (a released device then goes quiet, as 3Dconnexion devices
    do).  Deflection d becomes raw counts round(d * axis_scale) in the HID_Z_UP
    convention's inverse (x, -y, -z, -yaw).  ``faults`` act on the transport
    (:data:`HID_FAULT_KINDS`).
    """

    def __init__(self, scenario: Scenario, *, period_s: float, timeout_s: float,
                 faults: Iterable[HidFault] = (), device_name: str = "SpaceNavigator"):
        if device_name in COMBINED_LAYOUT_DEVICES:
            raise InputError(f"simulated space mouse {device_name!r}: only split-layout devices")
        self.hid = FakeHIDDevice(device_name)
        super().__init__(timeout_s, device_factory=lambda: open_fake_spacemouse(self.hid))
        self.scenario = scenario
        self.name = f"sim-spacemouse:{scenario.name}"
        self.duration_s = scenario.duration_s
        self.period_s = period_s
        self._event_ticks = event_ticks(scenario, period_s)     # read every report tick
        self._axis_scale = get_device_specs()[device_name].axis_scale
        self._every = max(1, round(REPORT_PERIOD_S / period_s))
        self._faults = sorted(faults, key=lambda f: f.at_tick)
        self._next_tick = 0
        self._sent: tuple[int, int, int, int] = (0, 0, 0, 0)
        self._gain = 1.0
        self._silent = False

    def _counts(self, deflection: Sequence[float]) -> tuple[int, int, int, int]:
        s = self._axis_scale * self._gain
        raw = (deflection[0] * s, -deflection[1] * s, -deflection[2] * s, -deflection[3] * s)
        return tuple(max(-INT16_MAX, min(INT16_MAX, round(c))) for c in raw)

    def _send(self, counts: tuple[int, int, int, int]) -> None:
        x, y, z, rz = counts
        self.hid.push(translation_report(x, y, z), rotation_report(0, 0, rz))
        self._sent = counts

    def _apply(self, fault: HidFault) -> None:
        if fault.kind == "hid_unplug":
            self.hid.unplug()
        elif fault.kind == "hid_backlog":
            for _ in range(int(fault.value)):
                self.hid.push(translation_report(*self._sent[:3]))
        elif fault.kind == "hid_overrange":
            self._gain = float(fault.value)
        elif fault.kind == "hid_silent":
            self._silent = True

    def sample(self, tick: int, now_s: float):
        """Queue the device's reports up to ``tick``, then sample like the real space mouse."""
        for k in range(self._next_tick, tick + 1):
            while self._faults and self._faults[0].at_tick <= k:
                self._apply(self._faults.pop(0))
            if self._silent or k % self._every:
                continue
            counts = self._counts(deflection_at_tick(self.scenario, k, self.period_s, self._event_ticks))
            if any(counts) or counts != self._sent:
                self._send(counts)
        self._next_tick = max(self._next_tick, tick + 1)
        return super().sample(tick, now_s)
