"""Opening the CAN bus a config describes, with one line of explanation when it fails.

python-can reports a failure to open a bus in many ways: ``CanInterfaceNotImplementedError``
for an unknown name or a missing Python module, ``OSError`` for a missing device or
library (SocketCAN, PCAN-Basic), ``ValueError`` for a channel of the wrong form, even a
``NameError`` when a vendor library is absent (Kvaser's CANlib).  :func:`open_bus` turns
every one of them into a :class:`BusOpenError` whose text is one line: the interface and
channel, what went wrong, and what to install or check.
"""

from __future__ import annotations

import logging
from typing import Any

import can

#: What to install or check, per python-can interface, when it cannot be opened.
INTERFACE_HINTS = {
    "socketcan": "check that the network interface {channel} exists and is up "
                 "(`ip -details link show {channel}`; a real adapter: `sudo ip link set {channel} up "
                 "type can bitrate {bitrate}`; a virtual one: see docs/drives.md)",
    "pcan": "install PEAK's PCAN-Basic library (libpcanbasic, from peak-system.com) and "
            "`pip install 'athena-hil[pcan]'`; check the channel name (e.g. PCAN_USBBUS1)",
    "kvaser": "install Kvaser's CANlib driver (linuxcan, provides libcanlib.so) and check "
              "that the channel is the adapter's channel number (0, 1, ...)",
    "serial": "`pip install 'athena-hil[serial]'` (pyserial) and check the serial device path "
              "(e.g. /dev/ttyUSB0)",
    "slcan": "`pip install 'athena-hil[serial]'` (pyserial) and check the serial device path "
             "(e.g. /dev/ttyACM0)",
    "remote": "`pip install python-can-remote` and check that its server answers at the channel "
              "address (ws://host:port/)",
    "virtual": "check the channel name",
}
GENERIC_HINT = ("install the vendor's driver library that python-can's {interface!r} interface "
                "needs, and check the channel")


class BusOpenError(RuntimeError):
    """The CAN bus cannot be opened; ``str()`` is one line naming the interface, the
    channel and what to install or check."""


def known_interfaces() -> frozenset[str]:
    """The interface names python-can knows (its own and those of installed plugins)."""
    return frozenset(can.interfaces.VALID_INTERFACES)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


class _CollectLogs(logging.Handler):
    """Keeps what python-can logs while a bus opens (a missing vendor library is often
    only logged, then fails later with an unrelated exception)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def describe_failure(interface: str | None, channel: Any, bitrate: int | None,
                     exc: BaseException, notes: list[str] | None = None) -> str:
    """The one-line message for a bus that could not be opened."""
    name = interface or "(python-can's own configuration)"
    if isinstance(exc, can.CanInterfaceNotImplementedError) and "Unknown interface" in str(exc):
        return (f"cannot open CAN bus: python-can knows no interface {interface!r}; expected one "
                f"of {', '.join(sorted(known_interfaces()))}")
    cause = _one_line(f"{type(exc).__name__}: {exc}" if not str(exc) else exc)
    if isinstance(exc, NameError):      # CANlib absent: python-can fails on an unbound name
        cause = f"its vendor library did not load ({cause})"
    if notes:
        cause += f" ({'; '.join(_one_line(n) for n in notes[:2])})"
    hint = INTERFACE_HINTS.get(interface or "", GENERIC_HINT)
    hint = hint.format(interface=interface, channel=channel, bitrate=bitrate)
    return f"cannot open CAN bus interface {name} channel {channel!r}: {cause}; {hint}"


def open_bus(bus) -> can.BusABC:
    """``can.Bus`` for a :class:`~athena_hil.config.BusConfig`: interface, channel, bitrate
    and every further key of the ``bus:`` section; with ``use_python_can_config`` the keys
    left out come from python-can's own configuration (~/.canrc, CAN_INTERFACE, CAN_CHANNEL).
    Any failure raises :class:`BusOpenError`."""
    kwargs = bus.can_kwargs()
    collect = _CollectLogs()
    can_log = logging.getLogger("can")
    can_log.addHandler(collect)
    try:
        return can.Bus(**kwargs)
    except Exception as exc:    # noqa: BLE001 - python-can and vendor libraries raise anything
        notes = [r.getMessage() for r in collect.records]
        raise BusOpenError(describe_failure(kwargs.get("interface"), kwargs.get("channel"),
                                            kwargs.get("bitrate"), exc, notes)) from None
    finally:
        can_log.removeHandler(collect)
