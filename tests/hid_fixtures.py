"""In-memory HID transport for a 3Dconnexion space mouse (tests only).

THIS IS THE ONE PERMITTED MOCK: a real USB space mouse cannot exist on the CI
machine, so :class:`FakeHIDDevice` stands in for the ``easyhid.HIDDevice`` that
pyspacemouse's ``SpaceMouseDevice`` reads from.  Everything above the USB
transport is real: the reports are the bytes a real device sends, and
pyspacemouse's own ``SpaceMouseDevice.read()`` / ``_process()`` parse them with
the device spec from its ``devices.toml`` and the axis convention we open with.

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

import struct
from collections import deque

from easyhid import HIDException
from pyspacemouse import (
    AxisConvention, SpaceMouseDevice, apply_axis_convention, get_device_specs,
)

REPORT_TRANSLATION = 1
REPORT_ROTATION = 2
REPORT_BUTTONS = 3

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
