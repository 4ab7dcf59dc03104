"""The bus options every command that opens the CAN bus takes: ``-i/--interface``,
``-c/--channel``, ``-b/--bitrate``.

Each one, when given, replaces the same key of the config's ``bus:`` section; the
other keys of that section (the python-can pass-through options) stay as they are.
"""

from __future__ import annotations

import argparse
import dataclasses

from athena_hil.config import ConfigError, RobotConfig, check_bus_load, config_warnings


def _bitrate(text: str) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"found {text!r}, expected a whole number of bit/s "
                                         "(e.g. 1000000)") from None
    return value        # > 0 is checked by apply_bus_arguments (one line, exit 2)


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``-i/--interface``, ``-c/--channel``, ``-b/--bitrate`` (each defaults to None:
    the config's ``bus:`` value)."""
    group = parser.add_argument_group("CAN bus (each overrides the config's bus: section)")
    group.add_argument("-i", "--interface", default=None,
                       help="python-can interface, e.g. socketcan, pcan, kvaser, slcan, virtual")
    group.add_argument("-c", "--channel", default=None, help="CAN channel, e.g. can0, vcan0, PCAN_USBBUS1")
    group.add_argument("-b", "--bitrate", type=_bitrate, default=None, help="bitrate in bit/s")


def apply_bus_arguments(cfg: RobotConfig, args: argparse.Namespace) -> RobotConfig:
    """``cfg`` with the bus options given on the command line applied; ``cfg`` itself when
    none was given.  A new bitrate is checked against the cyclic bus load again
    (:class:`ConfigError` when the traffic would not fit), and the warnings are those of
    the new bus."""
    changes = {name: getattr(args, name, None) for name in ("interface", "channel", "bitrate")}
    changes = {name: value for name, value in changes.items() if value is not None}
    if not changes:
        return cfg
    for name in ("interface", "channel"):
        if name in changes and not str(changes[name]).strip():
            raise ConfigError(f"--{name}: found an empty string, expected a python-can {name} name")
    if "bitrate" in changes and changes["bitrate"] <= 0:
        raise ConfigError(f"--bitrate: found {changes['bitrate']}, expected a bitrate > 0 bit/s")
    replaced = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, **changes))
    if "bitrate" in changes:
        check_bus_load(replaced, key="bus.bitrate (from --bitrate)")
    return dataclasses.replace(replaced, warnings=tuple(config_warnings(replaced)))
