"""Homing at the start of a run or a jog: the refusal of an axis not homed since power-on.

This module owns the run's options ``--home`` and ``--allow-unhomed``
(:func:`add_homing_arguments`) and the step the master runs once every node is up and
before it configures them (:func:`homing_gate`, set as the master's ``before_configure``).
An axis whose ``homing:`` is ``none`` is never checked; a config without homing costs no
SDO transfer here.
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence

from athena_hil.drivers.base import DriveError
from athena_hil.drivers.homing import axes_needing_homing, home_axis, unhomed_axes
from athena_hil.drivers.units import axis_scales


def add_homing_arguments(p: argparse.ArgumentParser) -> None:
    group = p.add_mutually_exclusive_group()
    group.add_argument("--home", action="store_true",
                       help="home every axis whose config needs homing before the start "
                            "(as athena-hil home)")
    group.add_argument("--allow-unhomed", action="store_true",
                       help="start even if an axis that needs homing reports none since its "
                            "power-on (its positions may be anywhere)")


def homing_gate(cfg, args: argparse.Namespace) -> Callable[[Sequence], None] | None:
    """The master's ``before_configure`` step for ``args`` (None: no axis needs homing).
    It raises :class:`DriveError` (one line) for an axis that needs homing and is not homed,
    or whose homing (``--home``) failed."""
    needing = axes_needing_homing(cfg)
    if not needing:
        return None
    home_first = getattr(args, "home", False)
    allow = getattr(args, "allow_unhomed", False)
    if home_first and getattr(args, "fast", False):
        from athena_hil.shell.run import RunError

        raise RunError("--home with --fast: a homing moves the drives on their own clock, which a "
                       "stepped run does not run; home in real time (run --sim --home), or leave "
                       "--home out (run --sim starts homed)")

    def gate(ports: Sequence) -> None:
        if home_first:
            home_all(cfg, ports, needing)
        unhomed = unhomed_axes(cfg, ports)
        if unhomed and allow:
            print(f"warning: {', '.join(unhomed)} not homed since power-on; starting anyway "
                  "(--allow-unhomed)", file=sys.stderr)
        elif unhomed:
            raise DriveError(
                f"{', '.join(unhomed)}: needs homing (drives.axes[].homing) and reports none since "
                "power-on (statusword bit 12 in homing mode); `athena-hil home` homes it, "
                "--home homes before the start, --allow-unhomed starts without")
    return gate


def home_all(cfg, ports: Sequence, indices: Sequence[int], *,
             stop_requested: Callable[[], bool] = lambda: False, report=None) -> list:
    """Home the axes ``indices`` one after the other; raises :class:`DriveError` at the first
    that fails (the others are not started).  ``report(result)`` is called after each."""
    scales = axis_scales(cfg)
    results = []
    for i in indices:
        result = home_axis(ports[i], scales[i], cfg.drives.axes[i].homing,
                           state_timeout_s=cfg.drives.state_timeout_s, stop_requested=stop_requested)
        results.append(result)
        if report is not None:
            report(result)
        if not result.homed:
            raise DriveError(f"homing failed: {result.detail}")
    return results
