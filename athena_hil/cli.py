"""The ``athena-hil`` command line.

Each subcommand is registered by a ``_add_*`` function that sets ``func`` on its
parser; ``func(args)`` returns the exit code.  Errors a person can act on
(bad config, unreachable tip, missing device) are printed as one line on stderr
with exit code 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys

from . import config as config_mod
from .config import ConfigError

EXIT_USAGE_ERROR = 2


class UserError(Exception):
    """An error the user can act on; printed without a traceback."""


def _add_check_config(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check-config", help="validate a robot.yaml and print it with derived values")
    p.add_argument("path", nargs="?", default=str(config_mod.DEFAULT_CONFIG_PATH))
    p.add_argument("--json", action="store_true", help="print as JSON")
    p.set_defaults(func=_cmd_check_config)


def _cmd_check_config(args: argparse.Namespace) -> int:
    cfg = config_mod.load_config(args.path)
    from .derived import derived_values

    report = {"config": config_mod.config_as_dict(cfg), "derived": derived_values(cfg)}
    if args.json:
        print(json.dumps(report, indent=2, default=list))
    else:
        _print_tree(report["config"])
        print("derived:")
        _print_tree(report["derived"], indent=1)
    for w in cfg.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"{args.path}: OK", file=sys.stderr)
    return 0


def _print_tree(node, indent: int = 0) -> None:
    pad = "  " * indent
    for key, value in node.items():
        if isinstance(value, dict):
            print(f"{pad}{key}:")
            _print_tree(value, indent + 1)
        elif isinstance(value, (list, tuple)) and value and isinstance(value[0], dict):
            print(f"{pad}{key}:")
            for item in value:
                print(f"{pad}  - " + ", ".join(f"{k}: {v}" for k, v in item.items()))
        else:
            print(f"{pad}{key}: {value}")


def _add_run(sub: argparse._SubParsersAction) -> None:
    from .run import add_run_arguments

    p = sub.add_parser("run", help="run the bridge: --sim for simulated drives on a virtual CAN bus",
                       description="Run the control loop. With --sim: the in-process drive "
                                   "simulator and, by default, the paper-table1 scenario.")
    add_run_arguments(p)
    p.set_defaults(func=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    from .run import RunError, run_main

    try:
        return run_main(args)
    except RunError as exc:
        raise UserError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="athena-hil",
        description="ATHENA hardware-in-the-loop motor bridge (space mouse -> S-curves -> IKM -> CiA 402)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in _SUBCOMMANDS:
        add(sub)
    return parser


_SUBCOMMANDS = [_add_check_config, _add_run]


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, UserError) as exc:
        print(f"athena-hil {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE_ERROR
    except KeyboardInterrupt:
        print(f"athena-hil {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
