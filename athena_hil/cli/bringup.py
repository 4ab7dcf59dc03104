"""The bring-up commands: ``athena-hil probe``, ``athena-hil home`` and ``athena-hil jog``.

:func:`register` adds the three subcommands to the ``athena-hil`` parser.  Each loads the
config, applies ``-i/-c/-b`` and opens the bus of its ``bus:`` section; a bus that cannot be
opened, a node that does not answer or a refused jog is one line on stderr (exit 5).
``probe`` reads (SDO uploads only) and never enables a drive; ``home`` ends with every drive
it homed disabled, in CSP; ``jog`` is :mod:`athena_hil.shell.jog`.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

from athena_hil import config as config_mod
from athena_hil.cli.busargs import add_bus_arguments, apply_bus_arguments
from athena_hil.config import AXIS_NAMES
from athena_hil.shell.outcome import EXIT_FAULT_STOP, EXIT_INTERRUPTED, EXIT_OK, EXIT_REFUSED

#: probe --scan: an id that has neither answered the SDO read of 0x1000 sent to every id at
#: once nor sent any other frame within this is absent.
SCAN_WINDOW_S = 0.5


class BringUpRefused(Exception):
    """One line on stderr, exit 5."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``probe``, ``home`` and ``jog`` to the subcommands."""
    from athena_hil.shell.homing import add_homing_arguments
    from athena_hil.shell.jog import add_jog_arguments

    p = sub.add_parser("probe", help="list the nodes on the bus: NMT state, identity, CiA 402 "
                                     "state, errors, modes, configured objects (enables nothing)")
    _common(p)
    p.add_argument("--json", action="store_true", help="the same data as JSON")
    p.add_argument("--scan", action="store_true", help="also look for nodes 1..127 beyond the config's")
    p.add_argument("--listen", type=float, default=None, metavar="S",
                   help="listen this long for heartbeats (default 2.5 x drives.heartbeat_producer_s)")
    p.set_defaults(func=lambda a: _guarded(a, _cmd_probe))

    p = sub.add_parser("home", help="home the axes whose config needs homing (CiA 402 homing mode)")
    _common(p)
    p.add_argument("--axis", choices=AXIS_NAMES, action="append", metavar="NAME",
                   help="only this axis (q1..q4; may be repeated); default every axis that needs it")
    p.add_argument("--fault-reset", action="store_true",
                   help="reset a drive found in FAULT before its homing (else it is refused)")
    p.set_defaults(func=lambda a: _guarded(a, _cmd_home))

    p = sub.add_parser("jog", help="move one joint (AXIS VELOCITY) or the tip (--tip) slowly in CSP")
    add_jog_arguments(p)
    add_bus_arguments(p)
    add_homing_arguments(p)
    p.set_defaults(func=lambda a: _guarded(a, _cmd_jog))


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=str(config_mod.DEFAULT_CONFIG_PATH), help="robot.yaml")
    add_bus_arguments(p)


def _guarded(args: argparse.Namespace, command) -> int:
    from athena_hil.drivers.busopen import BusOpenError
    from athena_hil.shell.jog import JogRefused
    from athena_hil.shell.run import RunError

    cfg = apply_bus_arguments(config_mod.load_config(args.config), args)
    try:
        return command(args, cfg)
    except (BringUpRefused, BusOpenError, JogRefused, RunError) as exc:
        print(f"athena-hil {args.command}: {exc}", file=sys.stderr)
        return EXIT_REFUSED


def _open(cfg):
    from athena_hil.drivers.busopen import open_bus
    return open_bus(cfg.bus)


# --------------------------------------------------------------------------- probe
def _cmd_probe(args: argparse.Namespace, cfg) -> int:
    from athena_hil.drivers.configuration import node_plan
    from athena_hil.drivers.constants import NMT_STOPPED
    from athena_hil.drivers.probe import probe_node
    from athena_hil.drivers.sdosession import SdoSession

    # canopen logs every unanswered upload; the probe reports them itself
    logging.getLogger("canopen").setLevel(logging.ERROR)
    configured = {a.node_id: (i, a.name) for i, a in enumerate(cfg.drives.axes)}
    extra = [n for n in range(1, 128) if n not in configured] if args.scan else []
    listen_s = args.listen if args.listen is not None else 2.5 * cfg.drives.heartbeat_producer_s
    bus = _open(cfg)
    try:
        with SdoSession(cfg, bus, extra_node_ids=extra) as session:
            if args.scan:
                session.search()
            time.sleep(max(0.0, listen_s, SCAN_WINDOW_S if args.scan else 0.0))
            seen = session.seen_node_ids()
            ids = list(configured) + [n for n in extra if n in seen]
            probes = []
            for n in ids:
                hb = session.heartbeats[n]
                i, axis = configured.get(n, (None, None))
                # a node whose heartbeat says STOPPED serves no SDO: not asked
                port = _Silent() if hb.state == NMT_STOPPED else session.sdo[n]
                probes.append(probe_node(port, n, axis=axis,
                                         plan=node_plan(cfg, i) if i is not None else None,
                                         nmt_state=hb.state, heartbeat_period_s=hb.period_s))
    finally:
        bus.shutdown()
    if args.json:
        print(json.dumps([p.as_json() for p in probes], indent=2))
    else:
        print(format_probe_table(probes))
    return EXIT_OK if all(p.answers_sdo for p in probes if p.axis) else EXIT_REFUSED


class _Silent:
    """The SDO port of a node in STOPPED: every transfer is unanswered, without a wait."""

    def read(self, index: int, subindex: int) -> int:
        from athena_hil.drivers.configuration import SdoNoAnswer
        raise SdoNoAnswer("STOPPED: no SDO served")


def _hex(value, width: int = 8) -> str:
    return "-" if value is None else f"0x{value:0{width}X}"


def format_probe_table(probes) -> str:
    """The probe as a table, one row per node (NMT from its heartbeat, "-" without one;
    heartbeat: the mean period measured, "off" for 0x1017 = 0; device 0x1000; errors: entries in
    0x1003), then per node the error history, the configured objects that do not read back
    as configured (a drive not configured since power-on holds its defaults) and the reads
    that failed."""
    head = (f"{'node':>4}  {'axis':4}  {'NMT':15}  {'heartbeat':>9}  {'device':10}  {'vendor':10}  "
            f"{'product':10}  {'revision':10}  {'serial':10}  {'CiA 402 state':36}  {'0x603F':6}  "
            f"{'0x1001':6}  {'errors':6}  modes")
    lines = [head]
    for p in probes:
        beat = ("off" if p.heartbeat_producer_ms == 0 else "-") if p.heartbeat_period_s is None \
            else f"{p.heartbeat_period_s * 1000:.0f} ms"
        history = "-" if p.error_history is None else str(len(p.error_history))
        lines.append(
            f"{p.node_id:>4}  {p.axis or '-':4}  {p.nmt_state or '-':15}  "
            f"{beat:>9}  {_hex(p.device_type):10}  {_hex(p.vendor_id):10}  {_hex(p.product_code):10}  "
            f"{_hex(p.revision):10}  {_hex(p.serial):10}  {p.cia402_state or '-':36}  "
            f"{_hex(p.error_code, 4):6}  {_hex(p.error_register, 2):6}  {history:6}  "
            f"{','.join(p.modes) or '-'}")
    for p in probes:
        if not p.answers_sdo and p.nmt_state == "STOPPED":
            lines.append(f"node {p.node_id}: STOPPED, where a node serves no SDO (a run's end leaves "
                         "it there); `athena-hil home` or a run takes it to PRE-OPERATIONAL")
            continue
        if not p.answers_sdo:
            lines.append(f"node {p.node_id}: no SDO answer (is it powered, on this bus, with this id?)")
            continue
        if p.error_history:
            lines.append(f"node {p.node_id}: error history 0x1003 "
                         f"{', '.join(f'0x{c:08X}' for c in p.error_history)} (newest first)")
        wrong = [o for o in p.objects if not o.as_configured]
        if p.objects:
            lines.append(f"node {p.node_id}: {len(p.objects) - len(wrong)} of {len(p.objects)} configured "
                         "objects read back as configured")
        for o in wrong:
            found = o.note or _hex(o.found)
            lines.append(f"node {p.node_id}:   {o.where}: found {found}, configured {_hex(o.expected)}")
        for e in p.errors:
            lines.append(f"node {p.node_id}:   {e}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- home
def _cmd_home(args: argparse.Namespace, cfg) -> int:
    from athena_hil.drivers.homing import axes_needing_homing, home_axis
    from athena_hil.drivers.sdosession import SdoSession
    from athena_hil.drivers.units import axis_scales
    from athena_hil.shell.jog import StopFlag

    needing = axes_needing_homing(cfg)
    indices = needing
    if args.axis:
        indices = [AXIS_NAMES.index(n) for n in args.axis]
        for i in indices:
            if i not in needing:
                raise BringUpRefused(f"--axis {AXIS_NAMES[i]}: its config says homing: none "
                                     "(absolute encoder), nothing to home")
    if not indices:
        print("home: no axis needs homing (every drives.axes[].homing is none)")
        return EXIT_OK
    scales = axis_scales(cfg)
    stop = StopFlag("home: stop requested, halting and disabling")
    bus = _open(cfg)
    failed = False
    try:
        with SdoSession(cfg, bus) as session, stop:
            for i in indices:
                if stop.requested:
                    break
                node = cfg.drives.axes[i].node_id
                _await_node(session, node, cfg)
                result = home_axis(session.sdo[node], scales[i], cfg.drives.axes[i].homing,
                                   state_timeout_s=cfg.drives.state_timeout_s, stop_requested=stop,
                                   fault_reset=args.fault_reset)
                print(_home_line(result, i), flush=True)
                if not result.homed:
                    failed = True
                    break
    finally:
        bus.shutdown()
    if stop.requested:
        return EXIT_INTERRUPTED
    return EXIT_FAULT_STOP if failed else EXIT_OK


def _await_node(session, node_id: int, cfg) -> None:
    """NMT enter PRE-OPERATIONAL, then an SDO answer within drives.boot_timeout_s."""
    deadline = time.monotonic() + cfg.drives.boot_timeout_s
    while True:
        session.pre_operational(node_id)
        if session.sdo[node_id].answers():
            return
        if time.monotonic() >= deadline:
            raise BringUpRefused(f"node {node_id}: no SDO answer to a read of 0x1000 within "
                                 f"drives.boot_timeout_s = {cfg.drives.boot_timeout_s:g} s; is it "
                                 f"powered, on this bus ({cfg.bus.interface} {cfg.bus.channel})?")


def _home_line(result, i: int) -> str:
    unit = "mm" if i < 2 else "rad"
    where = "" if result.position is None else f", position {result.position:.6g} {unit}"
    head = f"{result.axis} (node {result.node_id}) method {result.method}:"
    if result.homed:
        return f"{head} homed in {result.duration_s:.2f} s{where}"
    return f"{head} FAILED after {result.duration_s:.2f} s{where}: {result.detail}"


# --------------------------------------------------------------------------- jog
def _cmd_jog(args: argparse.Namespace, cfg) -> int:
    from athena_hil.shell.jog import jog_main
    return jog_main(args, cfg)
